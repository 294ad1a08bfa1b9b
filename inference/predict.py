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
import json
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows, save_predictions
from inference.config import from_dict
from inference.forecast import forecast, score
from inference.posterior import build_posterior, save_posterior
from models.bnsp import BNSP


def validation_gain_rows(run: Path) -> list[dict]:
    """The run's validation scores of every (c, n) pair (``phases["goal_gain"]["val"]``; [] when none were taken)."""
    state = torch.load(Path(run) / "checkpoint.pt", map_location="cpu", weights_only=False)
    return list((state.get("phases", {}).get("goal_gain") or {}).get("val") or [])


def load_run(run: Path, device="cpu"):
    """(TrainConfig, BNSP with the run's trained parameters) from a run directory."""
    run = Path(run)
    cfg_path, ckpt_path = run / "config.json", run / "checkpoint.pt"
    for p in (cfg_path, ckpt_path):
        if not p.exists():
            raise DataError(f"{p}: missing (is {run} a run directory of python -m inference.svi?)")
    cfg = from_dict(json.loads(cfg_path.read_text()), str(cfg_path))
    state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    if "phase2" not in state.get("phases", {}) or not state["phases"]["phase2"].get("done"):
        print(f"warning: {run} has not finished phase 2; forecasting with its latest parameters")
    model = BNSP(cfg.model)
    model.load_state_dict(state["model"])
    model.train_only()  # everything frozen
    return cfg, model.to(device).eval()


def per_step_oracle(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """At each step, the sample nearest the truth: [N, K, F, 2] -> [N, 1, F, 2]. An ORACLE."""
    d = np.linalg.norm(pred - gt[:, None], axis=-1)  # [N, K, F]
    k = d.argmin(1)  # [N, F]
    return np.take_along_axis(pred, k[:, None, :, None], 1)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m inference.predict", description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="run directory written by python -m inference.svi")
    ap.add_argument("--data", help="data spec (default: the run's)")
    ap.add_argument("--split", default="test", choices=["val", "test"])
    ap.add_argument("--num-samples", type=int, default=20, help="K samples per agent (default 20)")
    ap.add_argument("--goals", default="model", choices=["model", "ynet", "oracle"])
    ap.add_argument("--num-candidates", type=int, default=None,
                    help="goal candidates per agent before they are reduced to K (goals model; default the run's "
                         "GoalSamplerConfig.num_candidates, 3000; at most K: K raw draws, no reducer): more cost more "
                         "time and cover the endpoints better")
    ap.add_argument("--selection", default="best-of-k", choices=["best-of-k", "per-step-oracle"])
    ap.add_argument("--neighbours", default="predicted", choices=["predicted", "ground-truth"],
                    help="ground-truth: others follow their true future (the paper's setup; an ORACLE)")
    ap.add_argument("--goal-gain", type=float, default=None,
                    help="forecast-time gain c on every k_goal draw (default: the run's, chosen on validation after "
                         "phase 2, TrainConfig.goal_gains; 1 = the model as trained)")
    ap.add_argument("--velocity-steps", type=int, default=None,
                    help="forecast-time initial velocity: the mean of the last n observed steps (default: the run's, "
                         "chosen on validation with the gain, TrainConfig.velocity_steps; 1 = the model as trained)")
    ap.add_argument("--no-residual", action="store_true", help="phase-1 physics only (aleatoric)")
    ap.add_argument("--no-posterior", action="store_true", help="skip posterior.nc")
    ap.add_argument("--out", help="output folder (default: the run directory)")
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0, help="the rollouts' noise (default 0; model goals are the run's own "
                    "test goals, drawn with the run's seed, unless --goal-seed)")
    ap.add_argument("--goal-seed", type=int, default=None,
                    help="goals model: draw the goals from the run's goal sampler with this seed instead of the run's "
                         "own (default: the run's seed, i.e. its test forecast's goals); with --seed, separates the "
                         "goal draw's noise from the rollouts'")
    ap.add_argument("--chunk", type=int, default=32, help="windows per forward pass")
    ap.add_argument("--no-progress", action="store_true")
    return ap.parse_args(argv)


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.num_samples < 1:
        raise DataError("--num-samples must be >= 1")
    if args.num_candidates is not None and args.num_candidates < 1:
        raise DataError("--num-candidates must be >= 1")
    if args.num_candidates is not None and args.goals != "model":
        raise DataError("--num-candidates applies to --goals model only")
    if args.goal_seed is not None and args.goals != "model":
        raise DataError("--goal-seed applies to --goals model only")
    if args.goal_gain is not None and not (np.isfinite(args.goal_gain) and args.goal_gain > 0):
        raise DataError(f"--goal-gain must be a finite number > 0, got {args.goal_gain}")
    if args.velocity_steps is not None:
        from inference.svi import check_velocity_choices

        check_velocity_choices([args.velocity_steps], "--velocity-steps")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise DataError("--device cuda: no CUDA device is available on this machine")
    from bnsp_pyro.runtime import tune_allocator

    tune_allocator()
    run = Path(args.run)
    cfg, model = load_run(run, args.device)
    if args.goal_gain is not None:
        model.goal_gain.fill_(args.goal_gain)
    if args.velocity_steps is not None:
        model.velocity_steps.fill_(args.velocity_steps)
    spec = args.data or cfg.data
    out = Path(args.out) if args.out else run
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    windows = load_split(spec, args.split)
    grid = grid_for_scenes(windows.scenes, cfg.model.physics)
    velocity = None
    if args.goal_gain is None and args.velocity_steps is None:
        # The run's rule (TrainConfig.velocity_rule): with "history", n from this split's own observed histories
        # and c chosen on validation at that n, exactly as the run's own test forecast chose them.
        from inference.forecast import apply_velocity_rule

        velocity = apply_velocity_rule(model, windows, cfg.velocity_rule, validation_gain_rows(run),
                                       cfg.velocity_steps)
        if velocity is not None:
            print(f"initial velocity over n = {velocity['velocity_steps']} step(s) (this split's history backtest), "
                  f"goal gain c = {velocity['goal_gain']:g} (validation, at that n)")
    goals_from = None
    if args.goals == "model":
        from inference.goals import draw_run_goals  # the run's goal sampler (phase 0)

        # Drawn as the run's own test forecast drew them (its seed, its chunks), so a forecast of the test split
        # under other settings (the ORACLE ones) starts from the default forecast's very goals; read from the
        # run's test_goals.npz when they are the same goals.
        goal_seed = int(cfg.seed if args.goal_seed is None else args.goal_seed)
        goals, goals_from = draw_run_goals(run, windows, cfg, args.num_samples, args.device,
                                           num_candidates=args.num_candidates, seed=goal_seed)
    elif args.goals == "ynet":
        if spec != "sdd:nsp" or args.split != "test":
            raise DataError("--goals ynet exists only for --data sdd:nsp --split test (the NSP SDD test set)")
        if args.num_samples != 20:
            raise DataError("--goals ynet provides exactly 20 goals per agent; use --num-samples 20")
        from bnsp_pyro.data import sdd

        g = torch.as_tensor(sdd.ynet_goals()).permute(1, 0, 2)[:, :, None, :]  # [20, W, 1, 2] px

        def goals(win, k, _g=g, _keys={int(i): n for n, i in enumerate(windows.agent_id[:, 0].tolist())}):
            rows = torch.as_tensor([_keys[int(i)] for i in win.agent_id[:, 0].tolist()])  # window -> NSP row
            return _g[:, rows]
    else:
        goals = "oracle"
    oracle = args.goals == "oracle" or args.selection == "per-step-oracle" or args.neighbours == "ground-truth"
    label = "ORACLE " if oracle else ""
    print(f"{label}forecasting {spec} {args.split}: {windows.summary()}, K={args.num_samples}, goals={args.goals}, "
          f"neighbours={args.neighbours}, selection={args.selection}")
    torch.manual_seed(args.seed)  # the rollouts' noise, the same whether the goals were read or drawn
    pred, rec = forecast(model, windows, grid, args.num_samples, residual=not args.no_residual, goals=goals,
                         chunk=args.chunk, device=args.device, progress=not args.no_progress, record=True,
                         ground_truth_neighbours=args.neighbours == "ground-truth")
    arrays = from_windows(windows, pred, layout="KWA")
    pred_np = arrays["pred"].numpy()
    if args.selection == "per-step-oracle":
        pred_np = per_step_oracle(pred_np, arrays["gt"].numpy())
    meta = {"units": windows.scenes[0].unit, "K": int(pred_np.shape[1]), "goals": args.goals,
            "neighbours": args.neighbours, "selection": args.selection, "run_id": run.name, "data": spec,
            "split": args.split, "residual": not args.no_residual, "samples_drawn": args.num_samples,
            "collision_radius": float(windows.scenes[0].collision_radius), "seed": args.seed,
            "goal_gain": float(model.goal_gain), "velocity_steps": int(model.velocity_steps),
            "velocity_rule": "given" if velocity is None and (args.goal_gain is not None or args.velocity_steps is not None)
            else cfg.velocity_rule}
    if velocity is not None:  # this split's history backtest by window n (world units; the future never read)
        meta["velocity_backtest"] = velocity["backtest"]
    if args.goals == "model":
        meta["goal_candidates"] = int(args.num_candidates or cfg.goal.num_candidates)
        meta["goals_from"] = goals_from
        meta["goal_seed"] = goal_seed
    arrays["pred"] = pred_np
    npz = save_predictions(out / "predictions.npz", **arrays, meta=meta)
    m = score(windows, pred) if args.selection == "best-of-k" else None
    written = [str(npz)]
    if not args.no_posterior:
        dt = build_posterior(arrays["pred"] if args.selection == "best-of-k" else from_windows(windows, pred, layout="KWA")["pred"].numpy(),
                             np.asarray(arrays["obs"]), np.asarray(arrays["gt"]), arrays["scene"], arrays["frame"],
                             arrays["agent_id"], {k: v.numpy() for k, v in rec.items()}, meta)
        written.append(str(save_posterior(dt, out / "posterior.nc")))
    result = {"files": written, "meta": meta, "wall_time_s": time.time() - t0}
    if m is not None:
        result["metrics"] = m
        print(f"{label}best-of-{args.num_samples} ADE {m['ade']:.3f} FDE {m['fde']:.3f} {meta['units']} "
              f"(sample mean {m['ade_mean']:.3f}/{m['fde_mean']:.3f}) over {m['num_agents']} agents")
    print("wrote " + ", ".join(written))
    print(f"score it with: python -m inference.evaluate {npz}")
    return result


if __name__ == "__main__":
    main()
