import subprocess
import sys

import cv2


def _run(*args):
    return subprocess.run([sys.executable, "-m", "jparking.sim.preview", *args], capture_output=True, text=True,
                          timeout=120)


def test_preview_writes_a_picture(tmp_path):
    out = tmp_path / "p.png"
    r = _run("--seed", "1", "--scene", "B", "--out", str(out))
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] > 1000


def test_preview_rejects_bad_arguments(tmp_path):
    r = _run("--seed", "1", "--scene", "D", "--out", str(tmp_path / "p.png"))
    assert r.returncode == 2 and "argument --scene" in r.stderr
    r = _run("--seed", "1", "--out", str(tmp_path / "p.jpg"))
    assert r.returncode == 2 and "argument --out" in r.stderr
    r = _run("--seed", "1", "--set", "sim.slot_lean_deg=45", "--out", str(tmp_path / "p.png"))
    assert r.returncode == 2 and "argument --set" in r.stderr and "slot_lean_deg" in r.stderr
