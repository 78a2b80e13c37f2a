"""Helpers shared by the interop tests."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# The reference facts (the reference's checkpoint names and shapes), vendored as test data.
REFERENCE_DIR = ROOT / "tests" / "reference"

# name -> (oracle RefConfig fields, jparking config overrides)
VARIANTS = {
    "b4": ({}, []),
    "b0": ({"backbone": "efficientnet-b0"}, ["model.backbone=efficientnet-b0"]),
    "b4_depth": ({"use_depth_distribution": True}, ["model.use_depth_distribution=true"]),
    "b4_gru": ({"decoder_method": "gru"}, ["model.decoder_method=gru"]),
    "b4_plus": ({"fusion_method": "plus"}, ["model.fusion_method=plus"]),
}


def jparking_config(variant: str, image_hw=(256, 256)):
    from jparking.config import load_config
    return load_config(ROOT / "configs" / "parkinge2e.yaml",
                       VARIANTS[variant][1] + [f"data.image_size=[{image_hw[0]},{image_hw[1]}]"])


def oracle(variant: str, image_hw=(256, 256), seed: int = 0):
    """The PyTorch reference oracle of `variant` with random weights, in eval mode."""
    from tests.interop.torch_reference import ParkingModel, RefConfig, randomize_
    return randomize_(ParkingModel(RefConfig(final_dim=tuple(image_hw), **VARIANTS[variant][0])), seed)


