"""Several closed-loop evaluations as one sample: the rates over all their episodes.

    python -m jparking.eval.pool R1/report.json R2/report.json ... [--out DIR]

A recipe trained several times (`train.seed`), or one checkpoint on several held-out seeds,
gives one report each; pooled, the rates count every episode of every report once:
rate = (Σ episodes with the outcome) / (Σ episodes), per scene and overall, each with its 95%
Wilson interval (docs/metrics.md). When every report holds a blind run (`--blind-check`), the
blind rates are pooled likewise and sighted − blind over all the reports' matched episodes
(`compare.paired_cells`). An episode that two reports share (the same seed for two trainings)
counts once per report. Prints the table; with --out writes pool.json and pool.md there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from jparking.errors import UserError
from jparking.eval.compare import (RATE_LABELS, difference_table, episodes_by_key, load_report, matched_episodes,
                                   paired_cells, show_and_write)
from jparking.eval.metrics import RATES, wilson_interval


def pooled_rates(rows: Sequence[dict]) -> dict:
    """{"episodes": N, rate: percent, f"{rate}_ci": [lo, hi] percent} over episode rows."""
    n = len(rows)
    out: dict = {"episodes": n}
    for rate, cls in RATES:
        k = sum(r["outcome"] == cls for r in rows)
        ci = wilson_interval(k, n)
        out[rate] = 100.0 * k / n if n else None
        out[f"{rate}_ci"] = None if ci is None else [100.0 * ci[0], 100.0 * ci[1]]
    return out


def _by_scene(rows: Sequence[dict]) -> dict:
    return {s: pooled_rates([r for r in rows if r["scene"] == s]) for s in sorted({r["scene"] for r in rows})}


def pool_reports(paths: Sequence[str | Path]) -> dict:
    """The pooled rates of report.json files (module docstring): {"reports", "overall",
    "scenes", and with blind runs in all: "blind": {"overall", "scenes"}, "sighted_minus_blind"}."""
    if not paths:
        raise UserError("no report to pool: expected one or more report.json files")
    reports = [load_report(p) for p in paths]
    rows, matched = [], []
    for i, (path, rep) in enumerate(zip(paths, reports)):
        rows += list(episodes_by_key(rep["episodes"], str(path)).values())  # checks every row
        if "blind" in rep:
            matched += [((k[0], i, *k[1:]), b, s) for k, b, s in
                        matched_episodes(rep["blind"]["episodes"], rep["episodes"], f"{path} (blind)", str(path))]
    out = {"reports": [str(p) for p in paths], "overall": pooled_rates(rows), "scenes": _by_scene(rows)}
    with_blind = sum("blind" in rep for rep in reports)
    if with_blind == len(reports):
        blind = [b for _, b, _ in matched]
        out["blind"] = {"overall": pooled_rates(blind), "scenes": _by_scene(blind)}
        out["sighted_minus_blind"] = paired_cells(matched, "blind", "sighted")
    elif with_blind:
        out["blind_note"] = f"{with_blind} of {len(reports)} reports hold a blind run: blind figures not pooled"
    return out


def _rate_table(pooled: dict) -> list[str]:
    names = [RATE_LABELS[r] for r, _ in RATES]
    lines = ["| Scene | " + " | ".join(f"{n} (%)" for n in names) + " | Episodes |",
             "|---|" + "---:|" * (len(names) + 1)]
    for scene, m in list(pooled["scenes"].items()) + [("**All**", pooled["overall"])]:
        cells = [f"{m[r]:.1f} [{m[f'{r}_ci'][0]:.1f}, {m[f'{r}_ci'][1]:.1f}]" for r, _ in RATES]
        lines.append(f"| {scene} | " + " | ".join(cells) + f" | {m['episodes']} |")
    return lines


def pool_markdown(pool: dict) -> str:
    lines = [f"# {len(pool['reports'])} closed-loop evaluations pooled", "",
             *[f"- {p}" for p in pool["reports"]], "", "## Sighted", "", *_rate_table(pool), "",
             "Rates over every episode of every report, each with its 95% Wilson interval (docs/metrics.md).", ""]
    if "blind" in pool:
        psr = pool["sighted_minus_blind"]["overall"]["psr"]
        lines += ["## Blind: the same episodes, the cameras ablated", "", *_rate_table(pool["blind"]), "",
                  f"## Sighted − blind: {psr['diff']:+.1f} points [{psr['ci'][0]:+.1f}, {psr['ci'][1]:+.1f}] "
                  f"over {pool['sighted_minus_blind']['episodes']} episodes", "",
                  *difference_table(pool["sighted_minus_blind"], "blind", "sighted"), ""]
    elif "blind_note" in pool:
        lines += [pool["blind_note"] + ".", ""]
    lines += ["The intervals treat every episode as independent: they cover the episodes, not the spread "
              "between trainings.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jparking.eval.pool", description=__doc__.split("\n\n")[0])
    ap.add_argument("reports", nargs="+", help="report.json files (or their directories)")
    ap.add_argument("--out", help="directory to write pool.json and pool.md into")
    args = ap.parse_args(argv)
    try:
        pool = pool_reports(args.reports)
    except (FileNotFoundError, UserError) as e:  # anything else is a bug: its traceback
        print(f"pool: error: {e}", file=sys.stderr)
        return 2
    show_and_write(pool, pool_markdown(pool), args.out, "pool")
    return 0


if __name__ == "__main__":
    sys.exit(main())
