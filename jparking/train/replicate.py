"""One recipe trained several times: the spread between trainings, measured.

    python -m jparking.train.replicate --config configs/quickstart.yaml --workdir runs/recipe \\
        --seeds 16 31 37 [--episodes 150] [--split val|test] [--seed S] [--blind-check other-lot|sky|blank|none] \\
        [--against OTHER_WORKDIR] [--set section.key=value ...] [--no-progress]

Two trainings of one config that differ only in `train.seed` (or in the float rounding of
another CPU) can park at rates 20 points apart, so one training says little about a recipe
(docs/dagger.md, "The same recipe trained again"). This command trains the config once per seed
— each in `<workdir>/seed_<S>/` as `python -m jparking.train.dagger` would, its closed-loop rounds
included, all on one generated dataset (`<workdir>/data/`, hard-linked into each training's
folder, where its rounds add their own tasks) — and evaluates each training's chosen round
(`dagger.chosen_round`) in closed loop on the same episodes: `--split val` (default), validation
worlds for comparing recipes without touching the held-out ones, or `--split test`, the
held-out worlds of the figures to report. It writes `<workdir>/replicate.json` and
`replicate.md`: one row per training, the rates pooled over every episode of every training
(`jparking.eval.pool`), and the mean PSR over trainings with its 95% interval from the spread
between them (docs/metrics.md, "Across trainings"); with `--against OTHER` (another recipe's
workdir, evaluated on the same episodes) also this recipe − that one, the difference of the
means with Welch's interval.

Every stage resumes: a training continues where it stopped, and an evaluation is redone only
when its checkpoint or a closed-loop setting changed. The trainings of one process share their
compiled programs (docs/design.md §5), so every training after the first starts without
compiling.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path
from typing import Sequence

from jparking.config import Config, command_config
from jparking.errors import UserError
from jparking.eval.closed_loop import ABLATIONS


def link_dataset(src: Path, dst: Path) -> None:
    """`dst` as a copy of the dataset `src` whose files are hard links (plain copies where the
    file system has none); written beside and renamed into place, so a killed copy is redone.
    A training's rounds add task folders to its copy and change no file in it."""
    if dst.exists():
        return
    partial = dst.with_name(dst.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)

    def link(a, b):
        try:
            os.link(a, b)
        except OSError:
            shutil.copy2(a, b)

    shutil.copytree(src, partial, copy_function=link)
    partial.rename(dst)


def across_trainings(values: Sequence[float]) -> dict:
    """Mean of one figure over trainings with its 95% t interval: mean ± t(0.975, n−1)·s/√n, s the
    standard deviation between the trainings (n − 1 in its denominator); no interval for n = 1."""
    n = len(values)
    mean = sum(values) / n
    out = {"trainings": n, "mean": mean, "sd": None, "ci": None}
    if n >= 2:
        from scipy.stats import t

        sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
        half = float(t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
        out.update(sd=sd, ci=[mean - half, mean + half])
    return out


def difference_of_means(a: Sequence[float], b: Sequence[float]) -> dict:
    """Mean of b − mean of a, two recipes' figures over their trainings, with Welch's 95%
    interval: d ± t(0.975, ν)·√(s_a²/n_a + s_b²/n_b), ν = (s_a²/n_a + s_b²/n_b)² /
    ((s_a²/n_a)²/(n_a − 1) + (s_b²/n_b)²/(n_b − 1)); no interval unless both have two trainings
    or more (and some spread)."""
    ma, mb = across_trainings(a), across_trainings(b)
    out = {"diff": mb["mean"] - ma["mean"], "ci": None, "df": None, "trainings": [len(a), len(b)]}
    if ma["sd"] is None or mb["sd"] is None:
        return out
    va, vb = ma["sd"] ** 2 / len(a), mb["sd"] ** 2 / len(b)
    if va + vb == 0:
        return out
    from scipy.stats import t

    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = float(t.ppf(0.975, df)) * math.sqrt(va + vb)
    out.update(ci=[out["diff"] - half, out["diff"] + half], df=df)
    return out


def load_replicate(path: str | Path) -> dict:
    """Another recipe's replicate.json (or its workdir), checked for what a comparison reads."""
    p = Path(path)
    p = p / "replicate.json" if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"--against {path}: no replicate.json there (run this command for that recipe first)")
    expected = "expected an object with trainings (each with train_seed and psr), split, seed and episodes"
    try:
        rep = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise UserError(f"--against {p}: not JSON ({e}); {expected}") from None
    ok = isinstance(rep, dict) and all(k in rep for k in ("trainings", "split", "seed", "episodes"))
    if not ok or not all(isinstance(r, dict) and isinstance(r.get("psr"), (int, float)) and "train_seed" in r
                         for r in rep["trainings"]):
        raise UserError(f"--against {p}: not a replicate.json; {expected}")
    return rep


def against(rep: dict, other: dict, other_path: str) -> dict:
    """This recipe − the other, for PSR (and blind PSR and sighted − blind when both have them),
    by `difference_of_means`; refused unless both were evaluated on the same episodes."""
    for field in ("split", "seed", "episodes"):
        if rep[field] != other[field]:
            raise UserError(f"--against {other_path}: evaluated with {field} {other[field]!r}, this recipe with "
                            f"{rep[field]!r}: expected the same episodes")
    out = {"other": other_path}
    for key in ("psr", "blind_psr"):
        if all(key in r for r in rep["trainings"] + other["trainings"]):
            out[key] = difference_of_means([r[key] for r in other["trainings"]], [r[key] for r in rep["trainings"]])
    if "blind_psr" in out:
        out["sighted_minus_blind"] = difference_of_means(
            [r["psr"] - r["blind_psr"] for r in other["trainings"]], [r["psr"] - r["blind_psr"] for r in rep["trainings"]])
    return out


def check_seeds(cfg: Config, seeds: Sequence[int], split: str, seed: int, episodes: int) -> None:
    """Bad arguments, named: no seed, a seed twice, no episode, or validation worlds that are the
    ones the rounds are chosen on (dagger.eval_seed)."""
    if not seeds:
        raise UserError("--seeds: expected one or more training seeds")
    if len(set(seeds)) != len(seeds):
        raise UserError(f"--seeds {' '.join(map(str, seeds))}: a seed given twice trains the same run twice")
    if episodes < 1:
        raise UserError(f"--episodes {episodes}: expected a positive number")
    if split == "val" and seed == cfg.dagger.eval_seed:
        raise UserError(f"--seed {seed} with --split val: these are the worlds the rounds are chosen on "
                        f"(dagger.eval_seed); expected another seed")


def evaluate_training(cfg: Config, workdir: Path, records: Sequence[dict], episodes: int, split: str, seed: int,
                      blind_check: str | None, progress: bool) -> dict:
    """The report of a training's chosen round on the command's episodes, made again only when
    the checkpoint or a closed-loop setting changed (as the quickstart's)."""
    from jparking.eval import run_evaluation
    from jparking.eval.report import current_report
    from jparking.train.checkpoint import load_for_inference
    from jparking.train.dagger import chosen_round, eval_stamp, round_checkpoint, round_dir

    best = chosen_round(records, cfg.dagger.choose)
    step_dir = round_checkpoint(cfg, workdir, best)
    out = workdir / f"eval_{split}"
    stamp = {"checkpoint": str(step_dir), "episodes": episodes, "split": split, "seed": seed,
             "blind_check": blind_check, "eval": eval_stamp(cfg, "eval")}
    report = current_report(out, "replicate", stamp)
    if report is not None:
        return report
    saved, variables = load_for_inference(round_dir(workdir, best), str(step_dir))
    return run_evaluation(saved.replace(eval=cfg.eval), "model", variables, out, episodes=episodes, seed=seed,
                          split=split, checkpoint=str(step_dir), gif_episodes=0, progress=progress,
                          meta={"replicate": stamp, "round": best}, blind_check=blind_check)


def replicate(cfg: Config, workdir: str | Path, seeds: Sequence[int], episodes: int | None = None,
              split: str = "val", seed: int | None = None, blind_check: str | None = "other-lot",
              progress: bool = True) -> dict:
    """Train `cfg` once per training seed and evaluate each (module docstring); returns what
    replicate.json holds."""
    from jparking.eval.pool import pool_reports
    from jparking.train.dagger import chosen_round, run_dagger
    from jparking.train.trainer import ensure_dataset

    workdir = Path(workdir)
    episodes = cfg.eval.episodes if episodes is None else episodes
    seed = cfg.eval.seed if seed is None else seed
    check_seeds(cfg, seeds, split, seed, episodes)
    base = workdir / "data"
    ensure_dataset(cfg, base, progress=progress,
                   hint="put one there (each training copies it) or set data.source: synthetic")
    rows, reports = [], []
    for s in seeds:
        wd = workdir / f"seed_{s}"
        wd.mkdir(parents=True, exist_ok=True)
        link_dataset(base, wd / "data")
        scfg = cfg.replace(train=replace(cfg.train, seed=s))
        print(f"[training seed {s}] {wd}", flush=True)
        records = run_dagger(scfg, wd, progress=progress)
        report = evaluate_training(scfg, wd, records, episodes, split, seed, blind_check, progress)
        reports.append(wd / f"eval_{split}" / "report.json")
        row = {"train_seed": s, "workdir": str(wd), "round": chosen_round(records, scfg.dagger.choose),
               "validation_worlds_psr": [r["psr"] for r in records], "psr": report["overall"]["psr"],
               "psr_ci": report["overall"]["psr_ci"], "episodes": report["overall"]["episodes"]}
        if "blind" in report:
            row["blind_psr"] = report["blind"]["overall"]["psr"]
        rows.append(row)
    out = {"seeds": list(seeds), "split": split, "seed": seed, "episodes": episodes, "trainings": rows,
           "psr": across_trainings([r["psr"] for r in rows])}
    if all("blind_psr" in r for r in rows):
        out["blind_psr"] = across_trainings([r["blind_psr"] for r in rows])
        out["sighted_minus_blind"] = across_trainings([r["psr"] - r["blind_psr"] for r in rows])
    out["pooled"] = pool_reports(reports)
    return out


def _mean(m: dict) -> str:
    if m["ci"] is None:
        return f"{m['mean']:.1f} (one training: no interval)"
    return f"{m['mean']:.1f} [{m['ci'][0]:.1f}, {m['ci'][1]:.1f}] (sd {m['sd']:.1f} between trainings)"


def _diff(d: dict) -> str:
    n = f"{d['trainings'][1]} against {d['trainings'][0]} trainings"
    if d["ci"] is None:
        return f"{d['diff']:+.1f} points ({n}: no interval)"
    return f"{d['diff']:+.1f} points [{d['ci'][0]:+.1f}, {d['ci'][1]:+.1f}] ({n}, Welch, {d['df']:.1f} d.f.)"


def replicate_markdown(rep: dict) -> str:
    from jparking.eval.pool import pool_markdown

    blind = "blind_psr" in rep
    lines = [f"# One recipe, {len(rep['trainings'])} trainings", "",
             f"Each training's chosen round on the same {rep['episodes']} episodes ({rep['split']} split, seed "
             f"{rep['seed']}).", "",
             "| train.seed | validation worlds PSR by round | chosen round | PSR (%) |" + (" blind PSR (%) |" if blind else ""),
             "|---:|---|---:|---:|" + ("---:|" if blind else "")]
    for r in rep["trainings"]:
        worlds = " → ".join(f"{p:.1f}" for p in r["validation_worlds_psr"])
        cells = [str(r["train_seed"]), worlds, str(r["round"]), f"{r['psr']:.1f} [{r['psr_ci'][0]:.1f}, {r['psr_ci'][1]:.1f}]"]
        if blind:
            cells.append(f"{r['blind_psr']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## Across trainings", "",
              f"- PSR: {_mean(rep['psr'])}"]
    if blind:
        lines += [f"- blind PSR: {_mean(rep['blind_psr'])}",
                  f"- sighted − blind: {_mean(rep['sighted_minus_blind'])}"]
    lines += ["", "Mean over trainings with its 95% t interval from the spread between them (docs/metrics.md, "
              "\"Across trainings\"): what another training of the recipe is expected to give on such episodes.", ""]
    if "against" in rep:
        a = rep["against"]
        lines += [f"## This recipe − {a['other']}", "", *[f"- {label}: {_diff(a[k])}" for k, label in
                  (("psr", "PSR"), ("blind_psr", "blind PSR"), ("sighted_minus_blind", "sighted − blind")) if k in a],
                  "", "Difference of the means over trainings with Welch's 95% interval (docs/metrics.md).", ""]
    lines += [pool_markdown(rep["pooled"]).replace("# ", "## ", 1)]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m jparking.train.replicate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="YAML config of the recipe")
    ap.add_argument("--workdir", required=True, type=Path, help="directory of the trainings (resumed when it exists)")
    ap.add_argument("--seeds", required=True, type=int, nargs="+", help="training seeds (train.seed), one training each")
    ap.add_argument("--episodes", type=int, help="closed-loop episodes per training (default: eval.episodes)")
    ap.add_argument("--split", default="val", choices=("val", "test"),
                    help="worlds to evaluate on: val (validation worlds, to compare recipes; default) or test "
                         "(held-out worlds, the figures to report)")
    ap.add_argument("--seed", type=int, help="seed of the first evaluation world (default: eval.seed)")
    ap.add_argument("--blind-check", default="other-lot", choices=(*ABLATIONS[1:], "none"),
                    help="also run every episode with the cameras ablated (default: other-lot; none: skip)")
    ap.add_argument("--against", metavar="DIR",
                    help="another recipe's workdir (or its replicate.json), evaluated on the same episodes: "
                         "adds this recipe − that one, the difference of the means over trainings")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    cfg = command_config(ap, args.config, args.set)
    from jparking.train.dagger import Interrupted
    from jparking.train.trainer import NonFiniteLoss

    try:
        other = load_replicate(args.against) if args.against else None  # a bad path: before any training
        rep = replicate(cfg, args.workdir, args.seeds, args.episodes, args.split, args.seed,
                        None if args.blind_check == "none" else args.blind_check, progress=not args.no_progress)
        if other is not None:
            rep["against"] = against(rep, other, args.against)
    except Interrupted as e:
        print(f"replicate: {e}", file=sys.stderr)
        return 1
    except (UserError, FileNotFoundError, NonFiniteLoss) as e:  # anything else is a bug: its traceback
        print(f"replicate: error: {e}", file=sys.stderr)
        return 2
    md = replicate_markdown(rep)
    (args.workdir / "replicate.json").write_text(json.dumps(rep, indent=1) + "\n")
    (args.workdir / "replicate.md").write_text(md + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    from jparking.hostmem import run_command

    sys.exit(run_command(main))
