"""Faithfulness of the force attribution: does removing the neighbour the model blames move the forecast most?

``python -m benchmarks.counterfactual --run DIR [--run DIR ...] [--split test] [--out FOLDER]``

For every scored agent of the split with at least two neighbours in her forecast, the scene is forecast again
twice (:func:`inference.counterfactual.faithfulness`): without the neighbour with the largest attributed collision
force on her, and without a random other neighbour of hers (seeded), with the run's own test-forecast goals held
fixed and common random numbers, so a shift is the removal's effect alone. Reported per run: the fraction of
agents where the top removal moves her forecast more (a faithful attribution is well above 0.5), with its
binomial standard error, the mean shifts of both removals (world units) and the median of their ratio, and how
many agents had fewer than two neighbours (they cannot be scored; none is filtered otherwise).

Writes ``counterfactual.json`` and ``counterfactual.md`` (default ``benchmarks/results/counterfactual``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from bnsp_pyro.data.paths import REPO_ROOT
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.runtime import machine

DEFAULT_OUT = REPO_ROOT / "benchmarks" / "results" / "counterfactual"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.counterfactual", description=__doc__.split("\n")[0])
    ap.add_argument("--run", action="append", required=True, help="run directory of python -m inference.svi "
                    "(repeatable)")
    ap.add_argument("--split", default="test", choices=["val", "test"])
    ap.add_argument("--seed", type=int, default=0, help="the common random numbers and the random neighbours")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help="folder for counterfactual.{json,md}")
    return ap.parse_args(argv)


def score_run(run: Path, split: str, seed: int, log=print) -> dict:
    """:func:`inference.counterfactual.faithfulness` of one run on its split, with the run's forecast goals."""
    from bnsp_pyro.data import load_split
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.api import Forecaster
    from inference.counterfactual import faithfulness
    from inference.goals import draw_run_goals

    if not (run / "config.json").is_file():
        raise DataError(f"{run}: not a run directory (no config.json)")
    t0 = time.time()
    fc = Forecaster.load(run)
    cfg = fc.cfg
    windows = load_split(cfg.data, split)
    K = cfg.test_samples
    log(f"[{run.name}] {cfg.data} {split}: {windows.summary()}, K={K}")
    if (run / "goal_sampler.pt").is_file():
        goals, source = draw_run_goals(run, windows, cfg, fc.policy, K, log=log)
    else:
        from inference.forecast import oracle_goals

        goals, source = oracle_goals(windows, K), "ORACLE (true endpoints: the run has no goal sampler)"
    res = faithfulness(fc.model, windows, grid_for_scenes(windows.scenes, cfg.model.physics), goals,
                       fc.policy.resolve(windows), seed=seed, progress=True, log=log)
    res.update(run=str(run), data=cfg.data, split=split, goals=source, units=windows.scenes[0].unit,
               wall_time_s=time.time() - t0)
    if res["agents"]:
        log(f"[{run.name}] top removal moves her more for {res['top_moves_more']:.3f} "
            f"(s.e. {res['top_moves_more_se']:.3f}) of {res['agents']} agents; mean shift top "
            f"{res['shift_top']:.4g}, random {res['shift_random']:.4g} {res['units']} "
            f"({res['agents_without_two_neighbours']} agents with fewer than two neighbours)")
    return res


def markdown(rows: list[dict], command: str) -> str:
    lines = ["# Faithfulness of the collision-force attribution", "",
             "Per scored agent with two or more neighbours in her forecast: the scene forecast again without the "
             "neighbour with the largest attributed collision force on her, and without a random other neighbour "
             "(same goals, common random numbers; `inference.counterfactual`). A faithful attribution moves her "
             "more with the top removal for well over half of the agents.", "",
             f"`{command}`", "",
             "| run | data | agents | fewer than 2 neighbours | top moves her more | s.e. | mean shift top | "
             "mean shift random | median ratio top / random | goals |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if not r["agents"]:
            lines.append(f"| {Path(r['run']).name} | {r['data']} | 0 | {r['agents_without_two_neighbours']} | "
                         f"| | | | | {r['goals']} |")
            continue
        lines.append(f"| {Path(r['run']).name} | {r['data']} | {r['agents']} | {r['agents_without_two_neighbours']} "
                     f"| {r['top_moves_more']:.3f} | {r['top_moves_more_se']:.3f} | {r['shift_top']:.4g} {r['units']} "
                     f"| {r['shift_random']:.4g} {r['units']} | {r['shift_ratio_median']:.3g} | {r['goals']} |")
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> dict:
    import sys

    args = parse_args(argv)
    torch.set_num_threads(1)
    t0 = time.time()
    rows = [score_run(Path(r), args.split, args.seed) for r in args.run]
    command = "python -m benchmarks.counterfactual " + " ".join(sys.argv[1:] if argv is None else argv)
    result = {"rows": rows, "command": command, "machine": machine(), "wall_time_s": time.time() - t0}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "counterfactual.json").write_text(json.dumps(result, indent=1))
    (out / "counterfactual.md").write_text(markdown(rows, command))
    print(f"wrote {out / 'counterfactual.json'} and {out / 'counterfactual.md'}")
    return result


if __name__ == "__main__":
    main()
