"""Parameter counts and names against the PyTorch reference (jax.eval_shape: nothing allocated)."""

import math
from collections import defaultdict

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
from jparking.config import load_config
from jparking.models.summary import param_shapes
from tests.models.reference_names import expected_flax_params, load_reference

VARIANTS = {
    "b4": [],
    "b4_depth": ["model.use_depth_distribution=true"],
    "b0": ["model.backbone=efficientnet-b0"],
    "b4_gru": ["model.decoder_method=gru"],
}
TOTALS = {"b4": 23_242_275, "b4_depth": 23_722_115, "b0": 20_329_027, "b4_gru": 77_793_530}


def component(path) -> str:
    """A readable component of a parameter path (the level a failure should name)."""
    if path[:2] == ("lss_bev_model", "cam_encoder"):
        if path[2] == "backbone":
            return "/".join(path[:3])
        return "lss_bev_model/cam_encoder/" + path[2].split("_1_")[0].split("_2")[0]
    return path[0]


@pytest.fixture(scope="module", params=sorted(VARIANTS))
def variant(request):
    cfg = load_config(ROOT / "configs" / "parkinge2e.yaml", VARIANTS[request.param])
    return request.param, param_shapes(cfg)


def test_total_matches_reference(variant):
    name, ours = variant
    total = sum(math.prod(s) for s in ours.values())
    assert TOTALS[name] == load_reference(name)["parameters_trainable_used_in_forward"]
    assert total == TOTALS[name], f"{name}: {total:,} parameters, reference {TOTALS[name]:,}"


def test_per_component_counts_match_reference(variant):
    name, ours = variant
    expected = expected_flax_params(name)
    got, want = defaultdict(int), defaultdict(int)
    for p, s in ours.items():
        got[component(p)] += math.prod(s)
    for p, s in expected.items():
        want[component(p)] += math.prod(s)
    diff = {c: (got[c], want[c]) for c in set(got) | set(want) if got[c] != want[c]}
    assert not diff, f"{name}: components whose count differs (ours, reference): {diff}"


def test_every_reference_tensor_has_its_flax_path_and_shape(variant):
    name, ours = variant
    expected = expected_flax_params(name)
    missing = sorted("/".join(p) for p in expected if p not in ours)
    extra = sorted("/".join(p) for p in ours if p not in expected)
    shape = {"/".join(p): (ours[p], s) for p, s in expected.items() if p in ours and ours[p] != s}
    assert not missing and not extra and not shape, (
        f"{name}: missing {missing[:5]} ({len(missing)}), extra {extra[:5]} ({len(extra)}), "
        f"shape (ours, expected) {dict(list(shape.items())[:5])}")
