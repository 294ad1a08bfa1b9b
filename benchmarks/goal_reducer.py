"""k-means against k-medians for reducing the goal sampler's candidates to K goals, on trained runs.

``python -m benchmarks.goal_reducer --runs DIR [--scenes eth,hotel,univ,zara1,zara2,sdd] [--out DIR] [--jobs N]``

The goal sampler draws ``num_candidates`` endpoints per agent and reduces them to K = 20 goals. k-means
minimises the summed squared distance from the candidates to their nearest goal; best-of-K FDE averages
the plain distance, which k-medians minimises (``models.goal_sampler.kmeans(..., median_iters)``). This
benchmark measures the difference on finished runs of ``benchmarks.accuracy`` (``DIR/<scene>``), with
their trained weights unchanged (the reducer is a test-time step):

1. **Selection, validation only**: best-of-20 endpoint FDE of each reducer on phase 0's fixed validation
   subset (``models.goal_sampler.validation_subset``: about 2000 scored agents of the validation split),
   at the run's ``num_candidates``. The smaller one is the reducer that ``inference.svi`` now selects.
2. **Test, both reducers**: the goals of every rolled-out agent are drawn once per reducer (same seed);
   BNSP (phase 1+2, predicted neighbours) and the straight lines to the same goals are scored on every
   scored agent of the test split, none filtered: best-of-20 ADE/FDE, the goals' own best-of-20 FDE and
   the collision rate (sample ``k`` of every agent together).

Writes ``OUT/goal_reducer.json`` and ``OUT/goal_reducer.md`` (default OUT ``benchmarks/results/goal_reducer``).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors
from benchmarks.goal_line_gap import _collisions, _per_agent
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.runtime import machine

REDUCERS = ("kmeans", "kmedians")


def _best_of_k(windows, pred_world) -> tuple[float, float]:
    """Best-of-K ADE, FDE averaged over the scored agents."""
    ade, fde, _ = _per_agent(windows, pred_world)
    return float(ade.mean()), float(fde.mean())


def scoring_setup(cfg):
    """(test windows, obstacle grid, collision radius, K) of a run's config: what every trained-run benchmark scores on."""
    test = load_split(cfg.data, "test")
    return test, grid_for_scenes(test.scenes, cfg.model.physics), float(test.scenes[0].collision_radius), cfg.test_samples


def scene_result(run: Path, log=print) -> dict:
    from inference.forecast import draw_goals, forecast, straight_lines_to_goals
    from inference.goals import load_goal_sampler, model_goals
    from inference.predict import load_run
    from models.goal_sampler import endpoint_fde, validation_subset

    t0 = time.time()
    cfg, model = load_run(run)
    sampler = load_goal_sampler(run, cfg.goal)
    N = cfg.goal.num_candidates
    val = validation_subset(load_split(cfg.data, "val"), 2000, cfg.seed)
    sel = {r: endpoint_fde(sampler, val, 20, num_candidates=N, reducer=r,
                           generator=torch.Generator().manual_seed(cfg.seed))["fde"] for r in REDUCERS}
    chosen = min(sel, key=sel.get)
    log(f"[{run.name}] validation ({val.num_scored} scored agents) best-of-20 endpoint FDE: "
        + ", ".join(f"{r} {v:.4f}" for r, v in sel.items()) + f" -> {chosen}")
    test, grid, radius, K = scoring_setup(cfg)
    rows = {}
    for r in REDUCERS:
        t = time.time()
        sampler.use_kmedians.fill_(r == "kmedians")
        goals = draw_goals(test, model_goals(sampler, seed=cfg.seed), K, chunk=cfg.eval_chunk)  # [K, W, A, 2] px
        t_goals = time.time() - t
        line = straight_lines_to_goals(test, goals, K)
        gfde = _best_of_k(test, line)  # the lines end at the goals: their FDE is the goals' own
        torch.manual_seed(cfg.seed)
        pred = forecast(model, test, grid, K, residual=True, goals=goals, chunk=cfg.eval_chunk)
        b_ade, b_fde = _best_of_k(test, pred)
        rows[r] = {"bnsp_ade": b_ade, "bnsp_fde": b_fde, "line_ade": gfde[0], "goal_fde": gfde[1],
                   "bnsp_collision": _collisions(test, pred, radius), "line_collision": _collisions(test, line, radius),
                   "goal_sampling_s": t_goals, "wall_s": time.time() - t}
        log(f"[{run.name}] test {r}: BNSP {b_ade:.4f}/{b_fde:.4f}, line {gfde[0]:.4f}/{gfde[1]:.4f}, "
            f"collisions {100 * rows[r]['bnsp_collision']:.2f}%, goals {t_goals:.0f} s, {rows[r]['wall_s']:.0f} s")
    from benchmarks.provenance import repo_relative

    return {"run": repo_relative(run), "data": cfg.data, "units": test.scenes[0].unit, "num_candidates": N, "K": K,
            "num_scored": int(test.num_scored), "val_agents": int(val.num_scored), "val_endpoint_fde": sel,
            "selected": chosen, "test": rows, "wall_time_s": time.time() - t0}


def markdown(results: dict, meta: dict) -> str:
    lines = ["# Goal reducer: k-means against k-medians (`python -m benchmarks.goal_reducer`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min. Runs: `{meta['runs']}` "
             "(trained weights unchanged; the reducer is a test-time step). Best-of-20, every scored test agent; "
             "m for ETH/UCY, px for SDD. Selection uses validation data only.", "",
             "| scene | val endpoint FDE k-means / k-medians | selected | test BNSP ADE/FDE k-means | "
             "k-medians | goal line ADE k-means / k-medians | collisions k-means / k-medians |",
             "|---|---|---|---|---|---|---|"]
    for s, r in results.items():
        a, b = r["test"]["kmeans"], r["test"]["kmedians"]
        lines.append(f"| {s} | {r['val_endpoint_fde']['kmeans']:.4f} / {r['val_endpoint_fde']['kmedians']:.4f} | "
                     f"{r['selected']} | {a['bnsp_ade']:.4f}/{a['bnsp_fde']:.4f} | {b['bnsp_ade']:.4f}/{b['bnsp_fde']:.4f} | "
                     f"{a['line_ade']:.4f} / {b['line_ade']:.4f} | "
                     f"{100 * a['bnsp_collision']:.2f}% / {100 * b['bnsp_collision']:.2f}% |")
    eu = [s for s in ("eth", "hotel", "univ", "zara1", "zara2") if s in results]
    if len(eu) == 5:
        for key, name in (("kmeans", "k-means"), ("kmedians", "k-medians"), ("selected", "selected on validation")):
            pick = [results[s]["test"][results[s]["selected"] if key == "selected" else key] for s in eu]
            lines.append(f"\nETH/UCY average, {name}: BNSP {np.mean([p['bnsp_ade'] for p in pick]):.4f}/"
                         f"{np.mean([p['bnsp_fde'] for p in pick]):.4f}")
    return "\n".join(lines) + "\n"


def run_parser(name: str, doc: str, scenes: str) -> argparse.ArgumentParser:
    """The options the trained-run benchmarks share: ``--runs --scenes --out --threads --jobs``."""
    ap = argparse.ArgumentParser(prog=f"python -m benchmarks.{name}", description=doc.split("\n")[0])
    ap.add_argument("--runs", required=True, help="folder of finished benchmarks.accuracy runs (DIR/<scene>)")
    ap.add_argument("--scenes", default=scenes)
    ap.add_argument("--out", default=f"benchmarks/results/{name}", help=f"folder for {name}.{{json,md}}")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per scene process")
    ap.add_argument("--jobs", type=int, default=1, help="scenes evaluated in parallel processes")
    return ap


def parse_args(argv=None):
    ap = run_parser("goal_reducer", __doc__, "eth,hotel,univ,zara1,zara2,sdd")
    return ap.parse_args(argv)


def run_scenes(name: str, scene_result, runs: Path, scenes: list[str], args, argv, markdown, *extra) -> dict:
    """The shared body of the trained-run benchmarks (``goal_reducer``, ``goal_candidates``): check that every
    run exists, call ``scene_result(runs / scene, *extra)`` per scene (``--jobs`` processes of ``--threads``
    threads each), then write ``OUT/<name>.json`` (meta + scenes) and ``OUT/<name>.md`` (``markdown``)."""
    from benchmarks.provenance import git_commit, repo_relative

    torch.set_num_threads(args.threads)
    for s in scenes:
        if not (runs / s / "goal_sampler.pt").exists():
            raise DataError(f"{runs / s}: no finished run with a goal sampler (run python -m benchmarks.accuracy)")
    t0 = time.time()
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(args.jobs, initializer=torch.set_num_threads, initargs=(args.threads,)) as ex:
            futures = {s: ex.submit(scene_result, runs / s, *extra) for s in scenes}
            results = {s: f.result() for s, f in futures.items()}
    else:
        results = {s: scene_result(runs / s, *extra) for s in scenes}
    meta = {"commit": git_commit(), "runs": repo_relative(runs), "scenes": scenes, "wall_time_s": time.time() - t0,
            "command": f"python -m benchmarks.{name} " + " ".join(argv if argv is not None else sys.argv[1:]),
            "machine": f"{machine()}, {args.threads} thread(s)"}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.json").write_text(json.dumps({"meta": meta, "scenes": results}, indent=1))
    (out / f"{name}.md").write_text(markdown(results, meta))
    print(f"wrote {out / (name + '.json')}, {out / (name + '.md')}")
    return results


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    return run_scenes("goal_reducer", scene_result, Path(args.runs), scenes, args, argv, markdown)


if __name__ == "__main__":
    main()
