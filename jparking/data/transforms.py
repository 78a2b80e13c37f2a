"""Per-sample image and camera preprocessing shared by the input pipeline and closed-loop
evaluation (numpy + OpenCV, no JAX)."""

from __future__ import annotations

import cv2
import numpy as np

from jparking.config import DataConfig


def normalisation_table(data_cfg: DataConfig) -> np.ndarray:
    """(1, 256, 3) float32: (v / 255 − mean) / std per channel for every byte value v, so that
    normalising an image is one table look-up (cv2.LUT), bit-identical to the arithmetic."""
    mean = np.asarray(data_cfg.image_mean, np.float32)
    std = np.asarray(data_cfg.image_std, np.float32)
    v = np.arange(256, dtype=np.float32)[:, None]
    return np.ascontiguousarray(((v / np.float32(255.0) - mean) / std)[None]).astype(np.float32)


# The reference resizes each camera frame with PIL's Image.NEAREST, which samples pixel centres:
# output pixel x takes source pixel floor((x + 0.5) * in/out). OpenCV's INTER_NEAREST takes
# floor(x * in/out) (from 480x270 to 256x256 about a third of the pixels differ); its
# INTER_NEAREST_EXACT is PIL's rule, to the pixel, for every size pair checked
# (tests/data/test_transforms.py).
RESIZE = cv2.INTER_NEAREST_EXACT
RESIZE_RULE = "nearest, pixel centres: source index floor((x + 0.5) * in / out), as PIL Image.NEAREST"


def resize_nearest(img: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Resize an (h, w, C) image to `size_hw` as the reference does (PIL Image.NEAREST)."""
    h, w = size_hw
    if img.shape[:2] == (h, w):
        return img
    return cv2.resize(img, (w, h), interpolation=RESIZE)


def resize_images(images_rgb, data_cfg: DataConfig) -> np.ndarray:
    """(N, h, w, 3) uint8 RGB (an array or a list of images) -> (N, H, W, 3) uint8, each resized
    to `image_size` (`resize_nearest`): what the input pipeline sends to the devices, where
    the model normalises it (models.parking_model.normalise_images)."""
    h, w = data_cfg.image_size
    out = np.empty((len(images_rgb), h, w, 3), np.uint8)
    for i, img in enumerate(images_rgb):  # N = 4 cameras; not inside jitted code
        out[i] = resize_nearest(np.ascontiguousarray(img), (h, w))
    return out


def preprocess_images(images_rgb, data_cfg: DataConfig) -> np.ndarray:
    """(N, h, w, 3) uint8 RGB (an array or a list of images) -> (N, H, W, 3) float32: nearest
    resize to `image_size` (`resize_nearest`), [0, 1], ImageNet mean/std."""
    h, w = data_cfg.image_size
    lut = normalisation_table(data_cfg)
    out = np.empty((len(images_rgb), h, w, 3), np.float32)
    for i, img in enumerate(images_rgb):  # N = 4 cameras; not inside jitted code
        out[i] = cv2.LUT(np.ascontiguousarray(resize_nearest(img, (h, w))), lut)
    return out
