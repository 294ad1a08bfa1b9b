"""Where the physics loses to straight lines to the same goals, and what the goal order does to collisions.

``python -m benchmarks.goal_line_gap --run DIR [--split test|val] [--velocity-steps 1,4] [--out FILE]``

A diagnostic of a trained run (``python -m inference.svi``): does the physics beat the goal sampler + straight
line on every scene? It draws the run's K = 20 model goals once (the same goals for every row below) and forecasts
the split with them:

* ``order`` (``--orders``): ``decollided``, the goals as the run's forecast policy draws them by default (sorted by
  bearing in each agent's heading frame, then permuted to lower the conflicts of the joint samples' straight paths);
  ``ordered``, by bearing only; or ``unordered`` (the reducer's order). An agent's own best-of-K numbers cannot change
  with the order; the joint scene samples, and so the collision rate, do.
* ``velocity_steps`` n: the rollout's initial velocity is the mean of the last n observed steps (the model was
  trained with n = 1; the goals are drawn before, from the unchanged history). It tests whether a noisy last step is
  what bends the paths.

Per row: best-of-20 ADE/FDE of BNSP (phase 1+2) and of the straight lines to the same goals, both by the
agents' observed speed, and the collision rate of both (0.2 m discs, sample ``k`` of every agent together).
Everything is computed on the split's scored agents, none filtered. Writes JSON (``--out``, default
``DIR/goal_line_gap_<split>.json``) and prints a table.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.data.batch import DT
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.metrics import collision_rate
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows

ORDERS = ("decollided", "ordered", "unordered")
SPEED_BINS = ((0.0, 0.1), (0.1, 0.3), (0.3, 0.8), (0.8, float("inf")))  # world units per second


def _per_agent(windows, pred_world):
    a = from_windows(windows, pred_world, layout="KWA")
    pred, gt, obs = (np.asarray(a[k]) for k in ("pred", "gt", "obs"))  # [N, K, F, 2], [N, F, 2], [N, H, 2]
    d = np.linalg.norm(pred - gt[:, None], axis=-1)  # [N, K, F]
    return d.mean(-1).min(1), d[..., -1].min(1), obs


def _collisions(windows, pred_world, radius: float) -> float:
    sc = windows.scored
    return float(collision_rate(pred_world[:, :, :sc.shape[1]], sc, radius)["rate"])


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.goal_line_gap", description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="run directory of python -m inference.svi (with a goal sampler)")
    ap.add_argument("--split", default="test", choices=["val", "test"])
    ap.add_argument("--velocity-steps", default="1,4", help="comma list of n (1 = the model as trained)")
    ap.add_argument("--out", help="JSON path (default DIR/goal_line_gap_<split>.json)")
    ap.add_argument("--chunk", type=int, default=32)
    ap.add_argument("--orders", default="decollided,ordered,unordered",
                    help=f"comma list of {', '.join(ORDERS)}")
    args = ap.parse_args(argv)
    args.orders = [o.strip() for o in args.orders.split(",") if o.strip()]
    bad = [o for o in args.orders if o not in ORDERS]
    if bad or not args.orders:
        raise DataError(f"--orders: {', '.join(bad) or 'empty'}: expected a comma list of {', '.join(ORDERS)}")
    try:
        args.velocity_steps = [int(s) for s in args.velocity_steps.split(",") if s.strip()]
    except ValueError:
        raise DataError(f"--velocity-steps {args.velocity_steps!r}: expected a comma list of integers") from None
    if not args.velocity_steps or min(args.velocity_steps) < 1 or max(args.velocity_steps) > 7:
        raise DataError("--velocity-steps: each n must be between 1 and 7 (8 observed positions)")
    return args


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    from inference.forecast import draw_goals, forecast, straight_lines_to_goals
    from inference.api import Forecaster
    from inference.goals import model_goals

    run = Path(args.run)
    if not (run / "config.json").exists():
        raise DataError(f"{run}: not a run directory (no config.json)")
    t0 = time.time()
    fc = Forecaster.load(run)
    cfg, model = fc.cfg, fc.model
    windows = load_split(cfg.data, args.split)
    grid = grid_for_scenes(windows.scenes, cfg.model.physics)
    radius = float(windows.scenes[0].collision_radius)
    K = cfg.test_samples
    print(f"{run} {cfg.data} {args.split}: {windows.summary()}, K={K}")
    goals = {}
    for order in args.orders:
        pol = replace(fc.policy, order_by_bearing=order != "unordered", decollide=order == "decollided")
        goals[order] = draw_goals(windows, model_goals(fc.sampler, pol, seed=cfg.seed), K,
                                  chunk=cfg.eval_chunk)
    rows = []
    for order, g in goals.items():
        line = straight_lines_to_goals(windows, g, K)
        al, fl, obs = _per_agent(windows, line)
        speed = np.linalg.norm(obs[:, -1] - obs[:, -2], axis=-1) / DT
        line_col = _collisions(windows, line, radius)
        for n in args.velocity_steps:
            torch.manual_seed(cfg.seed)
            pred = forecast(model, windows, grid, K, residual=True, goals=g, chunk=args.chunk, velocity_steps=n)
            ab, fb, _ = _per_agent(windows, pred)
            bins = []
            for lo, hi in SPEED_BINS:
                k = (speed >= lo) & (speed < hi)
                bins.append({"speed": [lo, hi], "agents": int(k.sum()),
                             "bnsp_ade": float(ab[k].mean()) if k.any() else None,
                             "line_ade": float(al[k].mean()) if k.any() else None})
            row = {"order": order, "velocity_steps": n, "bnsp_ade": float(ab.mean()), "bnsp_fde": float(fb.mean()),
                   "line_ade": float(al.mean()), "line_fde": float(fl.mean()),
                   "bnsp_collision": _collisions(windows, pred, radius), "line_collision": line_col,
                   "by_speed": bins}
            rows.append(row)
            print(f"  goals {order:9s} initial velocity over {n} step(s): BNSP {row['bnsp_ade']:.4f}/"
                  f"{row['bnsp_fde']:.4f}  line {row['line_ade']:.4f}/{row['line_fde']:.4f}  collisions BNSP "
                  f"{100 * row['bnsp_collision']:.2f}%  line {100 * line_col:.2f}%")
            for b in bins:
                if b["agents"]:
                    print(f"      speed [{b['speed'][0]}, {b['speed'][1]}) ({b['agents']} agents): "
                          f"BNSP {b['bnsp_ade']:.4f}  line {b['line_ade']:.4f}")
    out = Path(args.out) if args.out else run / f"goal_line_gap_{args.split}.json"
    result = {"run": str(run), "data": cfg.data, "split": args.split, "K": K, "num_agents": int(len(al)),
              "units": windows.scenes[0].unit, "rows": rows, "wall_time_s": time.time() - t0}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
