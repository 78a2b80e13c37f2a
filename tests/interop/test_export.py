"""Export: the serialised planner, reloaded in a fresh process that imports only jax and numpy,
plans the same trajectory as `make_plan_fn`, at any batch size."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("flatbuffers")  # jax.export's serialisation needs it

from tests.interop.interop_common import ROOT  # noqa: E402

RELOAD = r"""
import sys
import numpy as np
from jax import export
exp = export.deserialize(bytearray(open(sys.argv[1], "rb").read()))
inputs = np.load(sys.argv[2])
out = {}
for b in (1, 2):
    args = [inputs[k][:b] for k in ("images", "intrinsics", "extrinsics", "target")]
    res = exp.call(*args)
    out.update({f"{k}_{b}": np.asarray(v) for k, v in res.items()})
assert not any(m.startswith("jparking") for m in sys.modules), "jparking was imported"
np.savez(sys.argv[3], **out)
"""


def _inputs(cfg, rng):
    from tests.interop.parity import reference_rig

    h, w = cfg.data.image_size
    k, e = reference_rig((h, w))
    return {"images": rng.standard_normal((2, 4, h, w, 3)).astype(np.float32),
            "intrinsics": np.stack([k, k]), "extrinsics": np.stack([e, e]),
            "target": np.array([[3.0, -2.0], [-1.5, 4.0]], np.float32)}


@pytest.mark.slow
def test_export_reload_without_jparking(tmp_path):
    import jax

    from jparking.config import load_config
    from jparking.interop.convert import write_run
    from jparking.interop.export import main
    from jparking.models import init_variables, make_plan_fn

    cfg = load_config(ROOT / "configs" / "tiny.yaml")
    variables = init_variables(cfg, jax.random.PRNGKey(3))
    run = write_run(tmp_path / "run", cfg, variables)
    out = tmp_path / "planner.jaxexport"
    assert main(["--workdir", str(run), "--checkpoint", "latest", "--out", str(out)]) == 0
    meta = json.loads((tmp_path / "planner.jaxexport.json").read_text())
    assert meta["inputs"]["images"]["shape"][0] == "b" and meta["outputs"]["points"]["shape"][1:] == ["30", "2"]

    inputs = _inputs(cfg, np.random.default_rng(0))
    np.savez(tmp_path / "inputs.npz", **inputs)
    script = tmp_path / "reload.py"
    script.write_text(RELOAD)
    proc = subprocess.run([sys.executable, str(script), str(out), str(tmp_path / "inputs.npz"),
                           str(tmp_path / "outputs.npz")], capture_output=True, text=True, timeout=600,
                          cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = np.load(tmp_path / "outputs.npz")

    plan = make_plan_fn(cfg)
    for b in (1, 2):
        want = plan(variables, *(inputs[k][:b] for k in ("images", "intrinsics", "extrinsics", "target")))
        np.testing.assert_array_equal(got[f"tokens_{b}"], np.asarray(want.tokens))
        np.testing.assert_array_equal(got[f"num_valid_{b}"], np.asarray(want.num_valid))
        np.testing.assert_allclose(got[f"points_{b}"], np.asarray(want.points), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(got[f"headings_{b}"], np.asarray(want.headings), rtol=1e-5, atol=1e-5)


def test_export_fixed_batch_and_errors(tmp_path, capsys):
    import jax

    from jparking.config import load_config
    from jparking.interop.export import export_planner, main
    from jparking.models import init_variables

    cfg = load_config(ROOT / "configs" / "tiny.yaml", ["model.decoder_method=gru"])
    exp = export_planner(cfg, init_variables(cfg, jax.random.PRNGKey(0)), batch=1)
    assert exp.in_avals[0].shape == (1, 4, 64, 64, 3)
    assert main(["--workdir", str(tmp_path / "none"), "--out", str(tmp_path / "p.jaxexport")]) == 2
    assert "not a jparking run directory" in capsys.readouterr().err
