"""A forecast-time gain on the goal attraction, measured on trained runs with sampled goals.

``python -m benchmarks.goal_gain --runs DIR [--scenes eth,hotel,univ,zara1,zara2,sdd] [--gains 1,1.25,1.5,2]
[--val-windows 192] [--out DIR] [--jobs N]``

Phase 1 learns ``q(k_goal)`` with every agent's *true* endpoint as its goal (and selects its checkpoint on
validation ADE given the true endpoints). At test time the goals are the goal sampler's K guesses, so the
relaxation towards a goal that phase 1 found best need not be the best one for best-of-K forecasts. The
model's buffer ``goal_gain`` = c scales the guide's ``q(k_goal_t)`` to ``Normal(c mu, c sigma)``, i.e. every
``k_goal`` draw by c (``models.bnsp``). Runs trained before 99ac50f have c = 1; since then ``inference.svi``
chooses c on validation after phase 2 (``TrainConfig.goal_gains``, the same measurement as step 1 below, on
the same subset) and keeps it in the checkpoint. The gains here are absolute values of c, whatever the run
chose; the initial-velocity window n is the run's own (``TrainConfig.velocity_steps``, chosen with c). Per finished run of ``benchmarks.accuracy`` (``DIR/<scene>``, weights unchanged):

1. **Validation only**: best-of-20 ADE/FDE of BNSP (phase 1+2, predicted neighbours, model goals drawn by the
   run's sampler with its seed) at each gain, on a seeded subset of ``--val-windows`` validation windows.
   The smallest ADE is the gain that validation would choose.
2. **Test**: the same at each gain on every scored test agent, none filtered, with the run's own test goals
   (``test_goals.npz``), and the straight lines to those goals (``inference.baselines --model goal-line``).

The rollout noise is seeded the same at every gain (``torch.manual_seed(seed)`` before each forecast).
Writes ``OUT/goal_gain.json`` and ``OUT/goal_gain.md`` (default OUT ``benchmarks/results/goal_gain``).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from benchmarks.goal_reducer import _best_of_k, run_parser, run_scenes
from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.obstacles import grid_for_scenes

ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")


def _gain_rows(model, windows, grid, goals, gains, K, seed, chunk) -> dict:
    from inference.forecast import goal_gain_scores

    rows = goal_gain_scores(model, windows, grid, goals, gains, K, seed, chunk=chunk)
    return {f"{r['gain']:g}": {"ade": r["ade"], "fde": r["fde"]} for r in rows}


def scene_result(run: Path, gains: tuple[float, ...], val_windows: int, log=print) -> dict:
    from benchmarks.provenance import repo_relative
    from inference.forecast import seeded_windows, straight_lines_to_goals
    from inference.goals import draw_run_goals
    from inference.predict import load_run

    t0 = time.time()
    cfg, model = load_run(run)
    K = cfg.test_samples
    val = seeded_windows(load_split(cfg.data, "val"), val_windows, cfg.seed)  # inference.svi's goal-gain subset
    out = {}
    for split, win in (("val", val), ("test", load_split(cfg.data, "test"))):
        t = time.time()
        grid = grid_for_scenes(win.scenes, cfg.model.physics)
        goals, goals_from = draw_run_goals(run, win, cfg, K, "cpu")
        rows = _gain_rows(model, win, grid, goals, gains, K, cfg.seed, cfg.eval_chunk)
        line = _best_of_k(win, straight_lines_to_goals(win, goals, K))
        out[split] = {"gains": rows, "goal_line": {"ade": line[0], "fde": line[1]}, "num_scored": int(win.num_scored),
                      "goals_from": goals_from, "wall_s": time.time() - t}
        log(f"[{run.name}] {split} ({win.num_scored} scored agents, {time.time() - t:.0f} s): "
            + " | ".join(f"c={c}: {r['ade']:.4f}/{r['fde']:.4f}" for c, r in rows.items())
            + f" | goal line {line[0]:.4f}/{line[1]:.4f}", flush=True)
    chosen = min(out["val"]["gains"], key=lambda c: out["val"]["gains"][c]["ade"])
    return {"run": repo_relative(run), "data": cfg.data, "units": val.scenes[0].unit, "K": K,
            "val_windows": int(len(val)), "selected": chosen, **out, "wall_time_s": time.time() - t0}


def markdown(results: dict, meta: dict) -> str:
    gains = list(next(iter(results.values()))["test"]["gains"])
    lines = ["# Goal-attraction gain at forecast time (`python -m benchmarks.goal_gain`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min. "
             f"Runs: `{meta['runs']}` (trained weights unchanged; c scales every k_goal draw). Best-of-20 ADE/FDE, "
             "model goals, predicted neighbours; test: every scored agent; m for ETH/UCY, px for SDD. "
             "The selection uses validation data only.", "",
             "| scene | split | " + " | ".join(f"c = {c}" for c in gains) + " | goal line | selected on val |",
             "|---|---|" + "---|" * len(gains) + "---|---|"]
    for s, r in results.items():
        for split in ("val", "test"):
            cells = [f"{r[split]['gains'][c]['ade']:.4f}/{r[split]['gains'][c]['fde']:.4f}" for c in gains]
            gl = r[split]["goal_line"]
            lines.append(f"| {s} | {split} ({r[split]['num_scored']}) | " + " | ".join(cells)
                         + f" | {gl['ade']:.4f}/{gl['fde']:.4f} | {r['selected'] if split == 'val' else ''} |")
    eu = [s for s in ETH_UCY if s in results]
    if len(eu) == len(ETH_UCY):
        def avg(pick):
            return "/".join(f"{np.mean([p[k] for p in pick]):.4f}" for k in ("ade", "fde"))
        lines.append("")
        for c in gains:
            lines.append(f"- ETH/UCY test average at c = {c}: {avg([results[s]['test']['gains'][c] for s in eu])}")
        lines.append("- ETH/UCY test average, c selected per experiment on validation: "
                     + avg([results[s]["test"]["gains"][results[s]["selected"]] for s in eu]))
        lines.append(f"- goal line: {avg([results[s]['test']['goal_line'] for s in eu])}")
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> dict:
    ap = run_parser("goal_gain", __doc__, "eth,hotel,univ,zara1,zara2,sdd")
    ap.add_argument("--gains", default="1,1.25,1.5,2", help="comma-separated gains c > 0 (1 = the trained model)")
    ap.add_argument("--val-windows", type=int, default=192, help="seeded subset of validation windows")
    ap.set_defaults(out="benchmarks/results/goal_gain")
    args = ap.parse_args(argv)
    try:
        gains = tuple(float(g) for g in args.gains.split(",") if g.strip())
    except ValueError:
        raise DataError(f"--gains {args.gains!r}: expected comma-separated numbers") from None
    if not gains or min(gains) <= 0:
        raise DataError(f"--gains {args.gains!r}: expected numbers > 0")
    if args.val_windows < 1:
        raise DataError("--val-windows must be >= 1")
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    return run_scenes("goal_gain", scene_result, Path(args.runs), scenes, args, argv, markdown, gains,
                      args.val_windows)


if __name__ == "__main__":
    main()
