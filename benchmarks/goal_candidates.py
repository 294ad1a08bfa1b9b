"""How many goal candidates: the goal sampler's test-time candidate count, on trained runs.

``python -m benchmarks.goal_candidates --runs DIR [--scenes eth,hotel,zara1,zara2] [--candidates 1000,3000]
[--out DIR] [--jobs N]``

The goal sampler draws ``num_candidates`` endpoints per agent and reduces them to K = 20 goals
(``benchmarks/goal_reducer.py``). More candidates describe the endpoint distribution better, at a cost
linear in their number. Per finished run of ``benchmarks.accuracy`` (``DIR/<scene>``, trained weights
unchanged: the count is a test-time setting, ``inference.predict --num-candidates``) and per count:

1. **Validation**: best-of-20 endpoint FDE of both reducers on phase 0's fixed validation subset; the
   smaller one is the reducer used at that count (as ``inference.svi`` chooses it at the default count).
2. **Test**, with that reducer: the goals of every rolled-out agent (same seed at every count), BNSP
   (phase 1+2, predicted neighbours) and the straight lines to the same goals, scored on every scored agent
   of the test split: best-of-20 ADE/FDE, the goals' own best-of-20 FDE, the collision rate, and the time
   spent drawing the goals.

Writes ``OUT/goal_candidates.json`` and ``OUT/goal_candidates.md`` (default OUT ``benchmarks/results/goal_candidates``).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from benchmarks.goal_line_gap import _collisions
from benchmarks.goal_reducer import REDUCERS, _best_of_k, run_parser, run_scenes, scoring_setup
from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors


def scene_result(run: Path, counts: list[int], log=print) -> dict:
    from benchmarks.provenance import repo_relative
    from inference.forecast import draw_goals, forecast, straight_lines_to_goals
    from inference.goals import load_goal_sampler, model_goals
    from inference.predict import load_run
    from models.goal_sampler import endpoint_fde, validation_subset

    t0 = time.time()
    cfg, model = load_run(run)
    sampler = load_goal_sampler(run, cfg.goal)
    val = validation_subset(load_split(cfg.data, "val"), 2000, cfg.seed)
    test, grid, radius, K = scoring_setup(cfg)
    rows = {}
    for n in counts:
        sel = {r: endpoint_fde(sampler, val, K, num_candidates=n, reducer=r,
                               generator=torch.Generator().manual_seed(cfg.seed))["fde"] for r in REDUCERS}
        chosen = min(sel, key=sel.get)
        sampler.use_kmedians.fill_(chosen == "kmedians")
        t = time.time()
        goals = draw_goals(test, model_goals(sampler, num_candidates=n, seed=cfg.seed), K, chunk=cfg.eval_chunk)
        t_goals = time.time() - t
        line = straight_lines_to_goals(test, goals, K)
        g_ade, g_fde = _best_of_k(test, line)  # the lines end at the goals: their FDE is the goals' own
        torch.manual_seed(cfg.seed)
        pred = forecast(model, test, grid, K, residual=True, goals=goals, chunk=cfg.eval_chunk)
        b_ade, b_fde = _best_of_k(test, pred)
        rows[str(n)] = {"val_endpoint_fde": sel, "reducer": chosen, "bnsp_ade": b_ade, "bnsp_fde": b_fde,
                        "line_ade": g_ade, "goal_fde": g_fde, "bnsp_collision": _collisions(test, pred, radius),
                        "goal_sampling_s": t_goals, "wall_s": time.time() - t}
        log(f"[{run.name}] {n} candidates: val " + ", ".join(f"{r} {v:.4f}" for r, v in sel.items())
            + f" -> {chosen}; test BNSP {b_ade:.4f}/{b_fde:.4f}, line {g_ade:.4f}/{g_fde:.4f}, goals {t_goals:.0f} s")
    return {"run": repo_relative(run), "data": cfg.data, "units": test.scenes[0].unit, "K": K,
            "num_scored": int(test.num_scored), "num_rolled": int(test.rolled.sum()), "val_agents": int(val.num_scored),
            "counts": rows, "wall_time_s": time.time() - t0}


def markdown(results: dict, meta: dict) -> str:
    lines = ["# Goal candidates per agent (`python -m benchmarks.goal_candidates`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min. "
             f"Runs: `{meta['runs']}` (trained weights unchanged; the candidate count is a test-time setting). "
             "At each count the reducer is the one with the smaller validation score; best-of-20 over every scored "
             "test agent; m for ETH/UCY, px for SDD. Goal time: drawing K = 20 goals for every rolled-out test agent, "
             "one torch thread.", "",
             "| scene | candidates | val endpoint FDE k-means / k-medians | reducer | test BNSP ADE/FDE | "
             "goal line ADE | goals' FDE | collisions | goal time s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s, r in results.items():
        for n, c in r["counts"].items():
            v = c["val_endpoint_fde"]
            lines.append(f"| {s} | {n} | {v['kmeans']:.4f} / {v['kmedians']:.4f} | {c['reducer']} | "
                         f"{c['bnsp_ade']:.4f}/{c['bnsp_fde']:.4f} | {c['line_ade']:.4f} | {c['goal_fde']:.4f} | "
                         f"{100 * c['bnsp_collision']:.2f}% | {c['goal_sampling_s']:.0f} |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    ap = run_parser("goal_candidates", __doc__, "eth,hotel,zara1,zara2")
    ap.add_argument("--candidates", default="1000,3000", help="comma list of candidate counts (each > 20)")
    args = ap.parse_args(argv)
    try:
        args.candidates = [int(v) for v in args.candidates.split(",") if v.strip()]
    except ValueError:
        raise DataError(f"--candidates: expected a comma list of integers, got {args.candidates!r}") from None
    if not args.candidates or min(args.candidates) <= 20:
        raise DataError("--candidates: every count must exceed K = 20 (at most 20 there is nothing to reduce)")
    args.scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    return args


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    return run_scenes("goal_candidates", scene_result, Path(args.runs), args.scenes, args, argv, markdown,
                      args.candidates)


if __name__ == "__main__":
    main()
