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


def test_pairs_of_reports_pool_their_matched_episodes(reports, tmp_path, capsys):
    short, full = str(reports / "short" / "report.json"), str(reports / "full" / "report.json")
    out = tmp_path / "pooled"
    # two pairs over the same two episodes: B parks both in the first pair, A both in the second
    assert compare.main([short, full, full, short, "--out", str(out)]) == 0
    cmp = json.loads((out / "compare.json").read_text())
    assert cmp["episodes"] == 4 and len(cmp["pairs"]) == 2
    psr = cmp["overall"]["psr"]
    # n = 4, n10 = n01 = 2: centre 0, s = √(2 + 2 + 1 − 0) / 6 = 0.372678, z·s = 0.730443
    assert (psr["a"], psr["b"], psr["diff"], psr["a_only"], psr["b_only"]) == (50.0, 50.0, 0.0, 2, 2)
    assert psr["ci"] == pytest.approx([-73.0443, 73.0443], abs=1e-3)
    assert "2 pairs pooled" in (out / "compare.md").read_text()
    capsys.readouterr()
    assert compare.main([short, full, full]) == 2
    assert "3 reports: expected them in pairs" in capsys.readouterr().err


def _rows(outcomes, scene="A"):
    return [{"index": i, "scene": scene, "scene_seed": 100 + i, "outcome": o} for i, o in enumerate(outcomes)]


def test_pool_counts_every_episode_of_every_report(reports, tmp_path, capsys):
    from jparking.eval import pool

    # two real reports: 0 of 2 parked, then 2 of 2
    p = pool.pool_reports([reports / "short", reports / "full"])
    assert p["overall"]["episodes"] == 4 and p["overall"]["psr"] == 50.0
    # Wilson, k = 2, n = 4: centre (2 + 1.9208) / 7.8416 = 0.5, half = 1.96 / 7.8416 · √(1 + 0.9604)
    # = 0.349968 -> [15.0032, 84.9968]
    assert p["overall"]["psr_ci"] == pytest.approx([15.0032, 84.9968], abs=1e-3)
    assert p["overall"]["timeout_rate"] == 50.0 and "blind" not in p
    # reports with blind runs: sighted 3 of 4 and 1 of 2 parked; blind 1 of 4 and 1 of 2
    one = {"episodes": _rows(["success", "success", "success", "collision"]),
           "blind": {"episodes": _rows(["success", "collision", "timeout", "collision"])}}
    two = {"episodes": _rows(["success", "violation"], "B"), "blind": {"episodes": _rows(["violation", "success"], "B")}}
    for name, rep in (("one", one), ("two", two)):
        (tmp_path / f"{name}.json").write_text(json.dumps(rep))
    assert pool.main([str(tmp_path / "one.json"), str(tmp_path / "two.json"), "--out", str(tmp_path / "out")]) == 0
    got = json.loads((tmp_path / "out" / "pool.json").read_text())
    assert got["overall"]["psr"] == pytest.approx(400 / 6) and got["blind"]["overall"]["psr"] == pytest.approx(200 / 6)
    assert got["scenes"]["B"]["pvr"] == 50.0 and got["blind"]["scenes"]["A"]["collision_rate"] == 50.0
    gap = got["sighted_minus_blind"]["overall"]["psr"]
    # 6 pairs: parked only sighted 3 (A 1, A 2, B 0), only blind 1 (B 1): d = 2/6;
    # centre 2/8, s = √(3 + 1 + 1 − 4/8) / 8 = 0.265165, z·s = 0.519723
    assert (gap["sighted_only"], gap["blind_only"], gap["n"]) == (3, 1, 6)
    assert gap["diff"] == pytest.approx(100 / 3)
    assert gap["ci"] == pytest.approx([100 * (0.25 - 0.519723), 100 * (0.25 + 0.519723)], abs=1e-3)
    assert "Sighted − blind: +33.3 points" in capsys.readouterr().out
    assert pool.main([str(tmp_path / "missing.json")]) == 2
    assert "report not found" in capsys.readouterr().err
