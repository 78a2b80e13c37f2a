"""Per-sample image and camera preprocessing shared by the input pipeline and closed-loop
evaluation (numpy + OpenCV, no JAX)."""

from __future__ import annotations

import cv2
import numpy as np

from jparking.config import DataConfig


def preprocess_images(images_rgb: np.ndarray, data_cfg: DataConfig) -> np.ndarray:
    """(N, h, w, 3) uint8 RGB -> (N, H, W, 3) float32: nearest resize to `image_size`, [0, 1],
    ImageNet mean/std."""
    h, w = data_cfg.image_size
    mean = np.asarray(data_cfg.image_mean, np.float32)
    std = np.asarray(data_cfg.image_std, np.float32)
    out = np.empty((images_rgb.shape[0], h, w, 3), np.float32)
    for i, img in enumerate(images_rgb):  # N = 4 cameras; not inside jitted code
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST)
        out[i] = (img.astype(np.float32) / 255.0 - mean) / std
    return out
