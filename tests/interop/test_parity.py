"""Numerical parity with a PyTorch oracle of the reference network (random weights, eval mode).

The oracle (torch_reference.py) has the reference's module names; its state dict is converted with
`jparking.interop.convert.from_reference`, both networks get the same images, calibration, target
and tokens, and the camera features (and depth logits), the BEV map, the fused map, the decoder
logits (or GRU points) must agree to 1e-4 relative (max |Δ| / max |ref|, float32), the greedy
tokens exactly. The full networks take ~1 min each on 2 CPU cores (mostly XLA compilation):
marked slow. The geometry on the reference car's real rig is a fast test.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_pytorch")

from tests.interop.interop_common import jparking_config, oracle  # noqa: E402
from tests.interop.parity import lattice_rig, random_tokens, reference_rig, rel_err  # noqa: E402

TOL = 1e-4
TARGET = np.array([[-3.03, 1.27]], np.float32)  # clear of heat-map cell borders
PREDICT_STEPS = 60


def run_parity(variant: str, image_hw: tuple[int, int], seed: int = 0) -> dict:
    """Run oracle and jparking on the same inputs; the relative errors and both greedy token rows."""
    import jax

    from jparking.interop.convert import from_reference
    from jparking.models import ParkingModel
    from jparking.models.parking_model import greedy_decode
    from jparking.models.trajectory_decoder import memory_from_fused
    from tests.interop.torch_reference import calibrate_bn_

    torch.manual_seed(seed)
    cfg = jparking_config(variant, image_hw)
    ref_model = oracle(variant, image_hw, seed)
    rng = np.random.default_rng(seed)
    k, e = lattice_rig(image_hw)
    images = rng.standard_normal((1, 4, *image_hw, 3)).astype(np.float32)
    tokens = random_tokens(rng, 20, cfg)
    t_in = (torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous(), torch.from_numpy(k[None]),
            torch.from_numpy(e[None]), torch.from_numpy(TARGET))
    calibrate_bn_(ref_model, lambda: ref_model.encode(*t_in), seed + 1)
    with torch.no_grad():
        ref = ref_model.encode(*t_in)
        memory = ref["fused"].flatten(2)
        gru = cfg.model.decoder_method == "gru"
        ref_out = ref_model.trajectory_decoder(memory) if gru else ref_model.trajectory_decoder(memory, torch.from_numpy(tokens))
        ref_greedy = None if gru else ref_model.trajectory_decoder.predict(memory, PREDICT_STEPS).numpy()[0]

    variables, report = from_reference(ref_model.state_dict(), cfg)
    model = ParkingModel(cfg)
    capture = lambda mdl, name: name == "encode_with_bev" or (name == "__call__" and mdl.name in ("cam_encoder", "lss_bev_model"))
    batch = {"images": images, "intrinsics": k[None], "extrinsics": e[None], "target": TARGET,
             "tokens": tokens.astype(np.int32)}
    out, inter = jax.jit(lambda v, b: model.apply(v, b, train=False, capture_intermediates=capture,
                                                  mutable=["intermediates"]))(variables, batch)
    inter = inter["intermediates"]
    feat, depth = inter["lss_bev_model"]["cam_encoder"]["__call__"][0]
    bev = inter["lss_bev_model"]["__call__"][0][0]  # (camera BEV, depth logits)
    fused = inter["encode_with_bev"][0][0]  # (fused, camera BEV, depth logits, encoded camera map)
    nchw = lambda x: np.transpose(np.asarray(x), (0, 3, 1, 2))
    errs = {"camera feature": rel_err(nchw(feat), ref["feat"]), "bev": rel_err(nchw(bev), ref["bev"]),
            "fused": rel_err(nchw(fused), ref["fused"])}
    if depth is not None:
        errs["depth logits"] = rel_err(nchw(depth), ref["depth"])
    res = {"errors": errs, "report": report}
    if gru:
        errs["points"] = rel_err(out["points"], ref_out)
    else:
        errs["logits"] = rel_err(out["logits"], ref_out)
        got = jax.jit(lambda v, m: greedy_decode(v, cfg, m))(variables, memory_from_fused(fused, "channels"))
        res["greedy"] = (np.asarray(got.tokens)[0], ref_greedy)
    return res


def check(res: dict, cfg_eos: int) -> None:
    errs = res["errors"]
    print({k: f"{v:.2e}" for k, v in errs.items()})
    bad = {k: v for k, v in errs.items() if not v <= TOL}
    assert not bad, f"relative errors above {TOL}: {bad} (all: {errs})"
    if "greedy" in res:
        ours, ref = res["greedy"]
        # the reference keeps generating after EOS; jparking stops there (and emits PAD)
        n = int(np.argmax(ref == cfg_eos)) + 1 if np.any(ref == cfg_eos) else len(ref)
        assert np.array_equal(ours[:n], ref[:n]), f"greedy tokens differ:\nours {ours[:n]}\nref  {ref[:n]}"


@pytest.mark.slow
@pytest.mark.parametrize("variant,image_hw", [
    pytest.param("b4", (256, 256), id="b4-256"),  # the reference's input: block 6's nominal padding
    pytest.param("b0", (256, 256), id="b0-256"),
    pytest.param("b4_depth", (64, 64), id="b4_depth-64"),
    pytest.param("b4_gru", (64, 64), id="b4_gru-64"),
    pytest.param("b4_plus", (64, 64), id="b4_plus-64"),
])
def test_parity_with_reference_oracle(variant, image_hw):
    res = run_parity(variant, image_hw)
    check(res, jparking_config(variant, image_hw).data.eos)
    assert "unused ResNet layer4 tensors (built by the reference, never run)" in res["report"].skipped


def test_geometry_matches_oracle_on_the_reference_rig():
    """Ego positions of every frustum point on the real (pitched, rolled) cameras, and how many
    points land in a different BEV cell (those within float rounding of a cell border)."""
    import jax.numpy as jnp

    from jparking.models.lift_splat import cell_ids, geometry, make_frustum
    from tests.interop.torch_reference import LssBevModel, RefConfig

    cfg = jparking_config("b0", (256, 256))
    m = cfg.model
    k, e = reference_rig((256, 256))
    lss = LssBevModel(RefConfig(backbone="efficientnet-b0"))
    with torch.no_grad():
        ref = lss.get_geometry(torch.from_numpy(k[None]), torch.from_numpy(e[None])).numpy()
        ref_cells = ((torch.from_numpy(ref) - (lss.bev_start_pos - lss.bev_res / 2.0)) / lss.bev_res).long().numpy()
    frustum = jnp.asarray(make_frustum((256, 256), m.bev_down_sample, m.d_bound))
    ours = np.asarray(geometry(frustum, jnp.asarray(k[None]), jnp.asarray(e[None])))
    assert rel_err(ours, ref) < 1e-5
    ids, inside = cell_ids(jnp.asarray(ours), (m.bev_x_bound, m.bev_y_bound, m.bev_z_bound))
    nx, ny, nz = m.bev_shape
    ref_inside = np.all((ref_cells >= 0) & (ref_cells < np.array([nx, ny, nz])), axis=-1)
    ref_ids = (ref_cells[..., 0] * ny + ref_cells[..., 1]) * nz + ref_cells[..., 2]
    differ = (np.asarray(inside) != ref_inside) | (np.asarray(inside) & (np.asarray(ids) != ref_ids))
    assert differ.mean() < 1e-3, f"{differ.sum()} of {differ.size} points in another cell"


def test_lattice_rig_keeps_points_clear_of_cell_borders():
    """The premise of the parity rig: every frustum point is ~1/16 cell or more from a border."""
    from jparking.models.lift_splat import make_frustum

    for hw in ((64, 64), (256, 256)):
        k, e = lattice_rig(hw)
        f = make_frustum(hw, 8, (0.5, 12.5, 0.25)).astype(np.float64)
        cam2veh = np.linalg.inv(e.astype(np.float64))
        pts = np.einsum("nij,njk,dhwk->ndhwi", cam2veh[:, :3, :3], np.linalg.inv(k.astype(np.float64)), f)
        pts += cam2veh[:, None, None, None, :3, 3]
        frac = np.mod((pts[..., :2] + 10.0) / 0.1, 1.0)
        assert np.min(np.minimum(frac, 1 - frac)) > 0.06  # 1/16 less the float32 rounding of K
