"""Goal-sampler variants trained as phase 0 alone: validation and leave-one-out test endpoint error.

``python -m benchmarks.goal_ablation [--scenes eth,hotel,univ,zara1,zara2] [--variants history,neighbours]
[--steps N] [--seeds 0,1,2] [--draws R] [--jobs N] [--out DIR]``

For each scene and variant this trains only the goal sampler (``models.goal_sampler.train_goal_sampler``,
phase 0 of ``python -m inference.svi``, with ``inference.config.TrainConfig``'s phase-0 settings and the
same evaluation schedule), then scores it:

* **validation** (what selection may use): best-of-20 endpoint FDE of the chosen latent scale and reducer
  at the test-time number of candidates, on phase 0's fixed validation subset (about 2000 scored agents);
* **test**: best-of-20 and sample-mean endpoint FDE on every scored agent of the test split (the goals
  alone, no rollout; a straight line to these goals has exactly this FDE), and the best-of-20 FDE by
  crowding: the number of other agents within 10 collision radii (2 m; 75 px on SDD) at the last observed
  frame (:data:`CROWD_BINS`), where the neighbour code matters most.

How far the numbers move by chance (``--seeds``, ``--draws``):

* **training seed**: each variant is trained once per seed of ``--seeds``; the markdown gives each seed's
  scores and their mean and standard deviation, also for the ETH/UCY average. Phase 0's validation subset
  depends on the seed, so every row is also scored on one **common** validation subset (seed 0's, candidates
  drawn with generator seed 0): ``val_common_fde20``, comparable across seeds;
* **candidate draw**: with ``--draws R`` the test score is repeated with R generator seeds (the same trained
  sampler, new candidates and k-means++ starts): ``test_fde20_draws``; the markdown gives their spread;
* **seed ensemble**: with two or more seeds, the trained samplers of a (scene, variant) are also pooled,
  each drawing the test-time ``num_candidates`` (S times the candidates, S times the cost), reduced to 20 together
  (:func:`pooled_endpoint_fde`, a deep ensemble: a uniform mixture of the S CVAEs), scored on the common
  validation subset and the test split.

Variants (:data:`VARIANTS`, each a set of ``GoalSamplerConfig`` fields over the shipped defaults):
``history`` (the endpoint from the agent's own history only), ``neighbours`` (the default: the history
code also reads the 8 nearest agents' last two observed positions), ``neighbours4`` and ``neighbours16``
(4 or 16 of them), ``wide`` (the default with every hidden layer 256 wide and a 128-dim history code),
``noscale`` (no scale augmentation, ``scale_augment`` 0, the default before it), ``scale2`` and ``scale14`` (scale
factors from 0.5 to 2 and from 0.71 to 1.41, the default; ``benchmarks/results/goal_ablation/``).
Every process uses one torch thread. Writes ``OUT/goal_ablation.json`` and ``OUT/goal_ablation.md``
(default OUT ``benchmarks/results/goal_ablation``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.runtime import machine

VARIANTS = {"history": {"social_neighbours": 0}, "neighbours": {}, "neighbours4": {"social_neighbours": 4},
            "neighbours16": {"social_neighbours": 16},
            "noscale": {"scale_augment": 0.0}, "scale2": {"scale_augment": 0.6931}, "scale14": {"scale_augment": 0.3466},
            "wide": {"hist_hidden": (256, 256), "enc_hidden": (256, 256), "dec_hidden": (256, 256), "feat_dim": 128}}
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
    ap.add_argument("--seeds", default="0", help="comma list of training seeds (default %(default)s); two or "
                    "more also score their pooled ensemble")
    ap.add_argument("--draws", type=int, default=1, help="test candidate draws per trained sampler (default 1)")
    ap.add_argument("--jobs", type=int, default=1, help="trainings at once (one torch thread each)")
    ap.add_argument("--out", default="benchmarks/results/goal_ablation", help="folder for goal_ablation.{json,md}")
    return ap.parse_args(argv)


def _splits(scene: str):
    from bnsp_pyro.data import load_split
    from models.goal_sampler import validation_subset

    spec = SPECS[scene]
    train, val, test = (load_split(spec, s) for s in ("train", "val", "test"))
    return train, val, validation_subset(val, 2000, 0), test


def one(scene: str, variant: str, steps: int, seed: int, draws: int = 1) -> dict:
    """Train one variant on one scene's training split with one seed; score it on validation and test.
    The row's ``_state`` (the trained sampler's state dict) is for :func:`ensemble` and not written out."""
    from inference.config import TrainConfig
    from models.goal_sampler import GoalSamplerConfig, endpoint_fde, train_goal_sampler

    torch.set_num_threads(1)
    tc = TrainConfig()
    train, val, val_common, test = _splits(scene)
    cfg = dataclasses.replace(GoalSamplerConfig(), **VARIANTS[variant])
    t0 = time.time()
    sampler, st = train_goal_sampler(train, val, cfg, steps=steps, batch_size=tc.phase0_batch_size, lr=tc.lr_phase0,
                                     seed=seed, log=lambda *a: None, progress=False, eval_every=max(steps // 6, 1),
                                     checkpoint_every=max(steps // 6, 1))
    train_s = time.time() - t0
    m = endpoint_fde(sampler, test, 20, generator=torch.Generator().manual_seed(seed), per_agent=True)
    extra = [endpoint_fde(sampler, test, 20, generator=torch.Generator().manual_seed(seed + 1000 * r))["fde"]
             for r in range(1, draws)]
    common = endpoint_fde(sampler, val_common, 20, generator=torch.Generator().manual_seed(0))["fde"]
    res = {"scene": scene, "variant": variant, "overrides": VARIANTS[variant], "steps": steps, "seed": seed,
           "best_step": int(st["best_step"]), "train_s": train_s, "latent_scale": float(sampler.latent_scale),
           "reducer": sampler.reducer, "val_fde20": float(st["reducer_scores"][sampler.reducer]),
           "val_common_fde20": common, "test_fde20": m["fde"], "test_fde20_draws": [m["fde"], *extra],
           "test_fde_mean": m["fde_mean"], "test_agents": m["num_agents"],
           "by_crowding": by_crowding(m["fde_per_agent"], crowding(test)),
           "units": test.scenes[0].unit, "wall_s": time.time() - t0, "_state": sampler.state_dict()}
    print(f"[{scene} / {variant} / seed {seed}] val {res['val_fde20']:.4f} (common subset {common:.4f}), "
          f"test {res['test_fde20']:.4f} (mean {res['test_fde_mean']:.3f}) {res['units']}, {res['wall_s']:.0f} s",
          flush=True)
    return res


def pooled_endpoint_fde(samplers: list, windows, num_samples: int = 20, num_candidates: int | None = None,
                        generator: torch.Generator | None = None, reducer: str = "kmedians") -> dict:
    """Best-of-K endpoint error of a seed ensemble (world units): the first sampler with the others as its
    :attr:`~models.goal_sampler.GoalSampler.pool` (each member draws ``num_candidates`` at its own latent
    scale, reduced to K together with ``reducer``), scored by ``models.goal_sampler.endpoint_fde``."""
    from models.goal_sampler import endpoint_fde

    head, kept = samplers[0], samplers[0].pool
    head.pool = list(samplers[1:])
    try:
        return endpoint_fde(head, windows, num_samples, num_candidates=num_candidates, generator=generator,
                            reducer=reducer)
    finally:
        head.pool = kept


def ensemble(scene: str, variant: str, rows: list[dict]) -> dict:
    """The seed ensemble of one (scene, variant): the rows' trained samplers pooled
    (:func:`pooled_endpoint_fde`, the reducer most of them chose), on the common validation subset and the test."""
    from models.goal_sampler import GoalSampler, GoalSamplerConfig

    torch.set_num_threads(1)
    _, _, val_common, test = _splits(scene)
    cfg = dataclasses.replace(GoalSamplerConfig(), **VARIANTS[variant])
    samplers = []
    for r in rows:
        m = GoalSampler(cfg)
        m.load_state_dict(r["_state"])
        m.train_only()
        samplers.append(m)
    reducer = "kmedians" if 2 * sum(r["reducer"] == "kmedians" for r in rows) > len(rows) else "kmeans"
    t0 = time.time()
    val = pooled_endpoint_fde(samplers, val_common, generator=torch.Generator().manual_seed(0), reducer=reducer)
    te = pooled_endpoint_fde(samplers, test, generator=torch.Generator().manual_seed(0), reducer=reducer)
    res = {"scene": scene, "variant": variant, "seeds": [r["seed"] for r in rows], "reducer": reducer,
           "val_common_fde20": val["fde"], "test_fde20": te["fde"], "test_fde_mean": te["fde_mean"],
           "test_agents": te["num_agents"], "units": test.scenes[0].unit, "wall_s": time.time() - t0}
    print(f"[{scene} / {variant} / ensemble of seeds {res['seeds']}] val (common subset) {val['fde']:.4f}, "
          f"test {te['fde']:.4f}", flush=True)
    return res


def _mean_sd(x) -> str:
    x = np.asarray(x, dtype=float)
    return f"{x.mean():.4f} ± {x.std(ddof=1):.4f}" if len(x) > 1 else f"{x.mean():.4f}"


def markdown(rows: list[dict], meta: dict, ensembles: list[dict] | None = None) -> str:
    seeds = list(dict.fromkeys(r.get("seed", meta.get("seed", 0)) for r in rows))
    first = [r for r in rows if r.get("seed", seeds[0]) == seeds[0]]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    get = {(r["scene"], r["variant"]): r for r in first}
    lines = ["# Goal-sampler variants, phase 0 alone (`python -m benchmarks.goal_ablation`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min, "
             f"{meta['steps']} steps, seed {seeds[0]}" + (f" (of seeds {', '.join(map(str, seeds))})" if len(seeds) > 1 else "")
             + ". Best-of-20 endpoint FDE (m for ETH/UCY, px for SDD): "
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
    lines += _chance_lines(rows, seeds, scenes, variants, ensembles or [])
    return "\n".join(lines) + "\n"


def _chance_lines(rows, seeds, scenes, variants, ensembles) -> list[str]:
    """The markdown section on training seeds, candidate draws and the seed ensemble (empty for one seed and draw)."""
    draws = max(len(r.get("test_fde20_draws", [0])) for r in rows)
    if len(seeds) < 2 and draws < 2:
        return []
    by = {(r["scene"], r["variant"], r["seed"]): r for r in rows}
    ens = {(e["scene"], e["variant"]): e for e in ensembles}
    out = ["", f"How far chance moves these numbers: training seeds {', '.join(map(str, seeds))}; "
           f"{draws} candidate draw(s) of the test goals per trained sampler. Validation here is one common "
           "subset (seed 0's, generator seed 0) for every seed and the ensemble. Mean ± standard deviation over seeds; "
           "draw sd = the standard deviation of the test score over the draws, averaged over seeds. Ensemble: the "
           "seeds' samplers pooled (`pooled_endpoint_fde`, each drawing the test-time number of candidates).", "",
           "| scene | variant | test by seed | test mean ± sd | val (common) by seed | val mean ± sd | draw sd | "
           "ensemble val / test |", "|---|---|---|---|---|---|---|---|"]
    for v in variants:
        for sc in scenes + (["ETH/UCY average"] if all(x in scenes for x in ETH_UCY) else []):
            members = ETH_UCY if sc == "ETH/UCY average" else (sc,)
            got = [[by.get((m, v, sd)) for m in members] for sd in seeds]
            if any(r is None for g in got for r in g):
                continue
            test = [np.mean([r["test_fde20"] for r in g]) for g in got]
            val = [np.mean([r["val_common_fde20"] for r in g]) for g in got]
            dsd = [np.std(r["test_fde20_draws"], ddof=1) for g in got for r in g if len(r["test_fde20_draws"]) > 1]
            es = [ens.get((m, v)) for m in members]
            e = (f"{np.mean([x['val_common_fde20'] for x in es]):.4f} / {np.mean([x['test_fde20'] for x in es]):.4f}"
                 if all(x is not None for x in es) else "")
            out.append(f"| {sc} | {v} | " + " / ".join(f"{x:.4f}" for x in test) + f" | {_mean_sd(test)} | "
                       + " / ".join(f"{x:.4f}" for x in val) + f" | {_mean_sd(val)} | "
                       + (f"{np.mean(dsd):.4f}" if dsd else "") + f" | {e} |")
    return out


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
    try:
        seeds = list(dict.fromkeys(int(x) for x in args.seeds.split(",") if x.strip()))
    except ValueError:
        raise DataError(f"--seeds {args.seeds!r}: expected a comma list of integers") from None
    if not seeds:
        raise DataError("--seeds: give at least one seed")
    if args.draws < 1:
        raise DataError("--draws must be >= 1")
    jobs = [(s, v, sd) for s in scenes for v in variants for sd in seeds]
    groups = [(s, v) for s in scenes for v in variants] if len(seeds) > 1 else []
    t0 = time.time()
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.jobs) as ex:
            sc, vs, sds = zip(*jobs)
            rows = list(ex.map(one, sc, vs, [steps] * len(jobs), sds, [args.draws] * len(jobs)))
            member_rows = [[r for r in rows if (r["scene"], r["variant"]) == g] for g in groups]
            ensembles = list(ex.map(ensemble, *zip(*groups), member_rows)) if groups else []
    else:
        rows = [one(s, v, steps, sd, args.draws) for s, v, sd in jobs]
        ensembles = [ensemble(s, v, [r for r in rows if (r["scene"], r["variant"]) == (s, v)]) for s, v in groups]
    for r in rows:
        r.pop("_state")
    meta = {"commit": git_commit(), "steps": steps, "seeds": seeds, "draws": args.draws, "wall_time_s": time.time() - t0,
            "command": "python -m benchmarks.goal_ablation " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{machine()}, {args.jobs} job(s) of 1 thread"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "goal_ablation.json").write_text(json.dumps({"meta": meta, "rows": rows, "ensembles": ensembles}, indent=1))
    (out / "goal_ablation.md").write_text(markdown(rows, meta, ensembles))
    print(f"wrote {out / 'goal_ablation.json'}, {out / 'goal_ablation.md'}")
    return rows


if __name__ == "__main__":
    main()
