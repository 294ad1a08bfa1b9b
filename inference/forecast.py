"""Forecasting and scoring a trained BNSP on a split, from the history alone.

Standard sampling (DESIGN section 6): K goals, one joint trajectory sample per goal. Every agent visible
at the last observed frame is rolled out jointly, as each other's neighbours (predicted, never their
true future). ``k_env`` is global, so its K draws are taken once and shared by every chunk of windows.
"""
from __future__ import annotations

from typing import Callable

import torch

from bnsp_pyro.data.batch import F_FUT, H_OBS, SceneWindows
from bnsp_pyro.io import progress_bar
from bnsp_pyro.metrics import ade_fde
from bnsp_pyro.obstacles import ObstacleGrid
from bnsp_pyro.predictions import from_windows, model_to_world
from models import sites as S
from models.bnsp import BNSP, rollout_batch, sample_posterior_predictive, true_goals


def oracle_goals(win: SceneWindows, num_samples: int) -> torch.Tensor:
    """The true endpoint, K times: [K, W, A, 2] px. An ORACLE: label every number it produces."""
    goal, _ = true_goals(win)
    return goal.expand(num_samples, *goal.shape)


@torch.no_grad()
def forecast(bnsp: BNSP, windows: SceneWindows, grid: ObstacleGrid, num_samples: int, residual: bool,
             goals: Callable | str = "oracle", chunk: int = 32, device="cpu", progress: bool = False,
             desc: str = "forecast", record: bool = False, replay_model: bool = False,
             ground_truth_neighbours: bool = False, max_rows: int = 4096, goal_gain: float = 1.0,
             velocity_steps: int = 1):
    """K joint samples of every rolled-out agent's future.

    Args:
        windows: the split (its future is read only by ``goals="oracle"``).
        goals: ``"oracle"`` or ``goals(win_chunk, K) -> [K, w, a, 2]`` px (e.g. a goal sampler), or the
            goals of the whole split drawn once, [K, W, A, 2] px (:func:`draw_goals`; the same goals can
            then serve several forecasts and baselines).
        record: also return per-step coefficients and forces of the scored agents (``posterior.nc``).
        replay_model: replay the model on the guide's draws; the default takes the guide's identical
            rollout (half the cost; ``tests/test_model.py`` checks the two agree).
        ground_truth_neighbours: the paper's ORACLE setting: each agent sees the others at their true
            future positions (default False: everyone's prediction, from the history alone).
        goal_gain, velocity_steps: the forecast-time gain c on ``k_goal`` and initial-velocity window n
            (:meth:`inference.policy.ForecastPolicy.resolve`; 1, 1 = the model as trained).
        chunk, max_rows: a forward pass holds at most ``chunk`` consecutive windows and at most
            ``max_rows`` = K x windows x padded agents rows (see :func:`chunk_bounds`).

    Returns:
        pred float32 [K, W, A, F, 2] world units (CPU); with ``record``, ``(pred, rec)`` where ``rec`` has
        ``k_goal`` [K, N, F], ``k_col`` [K, N, F, Nn], ``neighbour_id`` [K, N, F, Nn] (-1 = none),
        ``F_goal``/``F_col``/``F_env`` [K, N, F, 2] px/s^2 and ``k_env`` [K], N = scored agents in
        window-major order (the order of ``predictions.npz``).
    """
    goal_fn = oracle_goals if isinstance(goals, str) and goals == "oracle" else goals
    grid = grid.to(device)
    k_env = torch.distributions.Normal(bnsp.mu_env.detach(), bnsp.sigma_env.detach()).sample((num_samples,))
    cond = {S.K_ENV: k_env.reshape(num_samples, 1, 1, 1).to(device)}
    out, recs = [], []
    nn_max = min(bnsp.cfg.physics.max_neighbours, max(windows.num_agents - 1, 1))
    for s, e in progress_bar(chunk_bounds(windows, num_samples, chunk, max_rows), progress, desc=desc,
                             leave=False):
        win = windows.index(torch.arange(s, e)).to(device)
        if isinstance(goal_fn, torch.Tensor):
            g = goal_fn[:, s:s + len(win), :win.num_agents]
        else:
            g = goal_fn(win, num_samples)
        rb = rollout_batch(win, grid, goal=g.to(device), observe_future=False,
                           ground_truth_neighbours=ground_truth_neighbours, goal_gain=goal_gain,
                           velocity_steps=velocity_steps)
        rec = {} if record else None
        px = sample_posterior_predictive(bnsp, rb, residual=residual, record=rec, condition=cond,
                                         replay_model=replay_model)  # [K, w, a, F, 2]
        world = model_to_world(win, px, window_dim=1)
        pad = windows.num_agents - world.shape[2]
        out.append(torch.nn.functional.pad(world, (0, 0, 0, 0, 0, pad)))
        if record:
            recs.append(_scored_record(win, rec, nn_max))
    pred = torch.cat(out, 1)
    if not record:
        return pred
    merged = {k: torch.cat([r[k] for r in recs], 1) for k in recs[0]}
    merged["k_env"] = k_env.cpu()
    return pred, merged


def chunk_bounds(windows: SceneWindows, num_samples: int, chunk: int, max_rows: int) -> list[tuple[int, int]]:
    """Split the windows into consecutive ``[start, end)`` chunks of at most ``chunk`` windows whose
    ``num_samples x windows x padded agents`` rows stay within ``max_rows`` (one window always fits).

    Why: the networks' largest activations are ``rows x 1024`` float32 (the LSTM gates). Above 8192 rows
    they pass the 32 MiB mmap threshold that :func:`bnsp_pyro.runtime.tune_allocator` sets, and every
    allocation then page-faults fresh memory: on zara1 at K = 20 that cost more time than the matrix
    products. Below ~2k rows the matrix products themselves run slower. The default 4096 (16 MiB
    activations) was measured fastest: the full zara1 forecast on every 4th test window, K = 20, two
    threads, took 16.6-16.8 s at 1024 rows, 12.9-14.1 s at 4096, 12.3-13.9 s at 8192 and 12.5-14.8 s at
    16384. Consecutive windows of a scene share most of their agents, so bounding rows also keeps the
    padding small. The chunks change which random numbers each sample draws, not the distribution.
    """
    per = windows.rolled.sum(1).clamp(min=1).tolist()  # agents of each window after trimming
    out, s, amax = [], 0, 0
    for i, a in enumerate(per):
        amax_new = max(amax, a)
        if i > s and ((i - s + 1) * amax_new * num_samples > max_rows or i - s + 1 > chunk):
            out.append((s, i))
            s, amax_new = i, a
        amax = amax_new
    if len(per):
        out.append((s, len(per)))
    return out


@torch.no_grad()
def draw_goals(windows: SceneWindows, goals: Callable, num_samples: int, chunk: int = 32) -> torch.Tensor:
    """Draw the goals of a whole split once: [K, W, A, 2] px (0 for padding agents), chunk by chunk."""
    out = []
    for s in range(0, len(windows), chunk):
        win = windows.index(torch.arange(s, min(s + chunk, len(windows))))
        g = goals(win, num_samples).cpu()
        out.append(torch.nn.functional.pad(g, (0, 0, 0, windows.num_agents - g.shape[2])))
    return torch.cat(out, 1)


def _scored_record(win: SceneWindows, rec: dict, nn_max: int) -> dict:
    w_idx, a_idx = win.scored.nonzero(as_tuple=True)

    def pick(key):  # list over steps of [K, w, a, ...] -> [K, n, F, ...]
        return torch.stack([v[:, w_idx, a_idx] for v in rec[key]], 2).cpu()

    k_col, idx, m = pick("k_col"), pick("neighbour_idx"), pick("neighbour_mask")
    ids_all = win.agent_id.cpu()[w_idx]  # [n, a]
    nid = torch.gather(ids_all[None, :, None, :].expand(idx.shape[0], -1, idx.shape[2], -1), -1, idx)
    nid = torch.where(m, nid, torch.full_like(nid, -1))
    k_col = torch.where(m, k_col, torch.full_like(k_col, float("nan")))
    padn = nn_max - k_col.shape[-1]
    return {"k_goal": pick("k_goal"), "k_col": torch.nn.functional.pad(k_col, (0, padn), value=float("nan")),
            "neighbour_id": torch.nn.functional.pad(nid, (0, padn), value=-1),
            "F_goal": pick("F_goal"), "F_col": pick("F_col"), "F_env": pick("F_env")}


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


@torch.no_grad()
def straight_lines_to_goals(windows: SceneWindows, goals: Callable, num_samples: int) -> torch.Tensor:
    """Baseline futures: each of K goals joined to the last observed position by a straight line at
    constant speed (the same goals and K as BNSP, so that the physics has to earn its place).

    Args:
        goals: ``goals(windows, K) -> [K, W, A, 2]`` px (e.g. :func:`inference.goals.model_goals`), or
            those goals already drawn ([K, W, A, 2] px, :func:`draw_goals`).

    Returns:
        float32 [K, W, A, F, 2] world units.
    """
    g = goals if isinstance(goals, torch.Tensor) else goals(windows, num_samples)  # [K, W, A, 2] px
    gw = model_to_world(windows, g, window_dim=1)  # [K, W, A, 2] world
    last = windows.world[:, :, 7]  # [W, A, 2]
    F = windows.world.shape[2] - 8
    frac = torch.arange(1, F + 1, dtype=torch.float32)[:, None]  / F  # [F, 1]
    return last[None, :, :, None] + frac * (gw - last[None])[:, :, :, None]  # [K, W, A, F, 2]


def seeded_windows(windows: SceneWindows, n: int, seed: int) -> SceneWindows:
    """The first ``n`` windows of a ``seed``-seeded permutation, in their original order (every validation subset of
    ``inference.svi``: one seed gives nested subsets, so model selection's 64 lie inside the goal gain's 192)."""
    sel = torch.randperm(len(windows), generator=torch.Generator().manual_seed(seed))[:n]
    return windows.index(sel.sort().values)


def goal_gain_scores(bnsp: BNSP, windows: SceneWindows, grid: ObstacleGrid, goals: torch.Tensor,
                     gains: tuple[float, ...], num_samples: int, seed: int, chunk: int = 32, device="cpu",
                     progress: bool = False, velocity_steps: tuple[int, ...] = (1,)) -> list[dict]:
    """Best-of-K ADE/FDE of BNSP (phase 1+2, predicted neighbours) at every pair of a forecast-time goal gain c
    and initial-velocity window n (gains outer).

    ``goals`` [K, W, A, 2] px are the same in every row, and the rollout noise is seeded the same
    (``torch.manual_seed(seed)`` before each forecast), so the rows differ by c and n alone.
    Returns ``[{"gain", "velocity_steps", "ade", "fde", "ade_mean", "fde_mean", "num_agents"}]``.
    """
    pairs = [(float(c), int(n)) for c in gains for n in velocity_steps]
    rows = []
    for c, n in progress_bar(pairs, progress, desc="goal gain"):
        torch.manual_seed(seed)
        pred = forecast(bnsp, windows, grid, num_samples, residual=True, goals=goals, chunk=chunk, device=device,
                        goal_gain=c, velocity_steps=n)
        rows.append({"gain": c, "velocity_steps": n, **score(windows, pred)})
    return rows


def constant_velocity(world: torch.Tensor, num_samples: int = 1, angle_std: float = 0.0,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """Constant-velocity futures from the last observed step, optionally with rotated velocities.

    Args:
        world: float [..., H + F, 2] or [..., H, 2] positions, world units (only steps H-2, H-1 are read).
        num_samples: K samples per agent.
        angle_std: std of the rotation angle in radians (0: deterministic CV, every sample identical).
        generator: random source for the angles.

    Returns:
        float32 [..., K, F, 2] futures, world units.
    """
    last = world[..., H_OBS - 1, :].double()  # [..., 2]
    step = last - world[..., H_OBS - 2, :].double()  # [..., 2] displacement per 0.4 s step
    step = step.unsqueeze(-2).expand(*step.shape[:-1], num_samples, 2)  # [..., K, 2]
    if angle_std > 0:
        theta = torch.randn(step.shape[:-1], generator=generator, dtype=torch.float64) * angle_std  # [..., K]
        c, s = theta.cos(), theta.sin()
        step = torch.stack([c * step[..., 0] - s * step[..., 1], s * step[..., 0] + c * step[..., 1]], -1)
    t = torch.arange(1, F_FUT + 1, dtype=torch.float64)[:, None]  # [F, 1]
    return (last.unsqueeze(-2).unsqueeze(-2) + t * step.unsqueeze(-2)).float()  # [..., K, F, 2]
