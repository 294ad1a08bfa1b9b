"""Constant-velocity baselines, written as ``predictions.npz`` for :mod:`inference.evaluate`.

* ``cv``: extrapolate the last observed step, in world units, ``p(H-1+t) = p(H-1) + t (p(H-1) - p(H-2))``
  for ``t = 1..F`` (K = 1).
* ``cv-sampled`` (Schoeller et al. 2020, "What the constant velocity model can teach us about
  pedestrian motion prediction"): the same, with the last step rotated by an angle
  ``theta ~ Normal(0, 25 deg)`` drawn per agent and sample (K = ``--num-samples``, default 20).

Usage::

    python -m inference.baselines --model cv --data eth_ucy:all --out runs/cv
    python -m inference.evaluate runs/cv/*/predictions.npz

A spec naming one experiment writes ``OUT/predictions.npz``; a spec naming several (``eth_ucy:all``)
writes ``OUT/<experiment>/predictions.npz`` for each.
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from bnsp_pyro.data import DT, expand_spec, experiment_name, load_split
from bnsp_pyro.data.batch import SceneWindows
from inference.forecast import constant_velocity  # noqa: F401  (the baseline itself)
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.metrics import ade_fde
from bnsp_pyro.predictions import from_windows, save_predictions

MODELS = ("cv", "cv-sampled", "goal-line")


@dataclass(frozen=True)
class BaselineConfig:
    model: str = "cv"
    data: str = "eth_ucy:all"
    out: str = "runs/baselines"
    split: str = "test"
    num_samples: int = 20        # K for cv-sampled (cv always has K = 1)
    angle_std_deg: float = 25.0  # Schoeller et al. 2020, sigma of the velocity rotation (degrees)
    seed: int = 0
    run: str | None = None       # goal-line: the svi run whose goal sampler draws the goals ({experiment} expands)


def predict(windows: SceneWindows, cfg: BaselineConfig, generator: torch.Generator,
            spec: str = "") -> torch.Tensor:
    """[W, A, K, F, 2] baseline futures for every agent of ``windows``, world units."""
    if cfg.model == "goal-line":
        from inference.api import Forecaster
        from inference.forecast import straight_lines_to_goals
        from inference.goals import draw_run_goals

        if not cfg.run:
            raise DataError("--model goal-line needs --run DIR (an inference.svi run with a goal sampler; "
                            "{experiment} in DIR expands per experiment)")
        run = Path(cfg.run.format(experiment=experiment_name(spec)))
        if not (run / "config.json").exists():
            raise DataError(f"{run}: not a run directory of python -m inference.svi (no config.json)")
        # The very goals BNSP used in that run's predictions.npz: read from the run's test_goals.npz, or drawn
        # chunk by chunk exactly as its test forecast drew them (its seed, its chunks).
        # (So the run's seed draws them, whatever --seed says: --seed is cv-sampled's.)
        fc = Forecaster.load(run)
        goals, _ = draw_run_goals(run, windows, fc.cfg, fc.policy, cfg.num_samples)
        lines = straight_lines_to_goals(windows, goals, cfg.num_samples)
        return lines.permute(1, 2, 0, 3, 4)  # [W, A, K, F, 2]
    k = 1 if cfg.model == "cv" else cfg.num_samples
    std = 0.0 if cfg.model == "cv" else math.radians(cfg.angle_std_deg)
    return constant_velocity(windows.world, k, std, generator)


def _units(windows: SceneWindows) -> tuple[str, float]:
    units = {s.unit for s in windows.scenes}
    radii = {float(s.collision_radius) for s in windows.scenes}
    if len(units) != 1 or len(radii) != 1:
        raise DataError(f"scenes mix units {sorted(units)} or collision radii {sorted(radii)}; "
                        "evaluate them as separate specs")
    return units.pop(), radii.pop()


def run_experiment(spec: str, cfg: BaselineConfig, out_path: Path) -> dict:
    """Load one experiment, predict, write ``out_path``; return a summary dict."""
    t0 = time.perf_counter()
    windows = load_split(spec, cfg.split)
    if windows.num_scored == 0:
        raise DataError(f"{spec}: the {cfg.split} split has no scored agents")
    gen = torch.Generator().manual_seed(cfg.seed)
    arrays = from_windows(windows, predict(windows, cfg, gen, spec), layout="WAK")  # pred [N, K, F, 2]
    unit, radius = _units(windows)
    meta = {
        "units": unit, "goals": "model" if cfg.model == "goal-line" else "none", "neighbours": "none",
        "selection": "best-of-k",
        "run_id": f"baseline-{cfg.model}-seed{cfg.seed}", "model": cfg.model, "data": spec,
        "experiment": experiment_name(spec), "split": cfg.split, "seed": cfg.seed,
        "collision_radius": radius, "dt": DT,
        "angle_std_deg": cfg.angle_std_deg if cfg.model == "cv-sampled" else 0.0,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    save_predictions(out_path, **arrays, meta=meta)
    m = ade_fde(arrays["pred"], arrays["gt"])
    return {"experiment": meta["experiment"], "path": str(out_path), "agents": len(arrays["agent_id"]),
            "K": int(arrays["pred"].shape[1]), "ade": float(m["ade"]), "fde": float(m["fde"]),
            "units": unit, "seconds": time.perf_counter() - t0}


def parse_args(argv=None) -> BaselineConfig:
    d = BaselineConfig()
    p = argparse.ArgumentParser(prog="python -m inference.baselines", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=MODELS, default=d.model, help="baseline (default %(default)s)")
    p.add_argument("--data", default=d.data, help="data spec, e.g. eth_ucy:zara1, eth_ucy:all, a folder (default %(default)s)")
    p.add_argument("--out", default=d.out, help="output folder (default %(default)s)")
    p.add_argument("--split", default=d.split, choices=("train", "val", "test"), help="default %(default)s")
    p.add_argument("--num-samples", type=int, default=d.num_samples, help="K for cv-sampled (default %(default)s)")
    p.add_argument("--angle-std-deg", type=float, default=d.angle_std_deg,
                   help="rotation std for cv-sampled, degrees (default %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="default %(default)s")
    p.add_argument("--run", default=None, help="goal-line: svi run directory whose goal sampler gives the goals "
                   "({experiment} expands to eth, hotel, ... for eth_ucy:all)")
    a = p.parse_args(argv)
    if a.num_samples < 1:
        p.error("--num-samples must be at least 1")
    return BaselineConfig(model=a.model, data=a.data, out=a.out, split=a.split, num_samples=a.num_samples,
                          angle_std_deg=a.angle_std_deg, seed=a.seed, run=a.run)


@cli_errors
def main(argv=None) -> dict:
    """Run the CLI; returns ``{"config": ..., "experiments": [summary, ...]}``."""
    cfg = parse_args(argv)
    specs = expand_spec(cfg.data)
    out = Path(cfg.out)
    results = []
    for i, spec in enumerate(specs, 1):
        path = out / experiment_name(spec) / "predictions.npz" if len(specs) > 1 else out / "predictions.npz"
        print(f"[{i}/{len(specs)}] {cfg.model} on {spec} ({cfg.split}) ...", flush=True)
        r = run_experiment(spec, cfg, path)
        results.append(r)
        print(f"      {r['agents']} agents, K={r['K']}: ADE {r['ade']:.3f} FDE {r['fde']:.3f} {r['units']} "
              f"({r['seconds']:.1f} s) -> wrote {r['path']}", flush=True)
    if len(results) > 1:
        ade = sum(r["ade"] for r in results) / len(results)
        fde = sum(r["fde"] for r in results) / len(results)
        print(f"average over {len(results)} experiments: ADE {ade:.3f} FDE {fde:.3f}")
    files = " ".join(r["path"] for r in results) if len(results) <= 1 else str(out / "*" / "predictions.npz")
    print(f"evaluate with: python -m inference.evaluate {files}")
    return {"config": cfg.__dict__, "experiments": results}


if __name__ == "__main__":
    main()
