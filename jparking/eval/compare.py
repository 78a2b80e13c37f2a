"""Paired comparison of two closed-loop evaluations of the same episodes, alone or pooled over
several such pairs.

    python -m jparking.eval.compare A/report.json B/report.json [A2 B2 ...] [--out DIR]

Episodes are matched by (scene, lot seed, index) — the same held-out episodes, as two runs of
`evaluate.py` with the same --episodes / --scenes / --seed give — and the two reports of a pair
must hold exactly the same set (else a clear error). For each rate (PSR, NSR, PVR, collision,
time-out), per scene and overall, it reports B − A in percentage points with its 95% interval
for paired proportions (`metrics.paired_difference`, docs/metrics.md) and the discordant counts:
episodes counted by the rate in A only and in B only. More reports, taken two by two (A1 B1 A2
B2 ...: say, recipe A and recipe B trained with several seeds, each pair evaluated on its own
episodes), pool the matched episodes of every pair into one comparison. Prints the table; with
--out writes compare.json and compare.md there. `pool_reports` (python -m jparking.eval.pool)
pools reports without pairing them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from jparking.errors import UserError
from jparking.eval.metrics import OUTCOMES, RATES, paired_difference

RATE_LABELS = {"psr": "PSR", "nsr": "NSR", "pvr": "PVR", "collision_rate": "Collision", "timeout_rate": "Time-out"}
EPISODE_FIELDS = ("index", "scene", "scene_seed", "outcome")


def _key(row: dict) -> tuple[str, int, int]:
    return row["scene"], row["scene_seed"], row["index"]


def _describe(key: tuple[str, int, int]) -> str:
    return f"scene {key[0]}, lot {key[1]}, index {key[2]}"


def episodes_by_key(rows: Sequence[dict], where: str) -> dict[tuple, dict]:
    out = {}
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise UserError(f"{where}: episodes[{i}] is not an object")
        missing = [f for f in EPISODE_FIELDS if f not in row]
        if missing:
            raise UserError(f"{where}: episodes[{i}] lacks {missing} (expected {list(EPISODE_FIELDS)})")
        if row["outcome"] not in OUTCOMES:
            raise UserError(f"{where}: episodes[{i}].outcome = {row['outcome']!r}: expected one of {list(OUTCOMES)}")
        key = _key(row)
        if key in out:
            raise UserError(f"{where}: episode ({_describe(key)}) appears twice")
        out[key] = row
    return out


def matched_episodes(rows_a: Sequence[dict], rows_b: Sequence[dict], where_a: str = "A",
                     where_b: str = "B") -> list[tuple[tuple, dict, dict]]:
    """(key, row in A, row in B) for every episode, sorted by key = (scene, scene_seed, index);
    a UserError naming both sources unless they hold the same set of episodes."""
    a, b = episodes_by_key(rows_a, where_a), episodes_by_key(rows_b, where_b)
    if set(a) != set(b):
        only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
        parts = []
        for where, only in ((where_a, only_a), (where_b, only_b)):
            if only:
                parts.append(f"{len(only)} only in {where} (first: {_describe(only[0])})")
        raise UserError(f"{where_a} and {where_b} do not hold the same episodes ({len(a)} and {len(b)} "
                         f"episodes; {'; '.join(parts)}): a paired comparison needs the same episodes — "
                         "evaluate both with the same --episodes, --scenes, --seed and --split")
    return [(k, a[k], b[k]) for k in sorted(a)]


def paired_cells(matched: Sequence[tuple[tuple, dict, dict]], name_a: str = "a", name_b: str = "b") -> dict:
    """The five rates' paired differences over matched episodes (`matched_episodes`; the key's
    first field is the scene): {"episodes": N, "overall": {rate: cell}, "scenes": {scene: {rate:
    cell}}}, a cell as in `paired_rates`."""

    def group(sel: list[tuple[tuple, dict, dict]]) -> dict:
        cells = {}
        for rate, cls in RATES:
            xa = [ra["outcome"] == cls for _, ra, _ in sel]
            xb = [rb["outcome"] == cls for _, _, rb in sel]
            pd = paired_difference(xa, xb)
            n = pd["n"]
            cells[rate] = {name_a: 100.0 * sum(xa) / n if n else None, name_b: 100.0 * sum(xb) / n if n else None,
                           "diff": None if pd["diff"] is None else 100.0 * pd["diff"],
                           "ci": None if pd["ci"] is None else [100.0 * pd["ci"][0], 100.0 * pd["ci"][1]],
                           f"{name_a}_only": pd["a_only"], f"{name_b}_only": pd["b_only"], "n": n}
        return cells

    scenes = sorted({m[0][0] for m in matched})
    return {"episodes": len(matched), "overall": group(list(matched)),
            "scenes": {s: group([m for m in matched if m[0][0] == s]) for s in scenes}}


def paired_rates(rows_a: Sequence[dict], rows_b: Sequence[dict], name_a: str = "a", name_b: str = "b",
                 where_a: str = "A", where_b: str = "B") -> dict:
    """Paired differences of the five rates between two lists of episode rows (report.json's
    "episodes"), matched by (scene, scene_seed, index); the sets must be equal.

    Returns {"episodes": N, "overall": {rate: cell}, "scenes": {scene: {rate: cell}}}, where a
    cell is {name_a: rate in A [%], name_b: rate in B [%], "diff": B − A [points], "ci": [lo, hi]
    [points], f"{name_a}_only": episodes counted in A only, f"{name_b}_only": in B only, "n"}.
    """
    return paired_cells(matched_episodes(rows_a, rows_b, where_a, where_b), name_a, name_b)


def _pt(v) -> str:
    return "–" if v is None else f"{v:+.1f}"


def _pc(v) -> str:
    return "–" if v is None else f"{v:.1f}"


def difference_table(paired: dict, name_a: str, name_b: str, label_a: str | None = None,
                     label_b: str | None = None) -> list[str]:
    """Markdown lines: one row per scene (then all episodes) and rate with A, B, B − A [95%
    interval] in points and the discordant counts."""
    label_a, label_b = label_a or name_a, label_b or name_b
    lines = [f"| Scene | Rate | {label_a} (%) | {label_b} (%) | {label_b} − {label_a} (points) [95% CI] "
             f"| {label_a} only | {label_b} only | Episodes |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    rows = list(paired["scenes"].items()) + [("**All**", paired["overall"])]
    for scene, cells in rows:
        for rate, _ in RATES:
            c = cells[rate]
            ci = "" if c["ci"] is None else f" [{_pt(c['ci'][0])}, {_pt(c['ci'][1])}]"
            lines.append(f"| {scene} | {RATE_LABELS[rate]} | {_pc(c[name_a])} | {_pc(c[name_b])} | "
                         f"{_pt(c['diff'])}{ci} | {c[f'{name_a}_only']} | {c[f'{name_b}_only']} | {c['n']} |")
    return lines


def load_report(path: str | Path) -> dict:
    """A report.json with clear errors (file, field)."""
    path = Path(path)
    if path.is_dir():
        path = path / "report.json"
    try:
        report = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: report not found (expected an evaluate.py report.json)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(report, dict) or not isinstance(report.get("episodes"), list):
        raise UserError(f"{path}: no 'episodes' list (expected an evaluate.py report.json)")
    return report


def compare_reports(path_a: str | Path, path_b: str | Path, *more: str | Path) -> dict:
    """The paired comparison (paired_rates) of two report.json files, B − A; with `more`
    (further A, B paths, two by two) the matched episodes of every pair pooled."""
    paths = [path_a, path_b, *more]
    if len(paths) % 2:
        raise UserError(f"{len(paths)} reports: expected them in pairs (A B, or A1 B1 A2 B2 ...)")
    pairs = list(zip(paths[0::2], paths[1::2]))
    matched, metas = [], []
    for i, (pa, pb) in enumerate(pairs):
        ra, rb = load_report(pa), load_report(pb)
        metas.append({"a": ra.get("meta", {}), "b": rb.get("meta", {})})
        # a pair's episodes may be another pair's too (the same seed for two trainings): keep them apart
        matched += [((k[0], i, *k[1:]), a, b) for k, a, b in matched_episodes(ra["episodes"], rb["episodes"],
                                                                              str(pa), str(pb))]
    if len(pairs) == 1:
        out = {"a": str(path_a), "b": str(path_b), "meta": metas[0]}
    else:
        out = {"pairs": [{"a": str(pa), "b": str(pb), "meta": m} for (pa, pb), m in zip(pairs, metas)]}
    out.update(paired_cells(matched))
    return out


def compare_markdown(cmp: dict) -> str:
    if "pairs" in cmp:
        lines = [f"# Paired comparison of closed-loop evaluations, {len(cmp['pairs'])} pairs pooled", ""]
        lines += [f"- pair {i + 1}: A {p['a']}, B {p['b']}" for i, p in enumerate(cmp["pairs"])]
        lines.append(f"- episodes (each pair on its own, the same in its A and B): {cmp['episodes']}")
    else:
        lines = ["# Paired comparison of two closed-loop evaluations", "",
                 f"- A: {cmp['a']}", f"- B: {cmp['b']}", f"- episodes (the same in both): {cmp['episodes']}"]
    lines += ["", *difference_table(cmp, "a", "b", "A", "B"), "",
              "B − A in percentage points with its 95% interval for matched pairs (Agresti–Min); "
              "'A only' / 'B only': episodes the rate counts in one run and not the "
              "other (docs/metrics.md).", ""]
    if "pairs" in cmp:
        lines += ["The interval treats every matched episode as independent: it covers the episodes, "
                  "not the spread between the pairs' trainings.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jparking.eval.compare", description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", metavar="A B",
                    help="report.json files (or their directories) in pairs: A B, or A1 B1 A2 B2 ... pooled")
    ap.add_argument("--out", help="directory to write compare.json and compare.md into")
    args = ap.parse_args(argv)
    try:
        if len(args.reports) < 2:
            raise UserError(f"{len(args.reports)} report: expected two (A B) or more pairs")
        cmp = compare_reports(*args.reports)
    except (FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"compare: error: {e}", file=sys.stderr)
        return 2
    show_and_write(cmp, compare_markdown(cmp), args.out, "compare")
    return 0


def show_and_write(result: dict, md: str, out: str | None, stem: str) -> None:
    """Print the markdown `md`; with `out`, write <stem>.json (`result`) and <stem>.md there."""
    print(md)
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{stem}.json").write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
        (out / f"{stem}.md").write_text(md)


if __name__ == "__main__":
    sys.exit(main())
