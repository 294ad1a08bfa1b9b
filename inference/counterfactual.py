"""Counterfactual explanations: one pedestrian forecast again with one neighbour removed (or without the
environment), beside what the forces attributed to that neighbour.

"Why did she steer?" has a testable form: if the model says neighbour j pushed her, forecasting the same scene
without j should move her forecast, and more than removing a neighbour it says did little.
:func:`counterfactual` answers it for one pedestrian (``inference.diagnostics`` and
``notebooks/force_confidence.ipynb`` draw it); :func:`faithfulness` scores the attribution over a whole split
(``python -m benchmarks.counterfactual``).

How the two forecasts are made comparable:

* **The same goals.** The K goals are drawn once from the factual history and held fixed: the question is what
  the forces did, not where she wanted to go.
* **Common random numbers.** Every draw of the rollout is ``loc + scale * eps`` from one fixed table of standard
  normals (:class:`CommonNoise`): ``k_goal_t`` and the residual ``z_t`` per (sample, agent, step), ``k_col_t`` per
  (sample, ordered pair of agents, step), whatever slot the pair occupies, and ``k_env`` per sample. A removal
  that changes no force therefore changes no sample at all, and a shift is the removal's effect alone, not noise.
* **Removing an agent** takes it out of the scene for the whole forecast: it is not rolled out and is nobody's
  neighbour (every other agent, not only her, feels its absence, as it would in the scene).
* **Removing the environment** sets ``k_env`` to 0 (no obstacle force), everything else unchanged.

Attribution (:func:`neighbour_forces`): the collision force neighbour j exerts on agent i at step t of sample k is
``k_col_ij exp(-|r_ij| / r_col)`` along ``r_ij / |r_ij|`` (positive = repulsion; ``r_ij`` the anticipated
displacement of the physics), from the factual rollout's own draws and states (its record). Everything is
vectorised over samples, agents, neighbours and the counterfactual copies of a window (which ride the window dim);
the loop is over time steps inside the rollout.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from pyro.poutine.messenger import Messenger
from torch import Tensor

from bnsp_pyro.data.batch import F_FUT, H_OBS, SceneWindows
from bnsp_pyro.nets import underlying_normal
from bnsp_pyro.predictions import model_to_world
from models import sites as S
from models.bnsp import BNSP, rollout_batch, sample_posterior_predictive

ENVIRONMENT = "environment"  # the removal that sets k_env to 0


class CommonNoise(Messenger):
    """Take every ``k_goal_t``, ``k_col_t`` and ``z_residual_t`` of a rollout as ``loc + scale * eps`` (its
    exponential for a lognormal ``k_col``) from fixed standard normals shared by every copy of a window (the
    window dim of the rollout).

    Args:
        eps_goal: [F, K, 1, A, 1]; eps_z: [F, K, 1, A, 1, Z]; eps_pair: [F, K, 1, A, A], the draw of ordered pair
            (i, j), picked by each slot's neighbour index (the model passes it in the site's ``infer``).
    """

    def __init__(self, eps_goal: Tensor, eps_z: Tensor, eps_pair: Tensor):
        super().__init__()
        self.eps = {S.K_GOAL: eps_goal, S.Z_RESIDUAL: eps_z, S.K_COL: eps_pair}

    def _pyro_sample(self, msg) -> None:
        base, _, t = msg["name"].rpartition("_")
        if base not in self.eps or msg["is_observed"] or not t.isdigit():
            return
        eps = self.eps[base][int(t) - 1]
        normal, lognormal = underlying_normal(msg["fn"])
        if base == S.K_COL:
            idx = msg["infer"]["neighbour_idx"]  # [K, C, A, N]
            eps = eps.expand(*idx.shape[:-1], eps.shape[-1]).gather(-1, idx)
        value = normal.loc + normal.scale * eps
        msg["value"] = value.exp() if lognormal else value
        msg["done"] = True


def draw_noise(num_samples: int, num_agents: int, z_dim: int, seed: int) -> dict:
    """The standard normals of :class:`CommonNoise` for a window of ``num_agents`` (seeded)."""
    g = torch.Generator().manual_seed(int(seed))
    K, A, F = int(num_samples), int(num_agents), F_FUT
    return {"eps_goal": torch.randn(F, K, 1, A, 1, generator=g), "eps_z": torch.randn(F, K, 1, A, 1, z_dim, generator=g),
            "eps_pair": torch.randn(F, K, 1, A, A, generator=g), "eps_env": torch.randn(K, generator=g)}


def _copies(win: SceneWindows, removed: list[int | None]) -> SceneWindows:
    """The one window of ``win`` repeated once per entry of ``removed``, that agent slot taken out of the copy
    (``None`` = nobody). Agent slots keep their places (no trimming), so every copy has the same shapes."""
    C = len(removed)
    rep = {f.name: getattr(win, f.name) for f in dataclasses.fields(win)}
    for key in ("pos", "world", "mask", "scored", "rolled", "agent_id", "frames", "scene_idx"):
        rep[key] = rep[key].expand(C, *rep[key].shape[1:]).clone()
    for c, j in enumerate(removed):
        if j is not None:
            rep["mask"][c, j] = False
            rep["scored"][c, j] = False
            rep["rolled"][c, j] = False
            rep["pos"][c, j] = 0.0
    return SceneWindows(**rep)


@torch.no_grad()
def rollout_copies(model: BNSP, win: SceneWindows, grid, goals: Tensor, removed: list[int | None], noise: dict,
                   chosen: dict, environment: bool = True) -> tuple[Tensor, dict]:
    """Forecast the one window of ``win`` once per entry of ``removed`` with common random numbers.

    Args:
        win: one window (``len(win) == 1``), agent slots as in ``goals``.
        goals: [K, 1, A, 2] px, the factual goals (held fixed in every copy).
        removed: agent slot to take out of each copy (``None`` = the factual scene).
        noise: :func:`draw_noise` for this window.
        chosen: the forecast policy resolved on the window (``goal_gain``, ``velocity_steps``).
        environment: False sets ``k_env`` to 0 in every copy.

    Returns:
        (positions [K, C, A, F, 2] px, the rollout's record: lists over steps of [K, C, A, ...]).
    """
    if len(win) != 1:
        raise ValueError(f"rollout_copies: one window expected, got {len(win)}")
    K = goals.shape[0]
    cw = _copies(win, removed)
    C = len(removed)
    rb = rollout_batch(cw, grid, goal=goals.expand(K, C, *goals.shape[2:]), observe_future=False,
                       goal_gain=chosen["goal_gain"], velocity_steps=chosen["velocity_steps"])
    k_env = model.mu_env.detach() + model.sigma_env.detach() * noise["eps_env"][:K]
    if not environment:
        k_env = torch.zeros_like(k_env)
    rec: dict = {}
    with CommonNoise(noise["eps_goal"], noise["eps_z"], noise["eps_pair"]):
        px = sample_posterior_predictive(model, rb, residual=True, record=rec, replay_model=False,
                                         condition={S.K_ENV: k_env.reshape(K, 1, 1, 1)})
    return px, rec


def neighbour_forces(rec: dict, px_per_m: float, copy: int = 0) -> Tensor:
    """Signed collision force each agent exerts on each other in copy ``copy`` of a rollout, per sample and step:
    ``s k_col_ij exp(-|r_ij| / (r_col_m s))`` px/s^2 as the rollout applied it (``|r_ij|`` anticipated, see
    :attr:`bnsp_pyro.physics.PhysicsConfig.anticipation_s`), ``s`` = px per metre (positive = repulsion; 0 where j
    is not i's neighbour).

    Args:
        rec: the record of :func:`rollout_copies`. px_per_m: the scene's scale.

    Returns:
        [K, F, A (i), A (j)].
    """
    F = len(rec["k_col"])
    K, _, A, _ = rec["k_col"][0].shape
    out = rec["k_col"][0].new_zeros(K, F, A, A)
    for t in range(F):
        k_col, decay = rec["k_col"][t][:, copy], rec["col_decay"][t][:, copy]  # [K, A, N]
        idx, m = rec["neighbour_idx"][t][:, copy], rec["neighbour_mask"][t][:, copy]
        f = torch.where(m, px_per_m * k_col * decay, torch.zeros_like(k_col))
        out[:, t].scatter_add_(-1, idx, f)
    return out


def window_px_per_m(grid, win) -> float:
    """px per metre of a one-window scene."""
    return float(grid.scale(win.scene_idx)[0])


def path_shift(a: Tensor, b: Tensor) -> Tensor:
    """Mean distance between paired samples of two forecasts: [K, ..., F, 2] each -> [...] (their units)."""
    return (a - b).norm(dim=-1).mean(-1).mean(0)


@dataclass
class Counterfactual:
    """One pedestrian's forecast with and without one neighbour (or the environment), world units.

    Attributes:
        factual, counterfactual: [K, F, 2] the paired samples (same goals, common random numbers).
        shift: mean distance between paired samples (world units).
        removed: the removed agent's id, or ``"environment"``.
        attribution: mean over samples and steps of the removed neighbour's signed collision force on her,
            px/s^2 (positive = repulsion; None for the environment).
        attribution_band: its 5% and 95% quantiles over the samples (per-sample means over steps).
        attribution_per_step: [K, F] the removed neighbour's signed collision force on her per sample and step,
            px/s^2 (None for the environment).
        removed_history: [H, 2] world, the removed neighbour's observed positions (None for the environment).
    """

    factual: Tensor
    counterfactual: Tensor
    shift: float
    removed: int | str
    attribution: float | None
    attribution_band: tuple[float, float] | None
    attribution_per_step: Tensor | None
    removed_history: Tensor | None


def _window(windows: SceneWindows, w: int) -> SceneWindows:
    return windows.index([int(w)])


@torch.no_grad()
def counterfactual(model: BNSP, windows: SceneWindows, grid, w: int, agent: int, goals: Tensor, chosen: dict,
                   remove: int | str | None = None, seed: int = 0) -> Counterfactual:
    """Agent slot ``agent`` of window ``w`` forecast with and without ``remove``: an agent slot of the window,
    ``"environment"``, or None = the neighbour with the largest attributed collision force on her.

    Args:
        goals: [K, 1, A, 2] px, the window's goals (e.g. :func:`inference.forecast.draw_goals` of the window).
        chosen: the forecast policy resolved on the windows.

    Raises:
        ValueError: ``remove`` is the agent herself, or she has no neighbour to remove.
    """
    win = _window(windows, w)
    K, A = goals.shape[0], win.num_agents
    noise = draw_noise(K, A, model.cfg.cvae.z_dim, seed)
    px, rec = rollout_copies(model, win, grid, goals, [None], noise, chosen)
    forces = neighbour_forces(rec, window_px_per_m(grid, win))[:, :, agent]
    if remove is None:
        strength = forces.abs().mean((0, 1))
        strength[agent] = -1.0
        if float(strength.max()) <= 0:
            raise ValueError(f"agent slot {agent} of window {w} has no neighbour in the forecast")
        remove = int(strength.argmax())
    if remove == agent:
        raise ValueError("the counterfactual removes a neighbour, not the agent herself")
    if remove == ENVIRONMENT:
        px_cf, _ = rollout_copies(model, win, grid, goals, [None], noise, chosen, environment=False)
        px_cf = px_cf[:, 0]
    else:
        px_cf = rollout_copies(model, win, grid, goals, [int(remove)], noise, chosen)[0][:, 0]
    fact = model_to_world(win, px[:, :1], window_dim=1)[:, 0, agent]  # [K, F, 2]
    cf = model_to_world(win, px_cf[:, None], window_dim=1)[:, 0, agent]
    attr = band = hist = per_step = None
    removed_id: int | str = ENVIRONMENT
    if remove != ENVIRONMENT:
        per_step = forces[:, :, int(remove)].clone()  # [K, F]
        per_sample = per_step.mean(1)  # [K]
        attr = float(per_sample.mean())
        band = tuple(float(x) for x in torch.quantile(per_sample, torch.tensor([0.05, 0.95])))
        removed_id = int(win.agent_id[0, int(remove)])
        hist = win.world[0, int(remove), :H_OBS].clone()
        hist[~win.mask[0, int(remove), :H_OBS]] = float("nan")
    return Counterfactual(fact, cf, float(path_shift(fact, cf)), removed_id, attr, band, per_step, hist)


@torch.no_grad()
def faithfulness(model: BNSP, windows: SceneWindows, grid, goals: Tensor, chosen: dict, seed: int = 0,
                 progress: bool = False, log=print) -> dict:
    """How often removing the neighbour with the largest attributed collision force moves a pedestrian's
    forecast more than removing a random other neighbour of hers, over every scored agent of ``windows``.

    Per window: one factual rollout (common random numbers), then one copy per scored agent with two or more
    neighbours in the forecast (attributed force magnitude > 0) without her top neighbour and one without a
    random other neighbour (seeded); both counterfactual copies of all her window's agents ride one rollout.
    Agents with fewer than two neighbours cannot be scored; their count is reported.

    Args:
        goals: [K, W, A, 2] px, the split's goals (:func:`inference.forecast.draw_goals`).

    Returns:
        dict: ``agents`` scored, ``agents_without_two_neighbours``, ``top_moves_more`` (fraction of scored agents
        where the top removal's shift is larger), its binomial standard error, ``shift_top`` / ``shift_random``
        (mean shifts, world units), ``shift_ratio_median`` (median of top / random over agents with a random
        shift > 0), ``ties`` (both shifts equal).
    """
    from bnsp_pyro.io import progress_bar

    K = goals.shape[0]
    g = torch.Generator().manual_seed(int(seed) + 1)
    tops, rands, skipped = [], [], 0
    import time

    t0, W = time.time(), len(windows)
    bar = progress_bar(range(W), progress, desc="faithfulness", leave=False)
    every = max(1, W // 10)  # a line per tenth of the split where no bar is drawn (logs)
    for w in bar:
        if progress and bar.disable and w and w % every == 0:
            log(f"faithfulness: {w}/{W} windows, {sum(len(x) for x in tops)} agents scored ({time.time() - t0:.0f} s)")
        win = _window(windows, w)
        A = win.num_agents
        noise = draw_noise(K, A, model.cfg.cvae.z_dim, seed + w)
        gw = goals[:, w:w + 1, :A]
        px, rec = rollout_copies(model, win, grid, gw, [None], noise, chosen)
        strength = neighbour_forces(rec, window_px_per_m(grid, win)).abs().mean((0, 1))  # [A (i), A (j)]
        strength.fill_diagonal_(0.0)
        near = strength > 0  # [A (i), A (j)]: j exerted a collision force on i in the forecast
        able = win.scored[0] & (near.sum(1) >= 2)
        skipped += int((win.scored[0] & ~able).sum())
        agents = able.nonzero().flatten()  # [n]
        if not agents.numel():
            continue
        top = strength[agents].argmax(1)  # [n] the most-blamed neighbour
        others = near[agents].clone()
        others[torch.arange(agents.numel()), top] = False
        # a uniform random other neighbour: the largest of seeded uniform scores over the allowed ones
        score = torch.rand(others.shape, generator=g).masked_fill(~others, -1.0)
        rand = score.argmax(1)  # [n]
        removed = torch.stack([top, rand], 1).flatten().tolist()  # copies 2m and 2m + 1 of pc: agent m without top, without rand
        pc, _ = rollout_copies(model, win, grid, gw, removed, noise, chosen)  # [K, 2n, A, F, 2] px
        both = torch.cat([px, pc], 1)[:, :, agents]  # [K, 1 + 2n, n, F, 2]: each copy, every scored agent
        n_ix = torch.arange(agents.numel())
        fact, cf_top, cf_rand = both[:, 0], both[:, 1 + 2 * n_ix, n_ix], both[:, 2 + 2 * n_ix, n_ix]  # [K, n, F, 2]
        to_world = win.scenes[int(win.scene_idx[0])].transform.to_world
        fact, cf_top, cf_rand = (torch.as_tensor(to_world(x.double().numpy())) for x in (fact, cf_top, cf_rand))
        tops.append(path_shift(fact, cf_top))  # [n]
        rands.append(path_shift(fact, cf_rand))
    top = torch.cat(tops).float() if tops else torch.zeros(0)
    rand = torch.cat(rands).float() if rands else torch.zeros(0)
    n = int(top.numel())
    out = {"agents": n, "agents_without_two_neighbours": skipped, "K": int(K), "seed": int(seed)}
    if n == 0:
        log("faithfulness: no scored agent has two neighbours in the forecast")
        return out
    more = (top > rand).float()
    frac = float(more.mean())
    pos = rand > 0
    out.update(top_moves_more=frac, top_moves_more_se=float((frac * (1 - frac) / n) ** 0.5),
               ties=int((top == rand).sum()), shift_top=float(top.mean()), shift_random=float(rand.mean()),
               shift_ratio_median=float((top[pos] / rand[pos]).median()) if bool(pos.any()) else float("nan"))
    return out
