"""The collision physics' radius, neighbour rule and prior, derived from validation rollouts of the physics alone.

``python -m benchmarks.physics_scan [--data eth_ucy:zara1] [--windows 800] [--out FILE]``

No network and no training: every rolled-out agent of a seeded subset of the **validation** split is rolled out
12 steps by the force model with constant coefficients (``k_goal`` = the prior mean 1.1216 1/s, ``k_env`` = the
prior mean 65, ``k_col`` a constant in m/s^2 on every neighbour pair), the radii in metres converted per scene
(:mod:`bnsp_pyro.physics`). Two kinds of goal:

* ``true``: the training destinations (the true endpoints): the path that went around the others is already in
  the goal, so any repulsion can only cost ADE (what phase 1 sees when it trains on true endpoints);
* ``cv``: the constant-velocity point 12 steps ahead, a goal that does not know who is in the way (what a sampled
  goal is like at forecast time).

Rows: ``r_col_m`` x neighbour rule (``approaching_only`` or the reference range + field of view) x ``anticipation_s``
(the potential at the current distance or at the predicted closest approach within 1 s) x ``contact_radius_m``
(whether neighbours closer than 0.5 m count in any direction) x ``k_col``.
Each row has the scored agents' ADE/FDE (world units) and the joint collision rate at 0.2 m (sample = the one
deterministic rollout of everyone together), beside the ground truth's rate on the same windows. Writes JSON
(default ``benchmarks/results/physics_scan/<experiment>.json``) and prints a table.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro import physics
from bnsp_pyro.data import experiment_name, load_split
from bnsp_pyro.data.batch import DT, F_FUT, H_OBS
from bnsp_pyro.errors import cli_errors
from bnsp_pyro.metrics import collision_rate
from bnsp_pyro.obstacles import environment_direction_at, grid_for_scenes
from models.bnsp import PriorConfig, fill_history, true_goals

R_COL_M = (0.3, 0.5)
ANTICIPATION_S = (0.0, 1.0)   # 0 = the current distance
CONTACT_M = (0.0, 0.5)        # 0 = no personal space (the neighbour rule alone)
K_COL = (0.0, 0.5, 1.0, 2.0, 4.0)  # m/s^2


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.physics_scan", description=__doc__.split("\n")[0])
    ap.add_argument("--data", default="eth_ucy:zara1", help="data spec; its validation split is used")
    ap.add_argument("--windows", type=int, default=800, help="seeded subset of the validation windows")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="JSON file (default benchmarks/results/physics_scan/<name>.json)")
    return ap.parse_args(argv)


def rollout(win, grid, goal, pc: physics.PhysicsConfig, k_col: float, prior: PriorConfig) -> torch.Tensor:
    """The physics alone from the last observed state, constant coefficients: [W, A, F, 2] px."""
    hist = fill_history(win.pos[:, :, :H_OBS], win.mask[:, :, :H_OBS])
    ppm = grid.scale(win.scene_idx)
    p, v = hist[:, :, -1], (hist[:, :, -1] - hist[:, :, -2]) / DT
    out = []
    for t in range(1, F_FUT + 1):
        gdir = physics.goal_direction(p, v, goal, F_FUT - (t - 1), DT)
        idx, m = physics.neighbours(p, v, win.rolled, pc, px_per_m=ppm[:, None, None])
        cdir = physics.collision_directions(p, idx, m, physics.radius_px(pc.r_col_m, ppm)[:, None, None, None], vel=v,
                                             anticipation=pc.anticipation_s)
        fcol = ppm[:, None, None] * (k_col * cdir * m[..., None]).sum(-2)
        fenv = prior.k_env_mean * environment_direction_at(grid, win.scene_idx, p, v, pc, win.rolled)
        force = physics.clamp_force(prior.k_goal_mean * gdir + fcol + fenv, pc.max_force)
        p, v, _ = physics.step(p, v, force, DT)
        out.append(p)
    return torch.stack(out, 2)


def to_world(win, px: torch.Tensor) -> torch.Tensor:
    world = np.zeros(px.shape, np.float64)
    for s, info in enumerate(win.scenes):
        rows = (win.scene_idx == s).numpy()
        if rows.any():
            world[rows] = info.transform.to_world(px[rows].numpy())
    return torch.as_tensor(world, dtype=torch.float32)


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    t0 = time.time()
    win = load_split(args.data, "val")
    sel = torch.randperm(len(win), generator=torch.Generator().manual_seed(args.seed))[:args.windows]
    win = win.index(sel.sort().values)
    grid = grid_for_scenes(win.scenes)
    radius = float(win.scenes[0].collision_radius)
    hist = fill_history(win.pos[:, :, :H_OBS], win.mask[:, :, :H_OBS])
    goals = {"true": true_goals(win)[0],
             "cv": hist[:, :, -1] + (hist[:, :, -1] - hist[:, :, -2]) * F_FUT}
    prior = PriorConfig()
    gt = float(collision_rate(win.world[:, :, H_OBS:], win.scored, radius)["rate"])
    print(f"{args.data} validation: {win.summary()}; ground-truth collision rate {100 * gt:.2f}% at {radius:g}")
    rows = []
    settings = [(r, a, tau, c) for r in R_COL_M for a in (True, False) for tau in ANTICIPATION_S for c in CONTACT_M]
    for goal_name, goal in goals.items():
        for k in K_COL:
            for r, approaching, tau, contact in (settings[:1] if k == 0 else settings):  # k 0: no force, one rollout
                pc = dataclasses.replace(physics.PhysicsConfig(), r_col_m=r, approaching_only=approaching,
                                         anticipation_s=tau, contact_radius_m=contact)
                world = to_world(win, rollout(win, grid, goal, pc, k, prior))
                err = (world - win.world[:, :, H_OBS:]).norm(dim=-1)[win.scored]  # [n, F]
                row = {"goal": goal_name, "r_col_m": r, "approaching_only": approaching, "anticipation_s": tau,
                       "contact_radius_m": contact, "k_col": k, "ade": float(err.mean()),
                       "fde": float(err[:, -1].mean()),
                       "collision": float(collision_rate(world, win.scored, radius)["rate"])}
                rows.append(row)
                print(f"  {goal_name:4s} r_col {r:.1f} m {'approaching' if approaching else 'range+fov  '} "
                      f"anticipation {tau:.0f} s contact {contact:.1f} m k_col {k:3.1f}: ADE {row['ade']:.4f} "
                      f"FDE {row['fde']:.4f} collisions {100 * row['collision']:.2f}%", flush=True)
    res = {"command": f"python -m benchmarks.physics_scan --data {args.data} --windows {args.windows} "
                      f"--seed {args.seed}",
           "data": args.data, "split": "val", "windows": len(win), "scored": win.num_scored,
           "collision_radius": radius, "ground_truth_collision": gt,
           "px_per_m": {s.name: s.px_per_m for s in win.scenes}, "k_goal": prior.k_goal_mean,
           "k_env": prior.k_env_mean, "rows": rows, "wall_time_s": time.time() - t0}
    out = Path(args.out or f"benchmarks/results/physics_scan/{experiment_name(args.data)}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    main()
