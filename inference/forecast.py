"""Forecasting and scoring a trained BNSP on a split (oracle goals until the goal sampler lands)."""
from __future__ import annotations

import numpy as np
import torch
from tqdm.auto import tqdm

from bnsp_pyro.data.batch import SceneWindows
from bnsp_pyro.metrics import ade_fde
from bnsp_pyro.obstacles import ObstacleGrid
from bnsp_pyro.predictions import from_windows, model_to_world
from models.bnsp import BNSP, rollout_batch, sample_posterior_predictive, true_goals


@torch.no_grad()
def forecast(bnsp: BNSP, windows: SceneWindows, grid: ObstacleGrid, num_samples: int, residual: bool,
             goals: str = "oracle", chunk: int = 32, device="cpu", progress: bool = False,
             desc: str = "forecast") -> torch.Tensor:
    """K joint samples of every rolled-out agent's future, from the history alone.

    Args:
        windows: the split (its future is only read for ``goals="oracle"``).
        goals: ``"oracle"`` (the true endpoint, labelled as an oracle wherever it is printed).

    Returns:
        float32 [K, W, A, F, 2] world units (CPU).
    """
    if goals != "oracle":
        raise NotImplementedError("only oracle goals are available until the goal sampler exists")
    grid = grid.to(device)
    out = []
    starts = range(0, len(windows), chunk)
    for s in tqdm(starts, desc=desc, disable=not progress, leave=False):
        idx = torch.arange(s, min(s + chunk, len(windows)))
        win = windows.index(idx).to(device)
        goal, _ = true_goals(win)
        rb = rollout_batch(win, grid, goal=goal.expand(num_samples, *goal.shape), observe_future=False)
        px = sample_posterior_predictive(bnsp, rb, residual=residual)  # [K, w, a, F, 2]
        world = model_to_world(win, px, window_dim=1)
        pad = windows.num_agents - world.shape[2]
        out.append(torch.nn.functional.pad(world, (0, 0, 0, 0, 0, pad)))
    return torch.cat(out, 1)


def score(windows: SceneWindows, pred_world: torch.Tensor) -> dict:
    """Best-of-K and sample-mean ADE/FDE of the scored agents (world units)."""
    arr = from_windows(windows, pred_world, layout="KWA")
    m = ade_fde(arr["pred"], arr["gt"])
    return {"ade": float(m["ade"]), "fde": float(m["fde"]), "ade_mean": float(m["ade_mean"]),
            "fde_mean": float(m["fde_mean"]), "num_agents": int(arr["pred"].shape[0])}


def straight_line_to_goal(windows: SceneWindows) -> dict:
    """Oracle baseline: a straight line from the last observed position to the true endpoint at constant
    speed (world units)."""
    w = windows.world
    last, end = w[:, :, 7:8], w[:, :, -1:]
    F = w.shape[2] - 8
    frac = torch.arange(1, F + 1, dtype=w.dtype)[:, None] / F
    line = last + frac * (end - last)  # [W, A, F, 2]
    return score(windows, line[None])
