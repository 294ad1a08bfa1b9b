"""``python -m inference.predict --run DIR``: posterior-predictive forecasts of a trained run.

Writes ``DIR/predictions.npz`` (DESIGN section 6, world units, ``meta`` saying goals, neighbours and
selection) and ``DIR/posterior.nc`` (ArviZ DataTree of the coefficient and force draws; see
:mod:`inference.posterior`). Neighbours: ``predicted`` (default: every visible agent is rolled out and
the others see its prediction) or ``ground-truth`` (the authors' setting: each agent sees the others at
their true future positions; an ORACLE, labelled as such).

Goal sources: ``model`` (the run's goal sampler, when the run has one), ``ynet`` (the precomputed Y-net
goals of the SDD NSP test set, ``--data sdd:nsp``: K = 20), ``oracle`` (the true endpoint; an ORACLE,
labelled as such everywhere). Selection: ``best-of-k`` (standard sampling: all K samples are written)
or ``per-step-oracle`` (the paper's "ultra-sampling": at each step the sample nearest the truth; an
ORACLE, written as K = 1 and labelled).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.metrics import per_step_oracle
from bnsp_pyro.predictions import from_windows, save_predictions
from inference.api import Forecaster
from inference.forecast import score
from inference.posterior import build_posterior, save_posterior


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m inference.predict", description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="run directory written by python -m inference.svi")
    ap.add_argument("--data", help="data spec (default: the run's)")
    ap.add_argument("--split", default="test", choices=["val", "test"])
    ap.add_argument("--num-samples", type=int, default=20, help="K samples per agent (default 20)")
    ap.add_argument("--goals", default="model", choices=["model", "ynet", "oracle"])
    ap.add_argument("--num-candidates", type=int, default=None,
                    help="goal candidates per agent and ensemble member before they are reduced to K (default: the "
                         "run's policy.json)")
    ap.add_argument("--selection", default="best-of-k", choices=["best-of-k", "per-step-oracle"])
    ap.add_argument("--neighbours", default="predicted", choices=["predicted", "ground-truth"],
                    help="ground-truth: others follow their true future (the paper's setup; an ORACLE)")
    ap.add_argument("--goal-gain", type=float, default=None,
                    help="gain c on every k_goal draw (default: the run's policy.json; 1 = the model as trained)")
    ap.add_argument("--velocity-steps", type=int, default=None,
                    help="initial velocity: the mean of the last n observed steps (default: the run's policy.json, "
                         "the history rule on this split's observed histories; 1 = the model as trained)")
    ap.add_argument("--no-residual", action="store_true", help="phase-1 physics only (aleatoric)")
    ap.add_argument("--no-posterior", action="store_true", help="skip posterior.nc")
    ap.add_argument("--out", help="output folder (default: the run directory)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0, help="the rollouts' noise (default 0)")
    ap.add_argument("--goal-seed", type=int, default=None,
                    help="goals model: draw the goals with this seed instead of the run's own (default: the run's "
                         "seed, i.e. its test forecast's goals); with --seed, separates the goal draw's noise from the "
                         "rollouts'")
    ap.add_argument("--chunk", type=int, default=32, help="windows per forward pass")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


def ynet_goals(windows):
    """The precomputed Y-net goals of the NSP SDD test set: ``goals(win, 20) -> [20, w, 1, 2]`` px."""
    from bnsp_pyro.data import sdd

    g = torch.as_tensor(sdd.ynet_goals()).permute(1, 0, 2)[:, :, None, :]  # [20, W, 1, 2] px
    keys = {int(i): n for n, i in enumerate(windows.agent_id[:, 0].tolist())}
    rows = torch.as_tensor([keys[int(i)] for i in windows.agent_id[:, 0].tolist()])  # window -> NSP row
    return g[:, rows]


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.num_samples < 1:
        raise DataError("--num-samples must be >= 1")
    if args.num_candidates is not None and args.num_candidates < 1:
        raise DataError("--num-candidates must be >= 1")
    if (args.num_candidates is not None or args.goal_seed is not None) and args.goals != "model":
        raise DataError("--num-candidates and --goal-seed apply to --goals model only")
    if args.goal_gain is not None and not (np.isfinite(args.goal_gain) and args.goal_gain > 0):
        raise DataError(f"--goal-gain must be a finite number > 0, got {args.goal_gain}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available on this machine")
    from bnsp_pyro.runtime import tune_allocator

    tune_allocator()
    run = Path(args.run)
    fc = Forecaster.load(run, args.device)
    policy = fc.policy.override(args.goal_gain, args.velocity_steps, args.num_candidates)
    spec = args.data or fc.cfg.data
    out = Path(args.out) if args.out else run
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    windows = load_split(spec, args.split)
    goals = args.goals
    if args.goals == "ynet":
        if spec != "sdd:nsp" or args.split != "test":
            raise DataError("--goals ynet exists only for --data sdd:nsp --split test (the NSP SDD test set)")
        if args.num_samples != 20:
            raise DataError("--goals ynet provides exactly 20 goals per agent; use --num-samples 20")
        goals = ynet_goals(windows)
    oracle = args.goals == "oracle" or args.selection == "per-step-oracle" or args.neighbours == "ground-truth"
    label = "ORACLE " if oracle else ""
    print(f"{label}forecasting {spec} {args.split}: {windows.summary()}, K={args.num_samples}, goals={args.goals}, "
          f"neighbours={args.neighbours}, selection={args.selection}")
    pred, rec, chosen, goals_from = fc.predict_windows(
        windows, args.num_samples, args.seed, goals=goals, residual=not args.no_residual, policy=policy,
        ground_truth_neighbours=args.neighbours == "ground-truth", goal_seed=args.goal_seed, chunk=args.chunk,
        progress=not args.no_progress)
    print(f"goal gain c = {chosen['goal_gain']:g}, initial velocity over n = {chosen['velocity_steps']} step(s)"
          + (" (this split's history backtest)" if "backtest" in chosen else ""))
    arrays = from_windows(windows, pred, layout="KWA")
    pred_np = arrays["pred"].numpy()
    if args.selection == "per-step-oracle":
        pred_np = per_step_oracle(pred_np, arrays["gt"].numpy())
    meta = {"units": windows.scenes[0].unit, "K": int(pred_np.shape[1]), "goals": args.goals,
            "neighbours": args.neighbours, "selection": args.selection, "run_id": run.name, "data": spec,
            "split": args.split, "residual": not args.no_residual, "samples_drawn": args.num_samples,
            "collision_radius": float(windows.scenes[0].collision_radius), "seed": args.seed,
            "goal_gain": chosen["goal_gain"], "velocity_steps": chosen["velocity_steps"], "policy": policy.to_json()}
    if "backtest" in chosen:  # this split's history backtest by window n (world units; the future never read)
        meta["velocity_backtest"] = chosen["backtest"]
    if args.goals == "model":
        meta.update(goal_candidates=policy.num_candidates, goals_from=goals_from,
                    goal_seed=int(fc.cfg.seed if args.goal_seed is None else args.goal_seed))
    all_samples = arrays["pred"]
    arrays["pred"] = pred_np
    npz = save_predictions(out / "predictions.npz", **arrays, meta=meta)
    written = [str(npz)]
    if not args.no_posterior:
        dt = build_posterior(all_samples.numpy(), np.asarray(arrays["obs"]), np.asarray(arrays["gt"]),
                             arrays["scene"], arrays["frame"], arrays["agent_id"], {k: v.numpy() for k, v in rec.items()},
                             meta)
        written.append(str(save_posterior(dt, out / "posterior.nc")))
    result = {"files": written, "meta": meta, "wall_time_s": time.time() - t0}
    if args.selection == "best-of-k":
        m = result["metrics"] = score(windows, pred)
        print(f"{label}best-of-{args.num_samples} ADE {m['ade']:.3f} FDE {m['fde']:.3f} {meta['units']} "
              f"(sample mean {m['ade_mean']:.3f}/{m['fde_mean']:.3f}) over {m['num_agents']} agents")
    print("wrote " + ", ".join(written))
    print(f"score it with: python -m inference.evaluate {npz}")
    return result


if __name__ == "__main__":
    main()
