"""``python -m inference.svi``: train BNSP-SFM with SVI (Trace_ELBO) in two phases, then evaluate.

Phase 0 trains the goal sampler (a conditional latent-variable model of the endpoint given the
observed history, its own Pyro model/guide pair). Phase 1 (aleatoric, paper Algorithm 1): the free-running force rollout from the history to the 12
future positions; SVI alternates the Goal Network with the Collision Network + ``mu_env, sigma_env``
(+ the learned observation scale). Phase 2 (epistemic): the residual CVAE on one-step residuals of
the frozen phase-1 physics, every phase-1 parameter frozen. Then the forecast-time goal gain (every
``k_goal`` draw times c, ``TrainConfig.goal_gains``) and the initial velocity's window (the mean of the last n
observed steps, ``TrainConfig.velocity_steps``) are scored together on validation with model goals. The test forecast
then takes n from the test split's own observed histories (``TrainConfig.velocity_rule = "history"``: the window that
best extrapolates inside those histories, ``inference.forecast.history_backtest``; no future read) and c from
validation at that n (``"validation"``: the pair validation chose). Model selection and early stopping use the
validation split only; the test split is touched once, at the end.

Validation (model selection) and the headline test numbers use the goal sampler's goals ("model
goals", from the history alone). The test table also shows the same model with the true endpoint as
its goal, printed as "oracle goals", for analysis only.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pyro
import torch

from bnsp_pyro.data import experiment_name, load_split
from bnsp_pyro.data.batch import H_OBS as H
from bnsp_pyro.data.paths import REPO_ROOT
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows, save_predictions
from bnsp_pyro.runtime import machine
from inference import distributed
from inference.config import TrainConfig, from_dict, load_config, to_dict
from inference.fit import Checkpoint, PhaseSpec, fit
from inference.forecast import (BACKTEST_LONGEST, VELOCITY_RULES, apply_velocity_rule, draw_goals, forecast,
                                goal_gain_scores, score, seeded_windows, straight_line_to_goal, straight_lines_to_goals)
from inference.goals import TEST_GOALS_FILE, goals_key, member_file, model_goals, sampler_fingerprint, save_test_goals
from models.goal_sampler import GoalSampler, train_goal_sampler
from models.bnsp import BNSP, check_velocity_steps, rollout_batch
from models.residual import (no_residual_nll, residual_errors, residual_guide, residual_model, residual_neg_elbo,
                             residual_rms, teacher_forced)

ORACLE = "oracle goals"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m inference.svi", description=__doc__.split("\n")[0])
    ap.add_argument("--data", help="synthetic (default), eth_ucy:<scene>, sdd, sdd:nsp, or a path")
    ap.add_argument("--out", help="run directory (default runs/<data>-<timestamp>)")
    ap.add_argument("--config", help="JSON file of TrainConfig fields (see inference/config.py)")
    ap.add_argument("--phase0-steps", type=int, help="goal sampler SVI steps (0 = no goal sampler)")
    ap.add_argument("--phase1-steps", type=int)
    ap.add_argument("--phase2-steps", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--num-samples", type=int, help="K for the test evaluation (default 20)")
    ap.add_argument("--device", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out (or the latest run of --data)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    ap.add_argument("--distributed", action="store_true",
                    help="data-parallel training over the processes of `torchrun --nproc_per_node N` (DDP; gloo on "
                         "CPU, nccl on CUDA); --batch-size is the global batch; rank 0 evaluates and writes")
    return ap.parse_args(argv)


def resolve(args) -> TrainConfig:
    cfg = load_config(args.config)
    over = {"data": args.data, "phase0_steps": args.phase0_steps, "phase1_steps": args.phase1_steps, "phase2_steps": args.phase2_steps,
            "batch_size": args.batch_size, "test_samples": args.num_samples, "device": args.device,
            "seed": args.seed}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in over.items() if v is not None})
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available on this machine")
    for k in ("batch_size", "test_samples", "val_samples", "eval_every", "checkpoint_every", "gain_val_windows"):
        if getattr(cfg, k) < 1:
            raise DataError(f"config: {k} must be >= 1")
    check_goal_gains(cfg.goal_gains, "config: goal_gains")
    steps = check_velocity_choices(cfg.velocity_steps, "config: velocity_steps")
    if cfg.velocity_rule not in VELOCITY_RULES:
        raise DataError(f"config: velocity_rule must be one of {', '.join(VELOCITY_RULES)}, got {cfg.velocity_rule!r}")
    if cfg.velocity_rule == "history" and max(steps) > BACKTEST_LONGEST:
        raise DataError(f"config: velocity_rule \"history\" backtests windows up to "
                        f"{BACKTEST_LONGEST} steps inside the {H} observed positions; velocity_steps "
                        f"has {max(steps)} (shorten it, or use velocity_rule \"validation\")")
    n = cfg.phase1_velocity_steps
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= H - 1:
        raise DataError(f"config: phase1_velocity_steps: expected an integer between 1 and {H - 1} ({H} observed "
                        f"positions), got {n!r}")
    return cfg


def check_goal_gains(gains, where: str) -> tuple[float, ...]:
    """The gains as floats, or a one-line error: a non-empty list of numbers > 0."""
    try:
        out = tuple(float(c) for c in gains)
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected a list of numbers, got {gains!r}") from None
    if not out or min(out) <= 0 or not all(np.isfinite(out)):
        raise DataError(f"{where}: expected a non-empty list of finite numbers > 0, got {list(gains)!r}")
    return out


def check_velocity_choices(steps, where: str) -> tuple[int, ...]:
    """The initial-velocity windows as ints, or a one-line error: a non-empty list of integers in 1..7."""
    try:
        out = tuple(int(n) for n in steps)
        if any(int(n) != n for n in steps):
            raise ValueError
    except (TypeError, ValueError):
        raise DataError(f"{where}: expected a list of integers, got {steps!r}") from None
    if not out or min(out) < 1 or max(out) > H - 1:
        raise DataError(f"{where}: expected a non-empty list of integers between 1 and {H - 1} ({H} observed "
                        f"positions), got {list(steps)!r}")
    return out


def run_dir(args, cfg: TrainConfig) -> Path:
    runs = REPO_ROOT / "runs" if os.access(REPO_ROOT, os.W_OK) else Path("runs")
    if args.out:
        return Path(args.out)
    exp = experiment_name(cfg.data)
    if args.resume:
        cands = sorted(runs.glob(f"{exp}-*"), key=lambda p: p.stat().st_mtime)
        if not cands:
            raise DataError(f"--resume: no earlier run of {cfg.data} under {runs}; pass --out DIR")
        return cands[-1]
    return runs / f"{exp}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def phase1_lr_overrides(model: BNSP, cfg: TrainConfig) -> dict:
    """Parameters of phase 1 with their own learning rate: q(k_env)'s two scalars (``lr_env``) and, if
    ``lr_goal_offset`` is set, the Goal Network's output bias (the global offset of the k_goal means)."""
    over = {"env_loc": cfg.lr_env, "log_sigma_env": cfg.lr_env}
    if cfg.lr_goal_offset is not None:
        over[f"goal_net.dec.{len(model.goal_net.dec) - 1}.bias"] = cfg.lr_goal_offset
    return over


def _batcher(windows, grid, cfg: TrainConfig, device, build):
    """``batches(step)``: a seeded permutation per epoch, so resuming at step s replays the same order."""
    n = len(windows)
    per_epoch = max(n // cfg.batch_size, 1)
    cache = {}

    def batches(step: int):
        epoch, k = divmod(step, per_epoch)
        if epoch not in cache:
            cache.clear()
            g = torch.Generator().manual_seed(cfg.seed * 100003 + epoch)
            cache[epoch] = torch.randperm(n, generator=g)
        idx = cache[epoch][k * cfg.batch_size:(k + 1) * cfg.batch_size]
        return build(windows.index(distributed.shard(idx)).to(device))

    return batches


GAIN_RECORD = ("selected", "velocity_steps", "val", "val_windows", "num_scored", "elapsed_s")  # metrics.json["goal_gain"]


def select_goal_gain(cfg: TrainConfig, model: BNSP, sampler: GoalSampler | None, val_w, grid, ckpt: Checkpoint,
                     trained: dict, device, progress: bool = True, log=print) -> dict | None:
    """After phase 2: the forecast-time goal gain c (``models.bnsp``'s buffer ``goal_gain``) and initial-velocity
    window n (buffer ``velocity_steps``) with the lowest best-of-K ADE (K = ``test_samples``) on a seeded subset of
    ``gain_val_windows`` validation windows, goals drawn by the goal sampler (validation data only), over every pair
    of ``goal_gains`` x ``velocity_steps``. Phase 1 learns ``q(k_goal)`` with every agent's true endpoint as its
    goal, so the relaxation it finds best need not be the best with K sampled goals; and it starts from the last
    observed step, whose noise a slow walker's forecast carries forward. (c, n) = (1, 1) is the model as trained
    and wins ties (earlier pairs win ties: gains first, then n, in the config's order). Kept in the checkpoint
    (``phases["goal_gain"]``, and the buffers in its model), so ``inference.predict`` forecasts with them; redone
    when the choices, the subset, the trained phases or the goal sampler (its weights,
    :func:`inference.goals.sampler_fingerprint`) change.
    The RNG state is put back afterwards, so the test forecast does not depend on this step.
    Returns the record for ``metrics.json`` (None without a goal sampler: oracle goals, c = 1)."""
    gains = check_goal_gains(cfg.goal_gains, "config: goal_gains")
    steps = check_velocity_choices(cfg.velocity_steps, "config: velocity_steps")
    if sampler is None:
        model.goal_gain.fill_(1.0)
        model.velocity_steps.fill_(cfg.phase1_velocity_steps)
        return None
    key = {"gains": list(gains), "val_windows": cfg.gain_val_windows, "seed": cfg.seed, "K": cfg.test_samples,
           **trained, "goal_samplers": sampler_fingerprint(sampler)}
    if steps != (1,):  # a run chosen before the velocity window existed keeps its record while it is (1,)
        key["velocity_steps"] = list(steps)
    if cfg.phase1_velocity_steps != 1:  # likewise a run trained before phase 1's window existed (n = 1)
        key["phase1_velocity_steps"] = cfg.phase1_velocity_steps
    st = ckpt.phase_state("goal_gain")
    if st is not None and st.get("done") and st.get("key") == key:
        st = {"velocity_steps": 1, **st}  # recorded before the velocity window existed: n = 1
        model.goal_gain.fill_(st["selected"])
        model.velocity_steps.fill_(st["velocity_steps"])
        log(f"[goal_gain] already chosen on validation: c = {st['selected']:g}, n = {st['velocity_steps']}; skipping")
        return {k: st[k] for k in GAIN_RECORD}
    t0 = time.time()
    if len(gains) * len(steps) == 1:
        rows, sub_n, scored = [], 0, 0
        chosen, chosen_n = gains[0], steps[0]
        log(f"[goal_gain] c = {chosen:g}, n = {chosen_n} (one choice in the config: nothing to choose)")
    else:
        sub = seeded_windows(val_w, cfg.gain_val_windows, cfg.seed)
        sub_n, scored = len(sub), int(sub.num_scored)
        log(f"[goal_gain] choosing c among {', '.join(f'{c:g}' for c in gains)} and the initial velocity over n "
            f"among {', '.join(map(str, steps))} last steps on {sub_n} validation windows ({scored} scored agents), "
            f"best-of-{cfg.test_samples} ADE with model goals ...")
        rng = pyro.util.get_rng_state()
        try:
            goals = draw_goals(sub, model_goals(sampler, seed=cfg.seed), cfg.test_samples, chunk=cfg.eval_chunk)
            rows = goal_gain_scores(model, sub, grid, goals, gains, cfg.test_samples, seed=cfg.seed,
                                    chunk=cfg.eval_chunk, device=device, progress=progress, velocity_steps=steps)
        finally:
            pyro.util.set_rng_state(rng)
        best = min(rows, key=lambda r: r["ade"])  # the first ((1, 1) when listed first) wins ties
        chosen, chosen_n = best["gain"], best["velocity_steps"]
        log("[goal_gain] validation best-of-K ADE/FDE: "
            + " | ".join(f"c={r['gain']:g},n={r['velocity_steps']}: {r['ade']:.4f}/{r['fde']:.4f}" for r in rows)
            + f" -> c = {chosen:g}, n = {chosen_n}")
    model.goal_gain.fill_(chosen)
    model.velocity_steps.fill_(chosen_n)
    st = {"done": True, "key": key, "selected": chosen, "velocity_steps": chosen_n, "val": rows, "val_windows": sub_n,
          "num_scored": scored, "elapsed_s": time.time() - t0}
    ckpt.save("goal_gain", st)
    return {k: st[k] for k in GAIN_RECORD}


def train(cfg: TrainConfig, out: Path, resume: bool, progress: bool = True, log=print) -> dict:
    """Train both phases into ``out`` and evaluate; returns the result dict (also ``metrics.json``)."""
    t_start = time.time()
    dist_info = distributed.current()
    device = torch.device(cfg.device) if dist_info is None else dist_info.device
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    cfg_path = out / "config.json"
    # A run killed in phase 0 has only the goal sampler's checkpoint (phase 0 resumes from it): it is a started run.
    started = [p.name for p in (ckpt_path, out / member_file(0)) if p.exists()]
    if resume:
        if not started or not cfg_path.exists():
            raise DataError(f"{out}: --resume but no checkpoint.pt, {member_file(0)} or config.json there")
        saved = from_dict(json.loads(cfg_path.read_text()), str(cfg_path))
        if saved != dataclasses.replace(cfg, device=saved.device):
            log(f"note: resuming with the run's saved config {cfg_path} (command-line changes ignored)")
        cfg = dataclasses.replace(saved, device=cfg.device)
    elif started:
        raise DataError(f"{out}: already holds a run ({', '.join(started)}); pass --resume or another --out")
    distributed.barrier()  # every rank has checked the run directory before rank 0 writes into it
    if distributed.is_main():
        cfg_path.write_text(json.dumps(to_dict(cfg), indent=2))
    log(f"run directory: {out}")
    if dist_info is not None:
        log(f"data-parallel: {dist_info.world} processes ({dist_info.device.type}), global batch {cfg.batch_size} "
            f"windows = {cfg.batch_size // dist_info.world} per process")
        if cfg.batch_size % dist_info.world:
            raise DataError(f"--distributed: batch size {cfg.batch_size} does not split over {dist_info.world} "
                            "processes")

    # Ranks draw their own noise (DDP broadcasts rank 0's initial parameters); rank 0 = a single process.
    pyro.set_rng_seed(cfg.seed + 1009 * distributed.rank())
    log(f"loading {cfg.data} ...")
    train_w, val_w, test_w = (load_split(cfg.data, s) for s in ("train", "val", "test"))
    for name, w in (("train", train_w), ("val", val_w), ("test", test_w)):
        if len(w) == 0:
            raise DataError(f"{cfg.data}: the {name} split has no windows")
        log(f"  {name}: {w.summary()}")
    grids = {k: grid_for_scenes(w.scenes, cfg.model.physics).to(device)
             for k, w in (("train", train_w), ("val", val_w), ("test", test_w))}
    val_sub = seeded_windows(val_w, cfg.val_windows, cfg.seed)
    log(f"  model selection on {len(val_sub)} validation windows ({val_sub.num_scored} scored agents)")

    # ---------------- phase 0: goal sampler
    goal_fn, goals_label = "oracle", ORACLE
    sampler = None
    if cfg.phase0_steps > 0:
        log(f"phase 0: goal sampler, {cfg.phase0_steps} SVI steps, batch {cfg.phase0_batch_size} agents")

        def train_member(m: int) -> GoalSampler:
            if m > 0:
                # Member m's initial weights from its own seed too: it then depends on (config, data, m) alone,
                # so a member added to a trained run later (``--resume`` after raising ``goal.members``) is
                # the one a fresh run would train. Member 0 starts from the run's seed set above.
                pyro.set_rng_seed(cfg.seed + m)
            gs = GoalSampler(cfg.goal).to(device)
            ckpt_m = Checkpoint(out / member_file(m), gs, extra={"config": to_dict(cfg)})
            gs, _ = train_goal_sampler(train_w, val_w, cfg.goal, steps=cfg.phase0_steps,
                                       batch_size=cfg.phase0_batch_size, lr=cfg.lr_phase0, ckpt=ckpt_m,
                                       seed=cfg.seed + m, log=log, progress=progress,
                                       eval_every=max(cfg.phase0_steps // 6, 1),
                                       checkpoint_every=max(cfg.phase0_steps // 6, 1))
            return gs

        sampler = train_member(0)
        # A seed ensemble (GoalSamplerConfig.members): members 1.. are trained with seeds seed + m, and the RNG
        # state is put back afterwards, so that phases 1-2 draw exactly what they would after one sampler. On
        # --resume the members already trained are loaded from their files and the missing ones trained.
        rng = pyro.util.get_rng_state()
        for m in range(1, cfg.goal.members):
            log(f"phase 0, ensemble member {m + 1} of {cfg.goal.members} (seed {cfg.seed + m})")
            sampler.pool.append(train_member(m))
        pyro.util.set_rng_state(rng)
        goal_fn, goals_label = model_goals(sampler, seed=cfg.seed), "model goals"
    else:
        log("no goal sampler (phase0_steps = 0): validation and test use oracle goals")

    model = BNSP(cfg.model).to(device)
    ckpt = Checkpoint(ckpt_path, model, extra={"config": to_dict(cfg)})
    # Phases 1-2 train (and resume) the model as it is, gain 1; the forecast-time gain is chosen after them.
    model.goal_gain.fill_(1.0)
    model.velocity_steps.fill_(check_velocity_steps(cfg.phase1_velocity_steps))
    fit_kw = dict(eval_every=cfg.eval_every, checkpoint_every=cfg.checkpoint_every, patience=cfg.patience)

    # ---------------- phase 1: aleatoric, alternating GN <-> CN + env
    # Phase 1 learns trajectories *given* the endpoint, so its model selection scores exactly that: the
    # validation split with its true endpoints as goals (validation data only; the goal sampler is
    # selected separately in phase 0). With sampled goals the score is dominated by goal noise.
    val_goals = "oracle"

    def val_phase1():
        pred = forecast(model, val_sub, grids["val"], cfg.val_samples, residual=False, chunk=cfg.eval_chunk,
                        device=device, goals=val_goals)
        m = score(val_sub, pred)
        return {"score": m["ade"], "val_ade": m["ade"], "val_fde": m["fde"]}

    build1 = lambda w: rollout_batch(w, grids["train"], num_windows=len(train_w))  # noqa: E731
    p1 = PhaseSpec("phase1", model.model, model.guide, [("goal",), ("collision_env",)], cfg.lr_phase1,
                   _batcher(train_w, grids["train"], cfg, device, build1), val_phase1, cfg.phase1_steps,
                   alternate_every=cfg.alternate_every,
                   lr_overrides=phase1_lr_overrides(model, cfg), **fit_kw)
    log(f"phase 1: {cfg.phase1_steps} SVI steps, batch {cfg.batch_size} windows; model selection on validation "
        f"ADE given the true endpoints ({ORACLE}, validation split only)")
    st1 = fit(model, p1, ckpt, model.train_only, log=log, progress=progress)

    # ---------------- phase 2: residual CVAE, phase-1 frozen
    log("phase 2: residual CVAE on one-step residuals of the frozen phase-1 physics")

    def residuals(w, grid):
        parts = [teacher_forced(model, w.index(torch.arange(s, min(s + cfg.eval_chunk, len(w)))).to(device), grid)
                 for s in range(0, len(w), cfg.eval_chunk)]
        A = max(p.mask.shape[1] for p in parts)
        pad = lambda x: torch.nn.functional.pad(x, (0,) * (2 * (x.dim() - 2)) + (0, A - x.shape[1]))  # noqa: E731
        from models.residual import ResidualBatch
        return ResidualBatch(torch.cat([pad(p.recent) for p in parts]), torch.cat([pad(p.p_bar) for p in parts]),
                             torch.cat([pad(p.residual) for p in parts]), torch.cat([pad(p.mask) for p in parts]),
                             len(w))

    r_train = residuals(train_w, grids["train"])
    r_val = residuals(val_sub, grids["val"])
    elbo = pyro.infer.Trace_ELBO()
    r_model = lambda d: residual_model(model, d)  # noqa: E731
    r_guide = lambda d: residual_guide(model, d)  # noqa: E731

    def val_phase2():
        loss = elbo.loss(r_model, r_guide, r_val) / max(int(r_val.mask.sum()), 1)
        e = residual_errors(model, r_val)
        return {"score": loss, "val_elbo_per_residual": loss, "val_rmse_cvae_px": e["rmse_cvae_mean_px"]}

    n2 = r_train.mask.shape[0]

    def batches2(step):
        per_epoch = max(n2 // cfg.batch_size, 1)
        epoch, k = divmod(step, per_epoch)
        perm = torch.randperm(n2, generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch))
        return r_train.index(distributed.shard(perm[k * cfg.batch_size:(k + 1) * cfg.batch_size]))

    if ckpt.phase_state("phase2") is None:
        # Start the CVAE's likelihood scale at the training residuals' RMS (data-driven initialisation;
        # its log is then learned with the rest of the CVAE).
        with torch.no_grad():
            model.log_sigma_residual.fill_(float(np.log(residual_rms(r_train) / cfg.model.cvae.residual_scale)))
    p2 = PhaseSpec("phase2", r_model, r_guide, [("cvae",)], cfg.lr_phase2, batches2, val_phase2,
                   cfg.phase2_steps, **fit_kw)
    st2 = fit(model, p2, ckpt, model.train_only, log=log, progress=progress)
    model.train_only()  # freeze all for evaluation
    if not distributed.is_main():
        return {"run_dir": str(out), "rank": distributed.rank()}  # rank 0 evaluates and writes the outputs

    # ---------------- forecast-time goal gain, chosen on validation
    gain = select_goal_gain(cfg, model, sampler, val_w, grids["val"], ckpt,
                            {"phase1_step": st1["step"], "phase2_step": st2["step"]}, device, progress, log)

    # ---------------- the test split's own initial-velocity window (TrainConfig.velocity_rule)
    test_rule = None
    if gain is not None:
        test_rule = apply_velocity_rule(model, test_w, cfg.velocity_rule, gain["val"], cfg.velocity_steps)
        if test_rule is not None:
            gain = {**gain, "test": test_rule}
            log("[velocity] test histories' backtest error by window n: "
                + ", ".join(f"n={k}: {v:.4f}" for k, v in test_rule["backtest"].items())
                + f" {test_w.scenes[0].unit} -> n = {test_rule['velocity_steps']}, and the gain chosen on validation "
                  f"at that n: c = {test_rule['goal_gain']:g}")

    # ---------------- test, once
    # Seeded here, so that the test forecast of a run is the same whether it was trained in one go or resumed
    # (a resume skips the finished phases and the RNG draws they made).
    pyro.set_rng_seed(cfg.seed + 2)
    log(f"evaluating on test ({test_w.num_scored} scored agents, K={cfg.test_samples}, {goals_label}"
        + (f", goal gain c = {float(model.goal_gain):g}, initial velocity over n = {int(model.velocity_steps)} step(s)"
           if gain is not None else "") + ") ...")
    r_test = residuals(test_w, grids["test"])
    res_err = residual_errors(model, r_test)
    # Negative ELBO per residual (an upper bound on the CVAE's NLL, nats; the whole split, in chunks of
    # windows at scale 1) against the no-residual model r ~ N(0, s^2) with s fitted on the training residuals.
    res_elbo = residual_neg_elbo(model, r_test, num_particles=4)
    res_none = no_residual_nll(r_test, residual_rms(r_train))
    ev = dict(chunk=cfg.eval_chunk, device=device, progress=progress)
    if sampler is not None:
        # The test goals are drawn once, so that BNSP (both phases) and the goal-line baseline are compared
        # on the identical K goals of every agent.
        goal_fn = draw_goals(test_w, goal_fn, cfg.test_samples, chunk=cfg.eval_chunk)
        # Kept beside the run (inference.goals.TEST_GOALS_FILE): the goal-line baseline and inference.predict
        # read these very goals instead of drawing them again.
        save_test_goals(out, goal_fn, goals_key(out, test_w, cfg.goal, cfg.test_samples, cfg.seed, cfg.eval_chunk))
    pred2 = forecast(model, test_w, grids["test"], cfg.test_samples, residual=True, goals=goal_fn,
                     desc="test phase 1+2", **ev)
    pred1 = (forecast(model, test_w, grids["test"], cfg.test_samples, residual=False, goals=goal_fn,
                      desc="test phase 1", **ev) if cfg.test_extras else None)
    m2, line = score(test_w, pred2), straight_line_to_goal(test_w)
    m1 = score(test_w, pred1) if pred1 is not None else None
    rows = {}
    if sampler is not None:
        if cfg.test_extras:
            pred_o = forecast(model, test_w, grids["test"], cfg.test_samples, residual=True, goals="oracle",
                              desc="test oracle goals", **ev)
            rows["oracle"] = score(test_w, pred_o)
        gl = score(test_w, straight_lines_to_goals(test_w, goal_fn, cfg.test_samples))
        rows["goal_line"] = gl
    unit = test_w.scenes[0].unit
    goals_meta = "model" if sampler is not None else "oracle"
    arrays = from_windows(test_w, pred2, layout="KWA")
    meta = {"units": unit, "K": cfg.test_samples, "goals": goals_meta, "neighbours": "predicted",
            "selection": "best-of-k", "run_id": out.name, "model": "bnsp (phase 1+2)", "data": cfg.data,
            "split": "test", "dt": 0.4, "collision_radius": float(test_w.scenes[0].collision_radius),
            "goal_gain": float(model.goal_gain), "velocity_steps": int(model.velocity_steps),
            "velocity_rule": cfg.velocity_rule if gain is not None else "fixed"}  # fixed: c = 1, n = 1 (oracle goals)
    save_predictions(out / "predictions.npz", **arrays, meta=meta)
    if pred1 is not None:
        arrays1 = from_windows(test_w, pred1, layout="KWA")
        save_predictions(out / "predictions_phase1.npz", **arrays1, meta={**meta, "model": "bnsp (phase 1 only)"})
    result = {
        "run_dir": str(out), "data": cfg.data, "units": unit, "goals": goals_meta, "K": cfg.test_samples,
        "test": {**({"phase1": m1} if m1 is not None else {}), "phase1+2": m2,
                 "straight_line_to_true_goal (oracle)": line,
                 **({"phase1+2 with oracle goals (oracle)": rows["oracle"]} if "oracle" in rows else {}),
                 **({"goal sampler + straight line": rows["goal_line"]} if "goal_line" in rows else {})},
        "test_residual": {**res_err, "neg_elbo_per_residual_cvae": res_elbo, "nll_per_residual_no_residual": res_none},
        "phase1": {k: st1[k] for k in ("step", "best_step", "best_score", "history", "elapsed_s")},
        "phase2": {k: st2[k] for k in ("step", "best_step", "best_score", "history", "elapsed_s")},
        "goal_gain": gain,
        "k_env_posterior": {"mean": float(model.mu_env.detach()), "sd": float(model.sigma_env.detach())},
        "sigma_obs_px": model.log_sigma_obs.exp().tolist(),
        "wall_time_s": time.time() - t_start,
        "machine": machine(),  # this invocation's (a resumed run's earlier phases may have run elsewhere)
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    log("")
    log(f"test results, {cfg.data}, {test_w.num_scored} agents, {unit}, best-of-{cfg.test_samples}, {goals_label}")
    log(f"  {'model':44s} {'ADE':>7s} {'FDE':>7s} {'ADEmean':>8s} {'FDEmean':>8s}")
    table = []
    if "goal_line" in rows:
        table.append(("goal sampler + straight line", rows["goal_line"]))
    if m1 is not None:
        table.append((f"BNSP phase 1 ({goals_label})", m1))
    table.append((f"BNSP phase 1+2 ({goals_label})", m2))
    if "oracle" in rows:
        table.append(("BNSP phase 1+2, ORACLE goals", rows["oracle"]))
    table.append(("straight line to the true goal, ORACLE", line))
    for name, m in table:
        log(f"  {name:44s} {m['ade']:7.3f} {m['fde']:7.3f} {m['ade_mean']:8.3f} {m['fde_mean']:8.3f}")
    log(f"  one-step residual RMSE on test: no residual {res_err['rmse_no_residual_px']:.2f} px, "
        f"CVAE mean {res_err['rmse_cvae_mean_px']:.2f} px; best of 20 CVAE draws {res_err['mean_best_of_k_error_px']:.2f} px "
        f"vs {res_err['mean_error_no_residual_px']:.2f} px mean error without residual")
    log(f"  one-step residual NLL per residual on test: CVAE (negative ELBO) {res_elbo:.3f} nats, "
        f"no residual N(0, s^2) {res_none:.3f} nats")
    log(f"  q(k_env) = Normal({float(model.mu_env.detach()):.2f}, {float(model.sigma_env.detach()):.2f})")
    if gain is not None:
        how = ("n from the test histories' backtest, c chosen on validation at that n" if test_rule is not None
               else "chosen on validation")
        log(f"  forecast-time goal gain c = {float(model.goal_gain):g}, initial velocity over the last n = "
            f"{int(model.velocity_steps)} observed step(s) ({how}; c = 1, n = 1 = as trained)")
    log(f"wrote {out / 'config.json'}, {out / 'checkpoint.pt'}, {out / 'metrics.json'}, "
        f"{out / 'predictions.npz'} ({goals_label})"
        + (f", {out / 'predictions_phase1.npz'}" if pred1 is not None else "")
        + "".join(f", {out / member_file(m)}" for m in range(0 if sampler is None else 1 + len(sampler.pool)))
        + (f", {out / TEST_GOALS_FILE}" if sampler is not None else ""))
    return result


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    cfg = resolve(args)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    from bnsp_pyro.runtime import tune_allocator

    tune_allocator()
    if not args.distributed:
        return train(cfg, run_dir(args, cfg), resume=args.resume, progress=not args.no_progress)
    distributed.init(cfg.device)
    try:
        out = Path(distributed.broadcast(str(run_dir(args, cfg))))  # rank 0's timestamp names the run
        quiet = not distributed.is_main()
        return train(cfg, out, resume=args.resume, progress=not (args.no_progress or quiet),
                     log=(lambda *a, **k: None) if quiet else print)
    finally:
        distributed.shutdown()


if __name__ == "__main__":
    main()
