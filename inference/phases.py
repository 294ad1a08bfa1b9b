"""The phases of ``python -m inference.svi``, one function each (paper Algorithm 1; DESIGN section 5).

* :func:`phase0`: the goal sampler (a seed ensemble of ``cfg.goal.members`` endpoint CVAEs).
* :func:`phase1`: aleatoric, SVI with ``Trace_ELBO`` on the free-running force rollout: the Goal Network alternating
  with the Collision Network + ``mu_env, sigma_env`` (default), or the two in Algorithm 1's order, the second on
  sampled goals.
* :func:`phase2`: epistemic, SVI with ``Trace_ELBO`` on the residual CVAE, every phase-1 parameter frozen.
* :func:`policy`: the forecast policy, chosen on validation (:mod:`inference.policy`).
* :func:`test`: the one pass over the test split.

Validation data select everything; the test split is read once, at the end, with its own seed, so that a resumed
run forecasts exactly as an uninterrupted one.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyro
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.data.batch import SceneWindows
from bnsp_pyro.errors import DataError
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows, save_predictions
from inference import distributed
from inference.config import TrainConfig, to_dict
from inference.fit import Checkpoint, PhaseSpec, fit
from inference.forecast import draw_goals, forecast, score, seeded_windows, straight_line_to_goal, straight_lines_to_goals
from inference.goals import (GOAL_SAMPLER_FILE, goals_key, model_goals, sample_goals, save_test_goals,
                             sampler_fingerprint)
from inference.policy import ForecastPolicy, choose_policy, load_policy, load_selection, save_policy, POLICY_FILE
from models.bnsp import BNSP, rollout_batch
from models.goal_sampler import GoalSampler
from models.residual import (ResidualBatch, no_residual_nll, residual_errors, residual_guide, residual_model,
                             residual_neg_elbo, residual_rms, teacher_forced)

ORACLE = "oracle goals"
POSTERIOR_MAX_ROWS = 100_000  # scored agents x K up to which the test pass also writes posterior.nc


@dataclass
class Data:
    """The run's three splits, their obstacle grids and the seeded validation subset of model selection."""

    train: SceneWindows
    val: SceneWindows
    test: SceneWindows
    grids: dict
    val_sub: SceneWindows


def load_data(cfg: TrainConfig, device, log=print) -> Data:
    log(f"loading {cfg.data} ...")
    splits = {s: load_split(cfg.data, s) for s in ("train", "val", "test")}
    for name, w in splits.items():
        if len(w) == 0:
            raise DataError(f"{cfg.data}: the {name} split has no windows")
        log(f"  {name}: {w.summary()}")
    grids = {k: grid_for_scenes(w.scenes, cfg.model.physics).to(device) for k, w in splits.items()}
    val_sub = seeded_windows(splits["val"], cfg.val_windows, cfg.seed)
    log(f"  model selection on {len(val_sub)} validation windows ({val_sub.num_scored} scored agents)")
    return Data(splits["train"], splits["val"], splits["test"], grids, val_sub)


def phase0(cfg: TrainConfig, out: Path, data: Data, device, progress=True, log=print) -> GoalSampler | None:
    """The goal sampler: a seed ensemble of ``cfg.goal.members`` members trained as one batched model, member m
    initialised from ``seed + m`` (:func:`inference.phase0.train_goal_sampler`); the RNG state is put back
    afterwards, so phases 1-2 draw the same whatever phase 0 did. ``None`` when ``phase0_steps`` is 0 (oracle
    goals)."""
    from inference.phase0 import train_goal_sampler

    if cfg.phase0_steps <= 0:
        log("no goal sampler (phase0_steps = 0): validation and test use oracle goals")
        return None
    S = max(int(cfg.goal.members), 1)
    log(f"phase 0: goal sampler, a seed ensemble of {S} (seeds {cfg.seed}..{cfg.seed + S - 1}) trained as one "
        f"batched model, {cfg.phase0_steps} SVI steps of {cfg.phase0_batch_size} agents per member, lr "
        f"{cfg.lr_phase0:g}")
    every = max(cfg.phase0_steps // cfg.phase0_evals, 1)
    rng = pyro.util.get_rng_state()
    gs = GoalSampler.from_seeds(cfg.goal, [cfg.seed + m for m in range(S)]).to(device)
    ckpt = Checkpoint(out / GOAL_SAMPLER_FILE, gs, extra={"config": to_dict(cfg)})
    gs, _ = train_goal_sampler(data.train, data.val, cfg.goal, steps=cfg.phase0_steps,
                               batch_size=cfg.phase0_batch_size, lr=cfg.lr_phase0, ckpt=ckpt, seed=cfg.seed,
                               seeds=tuple(cfg.seed + m for m in range(S)), log=log, progress=progress,
                               eval_every=every, checkpoint_every=every, patience=cfg.patience)
    pyro.util.set_rng_state(rng)
    return gs.eval()


def _batcher(windows: SceneWindows, cfg: TrainConfig, device, build):
    """``batches(step)``: a seeded permutation per epoch, so resuming at step s replays the same order."""
    n = len(windows)
    per_epoch = max(n // cfg.batch_size, 1)
    cache = {}

    def batches(step: int):
        epoch, k = divmod(step, per_epoch)
        if epoch not in cache:
            cache.clear()
            cache[epoch] = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed * 100003 + epoch))
        idx = cache[epoch][k * cfg.batch_size:(k + 1) * cfg.batch_size]
        return build(windows.index(distributed.shard(idx)).to(device))

    return batches


def phase1_lr_overrides(model: BNSP, cfg: TrainConfig) -> dict:
    """Parameters of phase 1 with their own learning rate: q(k_env)'s two scalars (``lr_env``) and, if
    ``lr_goal_offset`` is set, the Goal Network's output bias (the global offset of the k_goal means); with
    ``learn_population``, the population laws' two pairs of scalars (``lr_env``)."""
    over = {"env_loc": cfg.lr_env, "log_sigma_env": cfg.lr_env}
    if model.cfg.learn_population:  # scalars in prior units, like q(k_env)'s
        over.update(goal_population=cfg.lr_env, col_population=cfg.lr_env)
    if cfg.lr_goal_offset is not None:
        over[f"goal_net.dec.{len(model.goal_net.dec) - 1}.bias"] = cfg.lr_goal_offset
    return over


PHASE1_SCHEDULES = ("alternate", "algorithm1")
PHASE1_LIKELIHOODS = ("rollout", "one_step", "one_step_collision")
GROUPS_PHASE1 = [("goal",), ("collision_env",)]
COLLISION_PHASE = "phase1_collision"


def phase1(cfg: TrainConfig, model: BNSP, ckpt: Checkpoint, data: Data, device, progress=True, log=print,
           sampler: GoalSampler | None = None) -> dict:
    """Aleatoric phase: SVI on the force rollout (``cfg.phase1_schedule``).

    ``"alternate"``: the Goal Network alternates with the Collision Network + ``q(k_env)`` every step, both on the
    true endpoints, and model selection is validation ADE given them. ``"algorithm1"`` (paper Algorithm 1's order):
    the Goal Network alone on the true endpoints (selected the same way), then, with it frozen, the Collision
    Network + ``q(k_env)`` for ``cfg.collision_steps`` steps (default ``phase1_steps``) that roll out to one draw of
    the goal sampler per agent (the true endpoint already encodes the path that went around the others, so with it
    no repulsion is needed),
    selected on validation best-of-K ADE with the sampler's goals, drawn once. Every training batch follows
    ``cfg.phase1_likelihood`` (:func:`phase1_batches`); validation always rolls out. Returns the last stage's state.
    """
    if cfg.phase1_schedule not in PHASE1_SCHEDULES:
        raise DataError(f"phase1_schedule must be one of {PHASE1_SCHEDULES}, got {cfg.phase1_schedule!r}")
    sequential = cfg.phase1_schedule == "algorithm1"
    if sequential and sampler is None:
        log("phase 1: phase1_schedule 'algorithm1' needs a goal sampler (phase0_steps > 0): alternating instead")
        sequential = False
    over = phase1_lr_overrides(model, cfg)
    batches = phase1_batches(cfg, data, device)
    spec = PhaseSpec("phase1", model.model, model.guide, GROUPS_PHASE1[:1] if sequential else GROUPS_PHASE1,
                     cfg.lr_phase1, batches, _validation(cfg, model, data, device, "oracle"), cfg.phase1_steps,
                     alternate_every=cfg.alternate_every, lr_overrides=over, eval_every=cfg.eval_every,
                     checkpoint_every=cfg.checkpoint_every, patience=cfg.patience)
    what = "the Goal Network alone" if sequential else "the Goal Network alternating with the Collision Network"
    one_step_at(cfg, 0)  # an unknown phase1_likelihood stops here, before training
    log(f"phase 1: {cfg.phase1_steps} SVI steps, {what}, batch {cfg.batch_size} windows, {cfg.phase1_likelihood} "
        f"likelihood; model selection on validation ADE given the true endpoints ({ORACLE}, validation split only)")
    st = fit(model, spec, ckpt, model.train_only, log=log, progress=progress)
    if not sequential:
        return st
    val_goals = draw_goals(data.val_sub, model_goals(sampler, ForecastPolicy(), seed=cfg.seed + 17),
                           cfg.val_samples, chunk=cfg.eval_chunk)
    steps = cfg.phase1_steps if cfg.collision_steps is None else cfg.collision_steps
    spec = PhaseSpec(COLLISION_PHASE, model.model, model.guide, GROUPS_PHASE1[1:], cfg.lr_phase1,
                     _on_sampled_goals(phase1_batches(cfg, data, device, collision_only=True), sampler, cfg),
                     _validation(cfg, model, data, device, val_goals),
                     steps, lr_overrides=over, eval_every=cfg.eval_every,
                     checkpoint_every=cfg.checkpoint_every, patience=cfg.patience)
    log(f"phase 1 (collisions): {steps} SVI steps of the Collision Network and q(k_env), the Goal "
        f"Network frozen, each agent rolled out to one goal-sampler draw; model selection on validation "
        f"best-of-{cfg.val_samples} ADE with the sampler's goals (validation split only)")
    return fit(model, spec, ckpt, model.train_only, log=log, progress=progress)


def phase1_batches(cfg: TrainConfig, data: Data, device, collision_only: bool = False):
    """``batches(step)`` of phase 1 under ``cfg.phase1_likelihood``: ``"rollout"`` rolls every window out from its
    last observed state; ``"one_step"`` restarts every step from the observed state (``rollout_batch(one_step=True)``);
    ``"one_step_collision"`` does so on the Collision Network + ``q(k_env)`` steps only (the steps the alternation
    gives that group, or every step of a stage that trains only it: ``collision_only``), the Goal Network's steps
    roll out. Both kinds of batch take the same windows at the same step."""
    grid, n = data.grids["train"], len(data.train)
    rolled = _batcher(data.train, cfg, device, lambda w: rollout_batch(w, grid, num_windows=n))
    forced = _batcher(data.train, cfg, device, lambda w: rollout_batch(w, grid, num_windows=n, one_step=True))
    return lambda step: (forced if one_step_at(cfg, step, collision_only) else rolled)(step)


def one_step_at(cfg: TrainConfig, step: int, collision_only: bool = False) -> bool:
    """Whether phase-1 step ``step`` trains on the one-step likelihood (:func:`phase1_batches`)."""
    if cfg.phase1_likelihood not in PHASE1_LIKELIHOODS:
        raise DataError(f"phase1_likelihood must be one of {PHASE1_LIKELIHOODS}, got {cfg.phase1_likelihood!r}")
    if cfg.phase1_likelihood != "one_step_collision":
        return cfg.phase1_likelihood == "one_step"
    collision = GROUPS_PHASE1.index(("collision_env",))
    return collision_only or (step // cfg.alternate_every) % len(GROUPS_PHASE1) == collision


def _validation(cfg: TrainConfig, model: BNSP, data: Data, device, goals):
    def validate():
        pred = forecast(model, data.val_sub, data.grids["val"], cfg.val_samples, residual=False,
                        chunk=cfg.eval_chunk, device=device, goals=goals)
        m = score(data.val_sub, pred)
        return {"score": m["ade"], "val_ade": m["ade"], "val_fde": m["fde"]}

    return validate


def _on_sampled_goals(batches, sampler: GoalSampler, cfg: TrainConfig):
    """``batches`` with each agent's goal replaced by one raw draw of the goal sampler from its observed history,
    seeded by the step (a resumed run replays it)."""
    raw = ForecastPolicy(num_candidates=1, decollide=False)

    def out(step: int):
        b = batches(step)
        gen = torch.Generator().manual_seed(cfg.seed * 7919 + step)
        with torch.no_grad():
            g = sample_goals(sampler, b.hist.to(sampler.device), b.valid.to(sampler.device), 1, raw, generator=gen)
        return b.with_goal(g[0].to(b.hist.device))

    return out


def residuals(model: BNSP, w: SceneWindows, grid, chunk: int, device) -> ResidualBatch:
    """One-step residuals of the frozen physics from the true states, chunk by chunk, padded to one agent count."""
    parts = [teacher_forced(model, w.index(torch.arange(s, min(s + chunk, len(w)))).to(device), grid)
             for s in range(0, len(w), chunk)]
    A = max(p.mask.shape[1] for p in parts)
    pad = lambda x: torch.nn.functional.pad(x, (0,) * (2 * (x.dim() - 2)) + (0, A - x.shape[1]))  # noqa: E731
    return ResidualBatch(*(torch.cat([pad(getattr(p, k)) for p in parts]) for k in ("recent", "p_bar", "residual",
                                                                                       "mask")), len(w))


def phase2(cfg: TrainConfig, model: BNSP, ckpt: Checkpoint, data: Data, device, progress=True, log=print):
    """Epistemic phase: the residual CVAE on one-step residuals of the frozen phase-1 physics.
    Returns (phase state, training residuals)."""
    log("phase 2: residual CVAE on one-step residuals of the frozen phase-1 physics")
    r_train = residuals(model, data.train, data.grids["train"], cfg.eval_chunk, device)
    r_val = residuals(model, data.val_sub, data.grids["val"], cfg.eval_chunk, device)
    elbo = pyro.infer.Trace_ELBO()
    r_model = lambda d: residual_model(model, d)  # noqa: E731
    r_guide = lambda d: residual_guide(model, d)  # noqa: E731

    def validate():
        loss = elbo.loss(r_model, r_guide, r_val) / max(int(r_val.mask.sum()), 1)
        return {"score": loss, "val_elbo_per_residual": loss,
                "val_rmse_cvae_px": residual_errors(model, r_val)["rmse_cvae_mean_px"]}

    n = r_train.mask.shape[0]

    def batches(step):
        epoch, k = divmod(step, max(n // cfg.batch_size, 1))
        perm = torch.randperm(n, generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch))
        return r_train.index(distributed.shard(perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]))

    if ckpt.phase_state("phase2") is None:
        # The CVAE's likelihood scale starts at the training residuals' RMS (then learned with the rest).
        with torch.no_grad():
            model.log_sigma_residual.fill_(float(np.log(residual_rms(r_train) / cfg.model.cvae.residual_scale)))
    spec = PhaseSpec("phase2", r_model, r_guide, [("cvae",)], cfg.lr_phase2, batches, validate, cfg.phase2_steps,
                     eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every, patience=cfg.patience)
    st = fit(model, spec, ckpt, model.train_only, log=log, progress=progress)
    model.train_only()  # everything frozen from here on
    return st, r_train


def policy(cfg: TrainConfig, out: Path, model: BNSP, sampler, data: Data, trained: dict, device, progress=True,
           log=print) -> tuple[ForecastPolicy, dict]:
    """The run's forecast policy (``policy.json``), chosen on validation; kept when the run already holds one
    chosen for the same trained phases, goal sampler and search."""
    key = {**trained, "search": to_dict(cfg.policy_search), "K": cfg.test_samples, "seed": cfg.seed,
           "goal_samplers": sampler_fingerprint(sampler) if sampler is not None else None}
    key = json.loads(json.dumps(key))
    if (out / POLICY_FILE).exists() and load_selection(out).get("key") == key:
        log(f"[policy] already chosen on validation: {out / POLICY_FILE}")
        return load_policy(out), load_selection(out)
    pol, selection = choose_policy(model, sampler, data.val, data.grids["val"], cfg.policy_search, cfg.test_samples,
                                   cfg.seed, chunk=cfg.eval_chunk, device=device, progress=progress, log=log)
    selection["key"] = key
    save_policy(out, pol, selection)
    return pol, selection


def test_split(cfg: TrainConfig, data: Data) -> SceneWindows:
    """The test windows the run forecasts: the whole split, or the budget's seeded subset (``test_windows``)."""
    n = cfg.test_windows
    return data.test if n is None or n >= len(data.test) else seeded_windows(data.test, n, cfg.seed)


def test(cfg: TrainConfig, out: Path, model: BNSP, sampler, pol: ForecastPolicy, data: Data, r_train: ResidualBatch,
         device, progress=True, log=print) -> dict:
    """Forecast and score the test split once; writes ``predictions.npz`` (and ``predictions_phase1.npz`` with
    ``test_extras``) and the test goals. Returns the test section of ``metrics.json``."""
    test_w, grid = test_split(cfg, data), data.grids["test"]
    if len(test_w) < len(data.test):
        log(f"the budget forecasts a seeded subset of {len(test_w)} of the {len(data.test)} test windows "
            f"(test_windows; None = the whole split, as every benchmark table)")
    chosen = pol.resolve(test_w) if sampler is not None else {"goal_gain": 1.0, "velocity_steps": 1}
    c, n = chosen["goal_gain"], chosen["velocity_steps"]
    pyro.set_rng_seed(cfg.seed + 2)
    label = "model goals" if sampler is not None else ORACLE
    log(f"evaluating on test ({test_w.num_scored} scored agents, K={cfg.test_samples}, {label}, goal gain c = {c:g}, "
        f"initial velocity over n = {n} step(s)) ...")
    t0 = time.time()
    r_test = residuals(model, test_w, grid, cfg.eval_chunk, device)
    res = {**residual_errors(model, r_test), "neg_elbo_per_residual_cvae": residual_neg_elbo(model, r_test, 4),
           "nll_per_residual_no_residual": no_residual_nll(r_test, residual_rms(r_train))}
    goals = "oracle"
    if sampler is not None:
        goals = draw_goals(test_w, model_goals(sampler, pol, seed=cfg.seed), cfg.test_samples, chunk=cfg.eval_chunk)
        save_test_goals(out, goals, goals_key(out, test_w, cfg.goal, pol, cfg.test_samples, cfg.seed, cfg.eval_chunk))
    ev = dict(chunk=cfg.eval_chunk, device=device, progress=progress, goal_gain=c, velocity_steps=n)
    record = int(test_w.num_scored) * cfg.test_samples <= POSTERIOR_MAX_ROWS
    pred = forecast(model, test_w, grid, cfg.test_samples, residual=True, goals=goals, desc="test", record=record, **ev)
    pred, rec = pred if record else (pred, None)
    rows = {"phase1+2": score(test_w, pred), "straight_line_to_true_goal (oracle)": straight_line_to_goal(test_w)}
    meta = {"units": test_w.scenes[0].unit, "K": cfg.test_samples, "goals": "model" if sampler is not None else "oracle",
            "neighbours": "predicted", "selection": "best-of-k", "run_id": out.name, "model": "bnsp (phase 1+2)",
            "data": cfg.data, "split": "test", "dt": 0.4, "collision_radius": float(test_w.scenes[0].collision_radius),
            "goal_gain": c, "velocity_steps": n, "policy": pol.to_json(), "seed": cfg.seed + 2}
    if "backtest" in chosen:
        meta["velocity_backtest"] = chosen["backtest"]
    if cfg.test_windows is not None:
        meta["test_windows"] = [len(test_w), len(data.test)]
    arrays = from_windows(test_w, pred, layout="KWA")
    save_predictions(out / "predictions.npz", **arrays, meta=meta)
    if rec is not None:  # posterior.nc beside it (inference.predict writes it for larger splits)
        from inference.posterior import build_posterior, save_posterior

        save_posterior(build_posterior(arrays["pred"].numpy(), np.asarray(arrays["obs"]), np.asarray(arrays["gt"]),
                                       arrays["scene"], arrays["frame"], arrays["agent_id"],
                                       {k: v.numpy() for k, v in rec.items()}, meta), out / "posterior.nc")
    if sampler is not None:
        rows["goal sampler + straight line"] = score(test_w, straight_lines_to_goals(test_w, goals, cfg.test_samples))
    if cfg.test_extras:
        pred1 = forecast(model, test_w, grid, cfg.test_samples, residual=False, goals=goals, desc="test phase 1", **ev)
        rows["phase1"] = score(test_w, pred1)
        save_predictions(out / "predictions_phase1.npz", **from_windows(test_w, pred1, layout="KWA"),
                         meta={**meta, "model": "bnsp (phase 1 only)"})
        if sampler is not None:
            pred_o = forecast(model, test_w, grid, cfg.test_samples, residual=True, goals="oracle",
                              desc="test oracle goals", **ev)
            rows["phase1+2 with oracle goals (oracle)"] = score(test_w, pred_o)
    return {"test": rows, "test_residual": res, "test_policy": chosen, "test_elapsed_s": time.time() - t0,
            "test_windows": [len(test_w), len(data.test)], "posterior": rec is not None}
