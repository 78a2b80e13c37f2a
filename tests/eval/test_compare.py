"""The paired comparison of two evaluate.py reports: real runs of the expert, matched by episode."""

import json

import pytest

from jparking.eval import cli as evaluate
from jparking.eval import compare

TINY = "configs/tiny.yaml"


def _expert(out, *extra):
    rc = evaluate.main(["--planner", "expert", "--config", TINY, "--scenes", "A,B", "--gif-episodes", "0",
                        "--no-progress", "--out", str(out), *extra])
    assert rc == 0
    return json.loads((out / "report.json").read_text())


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    root = tmp_path_factory.mktemp("cmp")
    short = _expert(root / "short", "--episodes", "2", "--timeout", "2")  # stopped mid-maneuver
    full = _expert(root / "full", "--episodes", "2")
    assert [e["outcome"] for e in short["episodes"]] == ["timeout", "timeout"]
    assert [e["outcome"] for e in full["episodes"]] == ["success", "success"]
    return root


def test_compare_reports_the_paired_difference(reports, capsys):
    out = reports / "cmp"
    assert compare.main([str(reports / "short" / "report.json"), str(reports / "full"), "--out", str(out)]) == 0
    cmp = json.loads((out / "compare.json").read_text())
    assert cmp["episodes"] == 2 and set(cmp["scenes"]) == {"A", "B"}
    psr = cmp["overall"]["psr"]
    # 2 episodes, parked only in B (full): d = +100 points; Agresti–Min: centre 2/4 = 0.5,
    # s = √(3 − 4/4) / 4 = 0.353553, z·s = 0.692952 -> [−19.2952, 100 (truncated)] points.
    assert (psr["a"], psr["b"], psr["diff"], psr["a_only"], psr["b_only"], psr["n"]) == (0.0, 100.0, 100.0, 0, 2, 2)
    assert psr["ci"] == pytest.approx([-19.2952, 100.0], abs=1e-3)
    to = cmp["overall"]["timeout_rate"]  # the mirror image: timed out only in A
    assert to["diff"] == -100.0 and to["ci"] == pytest.approx([-100.0, 19.2952], abs=1e-3)
    assert (to["a_only"], to["b_only"]) == (2, 0)
    col = cmp["overall"]["collision_rate"]  # no collision in either: centre 0, s = 1/4 -> ±48.9991
    assert col["diff"] == 0.0 and col["ci"] == pytest.approx([-48.9991, 48.9991], abs=1e-3)
    md = (out / "compare.md").read_text()
    assert md == capsys.readouterr().out.rstrip("\n") + "\n"
    assert "| **All** | PSR | 0.0 | 100.0 | +100.0 [-19.3, +100.0] | 0 | 2 | 2 |" in md


def test_compare_refuses_different_episode_sets(reports, tmp_path, capsys):
    three = _expert(tmp_path / "three", "--episodes", "3")
    assert len(three["episodes"]) == 3
    rc = compare.main([str(reports / "full" / "report.json"), str(tmp_path / "three" / "report.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "do not hold the same episodes" in err and "1 only in" in err and "index 2" in err
    (tmp_path / "bad.json").write_text(json.dumps({"overall": {}}))
    assert compare.main([str(tmp_path / "bad.json"), str(reports / "full")]) == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "'episodes'" in err
    assert compare.main([str(tmp_path / "nope.json"), str(reports / "full")]) == 2
    assert "report not found" in capsys.readouterr().err
