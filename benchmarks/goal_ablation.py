"""Goal-sampler variants trained as phase 0 alone: validation and leave-one-out test endpoint error.

``python -m benchmarks.goal_ablation [--scenes eth,hotel,univ,zara1,zara2] [--variants history,neighbours]
[--steps N] [--seed S] [--jobs N] [--out DIR]``

For each scene and variant this trains only the goal sampler (``models.goal_sampler.train_goal_sampler``,
phase 0 of ``python -m inference.svi``, with ``inference.config.TrainConfig``'s phase-0 settings and the
same evaluation schedule), then scores it:

* **validation** (what selection may use): best-of-20 endpoint FDE of the chosen latent scale and reducer
  at the test-time number of candidates, on phase 0's fixed validation subset (about 2000 scored agents);
* **test**: best-of-20 and sample-mean endpoint FDE on every scored agent of the test split (the goals
  alone, no rollout; a straight line to these goals has exactly this FDE), and the best-of-20 FDE by
  crowding: the number of other agents within 10 collision radii (2 m; 75 px on SDD) at the last observed
  frame (:data:`CROWD_BINS`), where the neighbour code matters most.

Variants (:data:`VARIANTS`, each a set of ``GoalSamplerConfig`` fields over the shipped defaults):
``history`` (the endpoint from the agent's own history only), ``neighbours`` (the default: the history
code also reads the 8 nearest agents' last two observed positions), ``neighbours4`` and ``neighbours16``
(4 or 16 of them).
Every process uses one torch thread. Writes ``OUT/goal_ablation.json`` and ``OUT/goal_ablation.md``
(default OUT ``benchmarks/results``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.errors import DataError, cli_errors

VARIANTS = {"history": {"social_neighbours": 0}, "neighbours": {}, "neighbours4": {"social_neighbours": 4},
            "neighbours16": {"social_neighbours": 16}}
SPECS = {"eth": "eth_ucy:eth", "hotel": "eth_ucy:hotel", "univ": "eth_ucy:univ", "zara1": "eth_ucy:zara1",
         "zara2": "eth_ucy:zara2", "sdd": "sdd", "synthetic": "synthetic"}
ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")
CROWD_BINS = ((0, 0), (1, 2), (3, 5), (6, None))  # other agents within 10 collision radii, inclusive bounds


def crowding(windows) -> torch.Tensor:
    """int64 [N]: per scored agent, the other agents visible at the last observed frame within 10 collision
    radii (world units), vectorised over windows and agents."""
    from bnsp_pyro.data.batch import H_OBS

    p = windows.world[:, :, H_OBS - 1]  # [W, A, 2]
    near = (p[:, :, None] - p[:, None]).norm(dim=-1) < 10 * windows.scenes[0].collision_radius  # [W, A, A]
    near &= windows.rolled[:, None, :] & ~torch.eye(windows.num_agents, dtype=torch.bool)
    return near.sum(-1)[windows.scored]


def by_crowding(fde: torch.Tensor, crowd: torch.Tensor) -> list[dict]:
    """Best-of-20 endpoint FDE per :data:`CROWD_BINS` bin (``agents`` 0 and ``fde`` None for an empty bin)."""
    out = []
    for lo, hi in CROWD_BINS:
        sel = (crowd >= lo) & (crowd <= (hi if hi is not None else crowd.max()))
        out.append({"others": [lo, hi], "agents": int(sel.sum()), "fde20": float(fde[sel].mean()) if sel.any() else None})
    return out


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.goal_ablation", description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="eth,hotel,univ,zara1,zara2", help=f"comma list of {', '.join(SPECS)}")
    ap.add_argument("--variants", default="history,neighbours", help=f"comma list of {', '.join(VARIANTS)}")
    ap.add_argument("--steps", type=int, help="phase-0 SVI steps (default TrainConfig.phase0_steps)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1, help="trainings at once (one torch thread each)")
    ap.add_argument("--out", default="benchmarks/results", help="folder for goal_ablation.{json,md}")
    return ap.parse_args(argv)


def one(scene: str, variant: str, steps: int, seed: int) -> dict:
    """Train one variant on one scene's training split; score it on validation and test."""
    from bnsp_pyro.data import load_split
    from inference.config import TrainConfig
    from models.goal_sampler import GoalSamplerConfig, endpoint_fde, train_goal_sampler

    torch.set_num_threads(1)
    tc = TrainConfig()
    spec = SPECS[scene]
    train, val, test = (load_split(spec, s) for s in ("train", "val", "test"))
    cfg = dataclasses.replace(GoalSamplerConfig(), **VARIANTS[variant])
    t0 = time.time()
    sampler, st = train_goal_sampler(train, val, cfg, steps=steps, batch_size=tc.phase0_batch_size, lr=tc.lr_phase0,
                                     seed=seed, log=lambda *a: None, progress=False, eval_every=max(steps // 6, 1),
                                     checkpoint_every=max(steps // 6, 1))
    train_s = time.time() - t0
    m = endpoint_fde(sampler, test, 20, generator=torch.Generator().manual_seed(seed), per_agent=True)
    res = {"scene": scene, "variant": variant, "overrides": VARIANTS[variant], "steps": steps,
           "best_step": int(st["best_step"]), "train_s": train_s, "latent_scale": float(sampler.latent_scale),
           "reducer": sampler.reducer, "val_fde20": float(st["reducer_scores"][sampler.reducer]),
           "test_fde20": m["fde"], "test_fde_mean": m["fde_mean"], "test_agents": m["num_agents"],
           "by_crowding": by_crowding(m["fde_per_agent"], crowding(test)),
           "units": test.scenes[0].unit, "wall_s": time.time() - t0}
    print(f"[{scene} / {variant}] val {res['val_fde20']:.4f}, test {res['test_fde20']:.4f} "
          f"(mean {res['test_fde_mean']:.3f}) {res['units']}, {res['wall_s']:.0f} s", flush=True)
    return res


def markdown(rows: list[dict], meta: dict) -> str:
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    get = {(r["scene"], r["variant"]): r for r in rows}
    lines = ["# Goal-sampler variants, phase 0 alone (`python -m benchmarks.goal_ablation`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min, "
             f"{meta['steps']} steps, seed {meta['seed']}. Best-of-20 endpoint FDE (m for ETH/UCY, px for SDD): "
             "validation = phase 0's fixed subset (selection may use it), test = every scored agent of the "
             "leave-one-out test split. Variants: " + "; ".join(f"`{v}` = {VARIANTS[v] or 'the shipped defaults'}"
                                                               for v in variants) + ".", "",
             "| scene | " + " | ".join(f"{v}: val / test" for v in variants) + " |",
             "|---|" + "---|" * len(variants)]
    for s in scenes:
        lines.append(f"| {s} | " + " | ".join(
            f"{get[s, v]['val_fde20']:.4f} / {get[s, v]['test_fde20']:.4f}" if (s, v) in get else "" for v in variants)
            + " |")
    eu = [s for s in ETH_UCY if s in scenes]
    if len(eu) == len(ETH_UCY):
        lines.append("| ETH/UCY average | " + " | ".join(
            f"{np.mean([get[s, v]['val_fde20'] for s in eu]):.4f} / {np.mean([get[s, v]['test_fde20'] for s in eu]):.4f}"
            for v in variants) + " |")
    bins = [f"{lo}" if lo == hi else (f"{lo}-{hi}" if hi is not None else f"{lo}+") for lo, hi in CROWD_BINS]
    lines += ["", "Test best-of-20 endpoint FDE by crowding (other agents within 10 collision radii at the last "
              "observed frame; agents in brackets):", "",
              "| scene | variant | " + " | ".join(f"{b} others" for b in bins) + " |", "|---|---|" + "---|" * len(bins)]
    for s in scenes:
        for v in variants:
            if (s, v) in get:
                lines.append(f"| {s} | {v} | " + " | ".join(
                    "" if c["fde20"] is None else f"{c['fde20']:.4f} ({c['agents']})" for c in get[s, v]["by_crowding"])
                    + " |")
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> list[dict]:
    from benchmarks.provenance import git_commit
    from inference.config import TrainConfig

    args = parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    for s in scenes:
        if s not in SPECS:
            raise DataError(f"--scenes: unknown scene {s!r} (choose from {', '.join(SPECS)})")
    for v in variants:
        if v not in VARIANTS:
            raise DataError(f"--variants: unknown variant {v!r} (choose from {', '.join(VARIANTS)})")
    steps = TrainConfig().phase0_steps if args.steps is None else args.steps
    if steps < 1:
        raise DataError("--steps must be >= 1")
    jobs = [(s, v) for s in scenes for v in variants]
    t0 = time.time()
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.jobs) as ex:
            rows = list(ex.map(one, *zip(*jobs), [steps] * len(jobs), [args.seed] * len(jobs)))
    else:
        rows = [one(s, v, steps, args.seed) for s, v in jobs]
    meta = {"commit": git_commit(), "steps": steps, "seed": args.seed, "wall_time_s": time.time() - t0,
            "command": "python -m benchmarks.goal_ablation " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}, "
                       f"torch {torch.__version__}, {args.jobs} job(s) of 1 thread"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "goal_ablation.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    (out / "goal_ablation.md").write_text(markdown(rows, meta))
    print(f"wrote {out / 'goal_ablation.json'}, {out / 'goal_ablation.md'}")
    return rows


if __name__ == "__main__":
    main()
