"""The summary CLI prints per-component and total parameter counts (run as a subprocess)."""

from pathlib import Path
import json
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[2]


def _run(*args):
    return subprocess.run([sys.executable, "-m", "jparking.models.summary", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)


def test_summary_cli_table_and_json():
    r = _run("--config", "configs/parkinge2e.yaml")
    assert r.returncode == 0, r.stderr
    assert "23,242,275" in r.stdout and "lss_bev_model/cam_encoder/backbone" in r.stdout
    r = _run("--config", "configs/parkinge2e.yaml", "--set", "model.backbone=efficientnet-b0", "--json")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["total"] == 20_329_027 == sum(c["params"] for c in s["components"])
    assert [c["name"] for c in s["components"]][-1] == "trajectory_decoder"


def test_summary_cli_reports_a_bad_override():
    r = _run("--config", "configs/tiny.yaml", "--set", "model.fusion_method=sum")
    assert r.returncode == 2 and "fusion_method" in r.stderr
