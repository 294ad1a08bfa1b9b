"""``python -m inference.svi``: train BNSP-SFM with SVI (Trace_ELBO) in two phases, choose the forecast policy on
validation, and evaluate once on test.

Phase 0 trains the goal sampler, phase 1 the forces (aleatoric), phase 2 the residual CVAE (epistemic); then the
forecast policy (:mod:`inference.policy`) is chosen on validation and the test split is forecast once
(:mod:`inference.phases`). ``--budget demo|quick|default`` sizes every phase and the policy search together.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from datetime import datetime
from pathlib import Path

import pyro
import torch

from bnsp_pyro import physics
from bnsp_pyro.data import experiment_name
from bnsp_pyro.data.paths import REPO_ROOT
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.runtime import machine
from inference import distributed, phases
from inference.config import BUDGETS, TrainConfig, budget_for_steps, from_dict, load_config, to_dict
from inference.fit import Checkpoint
from inference.goals import GOAL_SAMPLER_FILE, TEST_GOALS_FILE
from inference.policy import POLICY_FILE
from models.bnsp import BNSP, rollout_batch


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m inference.svi", description=__doc__.split("\n")[0])
    ap.add_argument("--data", help="synthetic (default), eth_ucy:<scene>, sdd, sdd:nsp, or a path")
    ap.add_argument("--out", help="run directory (default runs/<data>-<timestamp>)")
    ap.add_argument("--budget", choices=list(BUDGETS), default=None,
                    help="named budget that sizes phases 0-2, the policy search and the test pass (default: default; "
                         "with only step flags, the smallest budget whose phase 1 is at least --phase1-steps)")
    ap.add_argument("--config", help="JSON file of TrainConfig fields on top of the budget (see inference/config.py)")
    ap.add_argument("--phase0-steps", type=int, help="goal sampler SVI steps per member (0 = no goal sampler)")
    ap.add_argument("--phase1-steps", type=int)
    ap.add_argument("--phase2-steps", type=int)
    ap.add_argument("--batch-size", type=int)
    ap.add_argument("--num-samples", type=int, help="K for the test evaluation (default 20)")
    ap.add_argument("--device", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int)
    ap.add_argument("--resume", action="store_true", help="continue the run in --out (or the latest run of --data)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars (they appear only on a terminal)")
    ap.add_argument("--distributed", action="store_true",
                    help="data-parallel training over the processes of `torchrun --nproc_per_node N` (DDP; gloo on "
                         "CPU, nccl on CUDA); --batch-size is the global batch; rank 0 evaluates and writes")
    return ap.parse_args(argv)


def resolve(args) -> TrainConfig:
    budget = args.budget
    if budget is None and args.config is None and args.phase1_steps is not None:
        budget = budget_for_steps(args.phase1_steps)
        print(f"budget {budget} (the smallest whose phase 1 has at least --phase1-steps {args.phase1_steps}; "
              f"--budget sets it)")
    cfg = load_config(args.config, budget or "default")
    over = {"data": args.data, "phase0_steps": args.phase0_steps, "phase1_steps": args.phase1_steps,
            "phase2_steps": args.phase2_steps, "batch_size": args.batch_size, "test_samples": args.num_samples,
            "device": args.device, "seed": args.seed}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in over.items() if v is not None})
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available on this machine")
    for k in ("batch_size", "test_samples", "val_samples", "eval_every", "checkpoint_every", "goal.members",
              "test_windows", "collision_steps"):
        v = getattr(cfg.goal, "members") if k == "goal.members" else getattr(cfg, k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            raise DataError(f"config: {k} must be an integer >= 1, got {v!r}")
    return cfg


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


def open_run(cfg: TrainConfig, out: Path, resume: bool, log=print) -> TrainConfig:
    """Check the run directory and write ``config.json``; on ``resume`` the run's own config wins."""
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    # A run killed in phase 0 has only the goal sampler's checkpoint (phase 0 resumes from it): it is a started run.
    started = [p.name for p in (out / "checkpoint.pt", out / GOAL_SAMPLER_FILE) if p.exists()]
    if resume:
        if not started or not cfg_path.exists():
            raise DataError(f"{out}: --resume but no checkpoint.pt, {GOAL_SAMPLER_FILE} or config.json there")
        try:
            saved = from_dict(json.loads(cfg_path.read_text()), str(cfg_path))
        except DataError as err:
            raise DataError(f"{err} (the run was made by another version of bnsp-pyro: start a new run)") from None
        if saved != dataclasses.replace(cfg, device=saved.device):
            log(f"note: resuming with the run's saved config {cfg_path} (command-line changes ignored)")
        cfg = dataclasses.replace(saved, device=cfg.device)
    elif started:
        raise DataError(f"{out}: already holds a run ({', '.join(started)}); pass --resume or another --out")
    distributed.barrier()  # every rank has checked the run directory before rank 0 writes into it
    if distributed.is_main():
        cfg_path.write_text(json.dumps(to_dict(cfg), indent=2))
    log(f"run directory: {out}")
    info = distributed.current()
    if info is not None:
        if cfg.batch_size % info.world:
            raise DataError(f"--distributed: batch size {cfg.batch_size} does not split over {info.world} processes")
        log(f"data-parallel: {info.world} processes ({info.device.type}), global batch {cfg.batch_size} windows = "
            f"{cfg.batch_size // info.world} per process")
    return cfg


def train(cfg: TrainConfig, out: Path, resume: bool, progress: bool = True, log=print) -> dict:
    """Train every phase into ``out``, choose the forecast policy, evaluate on test; returns ``metrics.json``."""
    t_start, info = time.time(), distributed.current()
    device = torch.device(cfg.device) if info is None else info.device
    cfg = open_run(cfg, out, resume, log)
    pyro.set_rng_seed(cfg.seed + 1009 * distributed.rank())  # ranks draw their own noise; rank 0 = one process
    data = phases.load_data(cfg, device, log)
    t = {"load": time.time() - t_start}
    sampler = phases.phase0(cfg, out, data, device, progress, log)
    t["phase0"] = time.time() - t_start - sum(t.values())
    model = BNSP(cfg.model).to(device)
    ckpt = Checkpoint(out / "checkpoint.pt", model, extra={"config": to_dict(cfg)})
    st1 = phases.phase1(cfg, model, ckpt, data, device, progress, log, sampler=sampler)
    t["phase1"] = time.time() - t_start - sum(t.values())
    st2, r_train = phases.phase2(cfg, model, ckpt, data, device, progress, log)
    t["phase2"] = time.time() - t_start - sum(t.values())
    if not distributed.is_main():
        return {"run_dir": str(out), "rank": distributed.rank()}  # rank 0 chooses, evaluates and writes
    trained = {"phase1_step": st1["step"], "phase2_step": st2["step"]}
    pol, selection = phases.policy(cfg, out, model, sampler, data, trained, device, progress, log)
    t["policy"] = time.time() - t_start - sum(t.values())
    ev = phases.test(cfg, out, model, sampler, pol, data, r_train, device, progress, log)
    t["test"] = time.time() - t_start - sum(t.values())
    result = {"run_dir": str(out), "data": cfg.data, "units": data.test.scenes[0].unit, "K": cfg.test_samples,
              "goals": "model" if sampler is not None else "oracle", **ev, "policy": pol.to_json(),
              **{p: {k: s[k] for k in ("step", "best_step", "best_score", "history", "elapsed_s")}
                 for p, s in (("phase1", st1), ("phase2", st2))},
              "k_env_posterior": {"mean": float(model.mu_env.detach()), "sd": float(model.sigma_env.detach())},
              "sigma_obs_px": model.log_sigma_obs.exp().tolist(), "wall_s": t, "wall_time_s": time.time() - t_start,
              "machine": machine()}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    report(cfg, out, result, data, model, sampler, log)
    return result


def report(cfg: TrainConfig, out: Path, result: dict, data, model: BNSP, sampler, log=print) -> None:
    """The closing table: test ADE/FDE of every row beside constant velocity, what was learned (beside the truth on
    the synthetic crowd), and the files written."""
    from inference.forecast import constant_velocity, score

    rows = result["test"]
    test_w = phases.test_split(cfg, data)
    cv = score(test_w, constant_velocity(test_w.world).movedim(-3, 0))
    unit, label = result["units"], "model goals" if sampler is not None else phases.ORACLE
    log("")
    n, total = result["test_windows"]
    sub = f" (a seeded subset of {n} of {total} test windows)" if n < total else ""
    log(f"test results, {cfg.data}, {rows['phase1+2']['num_agents']} agents{sub}, {unit}, best-of-{cfg.test_samples}, "
        f"{label}")
    log(f"  {'model':44s} {'ADE':>7s} {'FDE':>7s} {'ADEmean':>8s} {'FDEmean':>8s}")
    order = [("goal sampler + straight line", "goal sampler + straight line"), ("phase1", f"BNSP phase 1 ({label})"),
             ("phase1+2", f"BNSP phase 1+2 ({label})"),
             ("phase1+2 with oracle goals (oracle)", "BNSP phase 1+2, ORACLE goals"),
             ("straight_line_to_true_goal (oracle)", "straight line to the true goal, ORACLE")]
    for key, name in order:
        if key in rows:
            m = rows[key]
            log(f"  {name:44s} {m['ade']:7.3f} {m['fde']:7.3f} {m['ade_mean']:8.3f} {m['fde_mean']:8.3f}")
    log(f"  {'constant velocity (one sample)':44s} {cv['ade']:7.3f} {cv['fde']:7.3f}")
    tp = result["test_policy"]
    log(f"  forecast policy: goal gain c = {tp['goal_gain']:g}, initial velocity over the last n = "
        f"{tp['velocity_steps']} observed step(s) ({out / POLICY_FILE})")
    k_goal, k_col = learned_coefficients(model, data)
    truth = cfg.data == "synthetic"
    if truth:
        from bnsp_pyro.data.synthetic import TRUE_K_COL_MEAN, TRUE_K_ENV, TRUE_K_GOAL_MEAN
    log(f"  learned coefficients (posterior means on the test histories){', beside the simulated truth' if truth else ''}:")
    for name, val, true, unit in (("k_goal", k_goal, TRUE_K_GOAL_MEAN if truth else None, "1/s"),
                                  ("k_col", k_col, TRUE_K_COL_MEAN if truth else None, "m/s^2"),
                                  ("k_env", float(model.mu_env.detach()), TRUE_K_ENV if truth else None,
                                   physics.k_env_unit(model.cfg.physics))):
        log(f"    {name:7s} {val:9.3f} {unit:8s}" + (f"   simulated {true:g}" if true is not None else ""))
    files = ["config.json", "checkpoint.pt", POLICY_FILE, "metrics.json", "predictions.npz"]
    files += ["predictions_phase1.npz"] if "phase1" in rows else []
    files += [] if sampler is None else [GOAL_SAMPLER_FILE]
    files += [TEST_GOALS_FILE] if sampler is not None else []
    files += ["posterior.nc"] if result.get("posterior") else []
    log(f"wrote {', '.join(str(out / f) for f in files)}")


@torch.no_grad()
def learned_coefficients(model: BNSP, data, windows: int = 16) -> tuple[float, float]:
    """Mean ``k_goal`` and mean ``k_col`` over agents, steps (and neighbour pairs) of the guide's first-step means
    on a few test windows with their true goals: what the model learned, in the units of the priors."""
    from models.bnsp import sample_posterior_predictive

    w = data.test.index(torch.arange(min(windows, len(data.test))))
    rb = rollout_batch(w, data.grids["test"], observe_future=False)
    rec = {}
    rb = dataclasses.replace(rb, goal=rb.goal[None])
    with pyro.poutine.block():
        sample_posterior_predictive(model, rb, residual=False, record=rec, replay_model=False)
    mask = w.rolled
    k_goal = torch.stack(rec["k_goal"], -1)[0][mask].mean()
    kc = torch.stack(rec["k_col"], 0)[:, 0]  # [F, W, A, N]
    km = torch.stack(rec["neighbour_mask"], 0)[:, 0]
    k_col = kc[km].mean() if bool(km.any()) else torch.tensor(float("nan"))
    return float(k_goal), float(k_col)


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
