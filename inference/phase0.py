"""Phase 0: training the goal sampler (:class:`models.goal_sampler.GoalSampler`), and its validation metric.

:func:`train_goal_sampler` fits a seed ensemble of goal CVAEs as one batched model with the shared fit loop
(:func:`inference.fit.fit`, phase ``"phase0"``) on the scored agents of the training windows, at a constant learning
rate, with early stopping on the pooled ensemble's best-of-20 endpoint FDE of a fixed validation subset (:func:`validation_subset`, :func:`endpoint_fde`). It returns the trained weights only: the
prior scale and the reducer a forecast uses are the forecast policy's (``inference.policy.choose_policy``, which
scores the latent scales with :func:`latent_scale_scores`).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

import pyro
import torch
from torch import Tensor

from bnsp_pyro.data.batch import H_OBS, SceneWindows
from bnsp_pyro.goal_features import neighbour_offsets, scale_about_last
from inference import distributed
from inference.fit import Checkpoint, PhaseSpec, fit
from inference.goals import observed_history, sample_goals
from inference.policy import ForecastPolicy
from models.goal_sampler import GoalBatch, GoalSampler, GoalSamplerConfig

PACK_PER_ROW = 16  # scored agents packed to one pseudo-window of a training batch


def goal_batches(windows: SceneWindows) -> tuple[Tensor, Tensor, Tensor]:
    """Training data of the goal sampler.

    Returns:
        (hist float32 [W, A, H, 2] px, valid bool [W, A] = scored, goal float32 [W, A, 2] px = p^{T-1}).
    """
    return windows.pos[:, :, :H_OBS], windows.scored, windows.pos[:, :, -1]


def _endpoint_policy(num_candidates: int | None, latent_scale: float, reducer: str) -> ForecastPolicy:
    """The goal fields :func:`endpoint_fde` draws with (the policy's default candidates when None)."""
    kw = {} if num_candidates is None else {"num_candidates": int(num_candidates)}
    return ForecastPolicy(latent_scale=latent_scale, reducer=reducer, order_by_bearing=True, decollide=False, **kw)


@torch.no_grad()
def endpoint_fde(sampler: GoalSampler, windows: SceneWindows, num_samples: int = 20,
                 num_candidates: int | None = None, generator: torch.Generator | None = None,
                 latent_scale: float = 1.0, reducer: str = "kmeans", per_agent: bool = False) -> dict:
    """Best-of-K and sample-mean endpoint error of the scored agents, world units (m for ETH/UCY).

    The goals are :func:`inference.goals.sample_goals` of every member of ``sampler``'s seed ensemble with
    ``num_candidates`` candidates (default the forecast policy's), at ``latent_scale``, reduced by ``reducer`` and
    ordered by bearing; not decollided (it cannot change a per-agent metric).

    Returns:
        dict ``fde`` (mean over agents of min over K), ``fde_mean`` (mean over K), ``num_agents``; with
        ``per_agent`` also ``fde_per_agent`` (float32 [N], the scored agents in ``windows.scored`` order).
    """
    from bnsp_pyro.predictions import model_to_world

    policy = _endpoint_policy(num_candidates, latent_scale, reducer)
    hist, rolled = observed_history(windows)  # the scored agents' histories are complete: as in training
    dev = sampler.device
    px = sample_goals(sampler, hist.to(dev), windows.scored.to(dev), num_samples, policy, generator=generator,
                      present=rolled.to(dev))  # [K, W, A, 2]
    world = model_to_world(windows, px, window_dim=1)  # [K, W, A, 2]
    gt = windows.world[:, :, -1].to(world.device)  # [W, A, 2]
    d = (world - gt).norm(dim=-1)[:, windows.scored.cpu()]  # [K, N]
    out = {"fde": float(d.min(0).values.mean()), "fde_mean": float(d.mean(0).mean()), "num_agents": int(d.shape[1])}
    if per_agent:
        out["fde_per_agent"] = d.min(0).values
    return out


def validation_subset(val: SceneWindows, val_agents: int = 2000, seed: int = 0) -> SceneWindows:
    """Phase 0's fixed validation subset: windows in a seeded random order, until they hold about
    ``val_agents`` scored agents (the same subset for the same ``val`` and seed)."""
    order = torch.randperm(len(val), generator=torch.Generator().manual_seed(seed))
    cum = val.scored[order].sum(1).cumsum(0)
    nsel = int((cum < val_agents).sum()) + 1
    return val.index(order[:nsel].sort().values)


@torch.no_grad()
def latent_scale_scores(sampler: GoalSampler, val: SceneWindows, scales, seed: int = 0, val_agents: int = 2000,
                        val_candidates: int = 200, reducer: str = "kmeans") -> dict:
    """``{scale: best-of-20 endpoint FDE}`` of ``sampler`` on phase 0's validation subset of ``val`` (world units).

    Each scale is scored with the whole seed ensemble's ``val_candidates`` pooled candidates reduced by ``reducer``
    and a generator seeded with ``seed``, on :func:`validation_subset` ``(val, val_agents, seed)``: with phase 0's
    settings (the defaults) its validation metric at another prior scale; the forecast policy scores with the
    forecast's own candidate count and reducer (:func:`inference.policy.choose_policy`), since the best scale moves
    with them (``docs/history.md``, 2026-12-22). A CVAE's aggregate posterior is narrower than its prior, so a scale
    below 1 (a PECNet-style truncation) can win.
    """
    sub = validation_subset(val, val_agents, seed)
    return {s: endpoint_fde(sampler, sub, 20, num_candidates=val_candidates, latent_scale=s, reducer=reducer,
                            generator=torch.Generator().manual_seed(seed))["fde"] for s in scales}


def _pack_agents(hist: Tensor, valid: Tensor, goal: Tensor, per_row: int,
                 nbr: tuple[Tensor, Tensor] | None = None) -> GoalBatch:
    """The valid agents, packed ``per_row`` to a pseudo-window (agents are independent given their
    inputs, so the ELBO is unchanged and no compute goes to padding): hist [R, per_row, H, 2] etc.
    ``nbr``: (:func:`bnsp_pyro.goal_features.neighbour_offsets` of the windows, its mask), packed alongside."""
    n = int(valid.sum())
    rows = -(-n // per_row)
    pad = rows * per_row - n

    def pack(x: Tensor) -> Tensor:
        x = x[valid]
        return torch.cat([x, x[:1].expand(pad, *x.shape[1:])]).reshape(rows, per_row, *x.shape[1:])

    v = torch.cat([torch.ones(n, dtype=torch.bool), torch.zeros(pad, dtype=torch.bool)])
    return GoalBatch(pack(hist), v.reshape(rows, per_row), pack(goal), rows,
                     None if nbr is None else pack(nbr[0]), None if nbr is None else pack(nbr[1]))


def train_goal_sampler(train: SceneWindows, val: SceneWindows, cfg: GoalSamplerConfig = GoalSamplerConfig(),
                       steps: int = 9000, batch_size: int = 256, lr: float = 1e-3, ckpt: Checkpoint | None = None,
                       seed: int = 0, log: Callable = print, progress: bool = True, eval_every: int = 250,
                       patience: int = 6, val_agents: int = 2000, val_candidates: int = 200,
                       checkpoint_every: int = 250, time_limit_s: float | None = None,
                       seeds: tuple[int, ...] | None = None) -> tuple[GoalSampler, dict]:
    """Phase 0: fit a seed ensemble of goal samplers as one batched model with :func:`inference.fit.fit` (PhaseSpec
    ``"phase0"``): one SVI step trains every member on its own batch.

    Member s is initialised from ``seeds[s]`` (:meth:`GoalSampler.from_seeds`) and reads its own batches: each step
    ``batch_size`` scored agents (packed :data:`PACK_PER_ROW` to a pseudo-window) in its own seeded order, each
    agent's offsets scaled by its own factor of the step's seeded draw when ``cfg.scale_augment`` > 0. Neighbours
    are every agent observed at the last observed frame, as at prediction. The learning rate stays ``lr`` (a rate decaying over
    fewer steps left the members under-trained: ``docs/goal_sampler.md``). Validation is the pooled
    ensemble's best-of-20 endpoint FDE in world units (what a forecast draws from) on a fixed subset of about
    ``val_agents`` scored agents of ``val`` (:func:`validation_subset`), with ``val_candidates`` candidates pooled over
    the members, reduced by k-means at the trained prior's scale 1; the best step is kept, with early stopping on it.

    Args:
        ckpt: an :class:`inference.fit.Checkpoint` holding this ensemble (resume); None -> a temporary one.
        seeds: the members' seeds (default ``(seed,)``: one sampler); ``seed`` seeds the training's own draws.
        time_limit_s: stop after this many seconds of training (wall clock), keeping the best so far.

    Returns:
        (the ensemble with its best validation parameters, frozen; the phase state dict of ``fit``).
    """
    seeds = (int(seed),) if seeds is None else tuple(int(s) for s in seeds)
    sampler = GoalSampler.from_seeds(cfg, seeds) if ckpt is None else ckpt.module
    if sampler.num_members != len(seeds):
        raise ValueError(f"train_goal_sampler: {len(seeds)} seeds for a sampler of {sampler.num_members} members")
    pyro.set_rng_seed(seed)
    tmp = None
    if ckpt is None:
        tmp = tempfile.TemporaryDirectory()
        ckpt = Checkpoint(Path(tmp.name) / "goal_sampler.pt", sampler)
    dev = sampler.device  # batches go where the sampler is (--device cuda)
    per_row = PACK_PER_ROW
    nbr = None
    if cfg.social_neighbours > 0:
        nbr = neighbour_offsets(*observed_history(train), cfg.social_neighbours)
    data = _pack_agents(*goal_batches(train), per_row, nbr)
    rows = data.valid.shape[0]
    rows_per_batch = max(1, batch_size // per_row)
    per_epoch = max(rows // rows_per_batch, 1)

    def member_rows(member_seed: int, step: int) -> Tensor:
        epoch, k = divmod(step, per_epoch)
        perm = torch.randperm(rows, generator=torch.Generator().manual_seed(member_seed * 100003 + epoch))
        return distributed.shard(perm[k * rows_per_batch:(k + 1) * rows_per_batch])

    def member_scale(member_seed: int, step: int, shape) -> Tensor:
        g = torch.Generator().manual_seed(member_seed * 100003 + 7919 * step + 1)  # the step's own draw (resume)
        return torch.exp((2 * torch.rand(shape, generator=g) - 1) * cfg.scale_augment)

    def batches(step: int) -> GoalBatch:
        idx = torch.stack([member_rows(s, step) for s in seeds])  # [S, R]
        hist, goal = data.hist[idx], data.goal[idx]  # [S, R, per_row, H, 2], [S, R, per_row, 2]
        nb = None if data.nbr is None else data.nbr[idx]
        if cfg.scale_augment > 0:
            sc = torch.stack([member_scale(s, step, hist.shape[1:3]) for s in seeds])  # [S, R, per_row]
            hist, goal, nb = scale_about_last(hist, goal, nb, sc)
        return GoalBatch(hist.to(dev), data.valid[idx].to(dev), goal.to(dev), rows,
                         None if nb is None else nb.to(dev),
                         None if data.nbr is None else data.nbr_mask[idx].to(dev))

    val_sub = validation_subset(val, val_agents, seed)
    t_start = time.time()

    def validate() -> dict:
        m = endpoint_fde(sampler, val_sub, 20, num_candidates=val_candidates, reducer="kmeans",
                         generator=torch.Generator().manual_seed(seed))
        sig = sampler.sigma_goal.detach()
        out = {"score": m["fde"], "val_fde20": m["fde"], "val_fde_mean": m["fde_mean"],
               "sigma_goal_px": float(sig.mean())}
        log(f"[phase0] val best-of-20 endpoint FDE {m['fde']:.4f} (mean {m['fde_mean']:.3f}) of "
            f"{len(seeds)} member(s), sigma_goal {', '.join(f'{float(x):.1f}' for x in sig)} px, "
            f"{time.time() - t_start:.0f} s")
        if time_limit_s is not None and time.time() - t_start > time_limit_s:
            spec.num_steps = 0  # fit's loop stops after this evaluation
        return out

    spec = PhaseSpec("phase0", sampler.model, sampler.guide, [("goal_sampler",)], lr, batches, validate, steps,
                     eval_every=eval_every, checkpoint_every=checkpoint_every, patience=patience)
    try:
        st = fit(sampler, spec, ckpt, sampler.train_only, log=log, progress=progress)
    finally:
        if tmp is not None:
            tmp.cleanup()
    sampler.train_only()
    return sampler, st
