"""A forecast-time gain on the goal attraction, measured on trained runs with sampled goals.

``python -m benchmarks.goal_gain --runs DIR [--scenes eth,hotel,univ,zara1,zara2,sdd] [--gains 1,1.25,1.5,2]
[--velocity-steps 1,2,4] [--splits val,test] [--val-windows 192] [--out DIR] [--jobs N]``

Phase 1 learns ``q(k_goal)`` with every agent's *true* endpoint as its goal (and selects its checkpoint on
validation ADE given the true endpoints). At test time the goals are the goal sampler's K guesses, so the
relaxation towards a goal that phase 1 found best need not be the best one for best-of-K forecasts. The
model's buffer ``goal_gain`` = c scales the guide's ``q(k_goal_t)`` to ``Normal(c mu, c sigma)``, i.e. every
``k_goal`` draw by c (``models.bnsp``). Runs trained before 99ac50f have c = 1; since then ``inference.svi``
chooses c on validation after phase 2 (``TrainConfig.goal_gains``, the same measurement as step 1 below, on
the same subset) and keeps it in the checkpoint. The gains here are absolute values of c, whatever the run
chose; the initial-velocity window n is the run's own (``TrainConfig.velocity_steps``, chosen with c). Per finished run of ``benchmarks.accuracy`` (``DIR/<scene>``, weights unchanged):

1. **Validation only**: best-of-20 ADE/FDE of BNSP (phase 1+2, predicted neighbours, model goals drawn by the
   run's sampler with its seed) at each gain, on a seeded subset of ``--val-windows`` validation windows.
   The smallest ADE is the gain that validation would choose.
2. **Test**: the same at each gain on every scored test agent, none filtered, with the run's own test goals
   (``test_goals.npz``), and the straight lines to those goals (``inference.baselines --model goal-line``).

The rollout noise is seeded the same at every gain (``torch.manual_seed(seed)`` before each forecast).

``--velocity-steps 1,2,4`` scores every pair of a gain and an initial-velocity window n instead (the goal-gain
step's own grid, :func:`inference.forecast.goal_gain_scores`), and ``--splits val`` leaves the test split out: with
the run's seed and subset these are the very rows ``inference.svi`` computes, so gains the run never tried can be
scored without retraining. Each scene then also says (a) how many of its pairs the run itself scored
(``metrics.json["goal_gain"]["val"]``) and whether those rows come out **equal** (the check that this is the same
measurement), and (b) where the run forecasts with the history rule (``TrainConfig.velocity_rule``), n from the
test split's observed histories (:func:`inference.forecast.history_velocity_window`; no future read) and the gain
validation picks at that n among the run's rows and these together: the choice a run configured with the union of
both grids would make. (b) is given only when every shared row is equal.
Writes ``OUT/goal_gain.json`` and ``OUT/goal_gain.md`` (default OUT ``benchmarks/results/goal_gain``).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from benchmarks.goal_reducer import _best_of_k, run_parser, run_scenes
from bnsp_pyro.data import load_split
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.obstacles import grid_for_scenes

ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")


def pair_label(c: float, n: int) -> str:
    """The key of a (gain, window) row: ``"c=1.5,n=2"``."""
    return f"c={float(c):g},n={int(n)}"


def _gain_rows(model, windows, grid, goals, gains, K, seed, chunk, steps=None) -> dict:
    """Rows keyed by the gain (``"1.5"``, at the model's own n) or, with ``steps``, by :func:`pair_label`."""
    from inference.forecast import goal_gain_scores

    rows = goal_gain_scores(model, windows, grid, goals, gains, K, seed, chunk=chunk, velocity_steps=steps)
    if steps is None:
        return {f"{r['gain']:g}": {"ade": r["ade"], "fde": r["fde"]} for r in rows}
    return {pair_label(r["gain"], r["velocity_steps"]): {"gain": r["gain"], "velocity_steps": r["velocity_steps"],
                                                         "ade": r["ade"], "fde": r["fde"]} for r in rows}


def against_run(mine: dict, recorded: list[dict] | None, val_windows: int, run_windows: int,
                rule_n: int | None) -> dict:
    """Compare the validation pair rows ``mine`` ({label: row}) with the run's own goal-gain rows ``recorded``
    (``metrics.json["goal_gain"]["val"]``, scored on ``run_windows`` windows) and, at the history rule's window
    ``rule_n``, the gain validation picks among both grids together (only when every shared row is equal: then
    they are one measurement; earlier rows win ties, the run's first, as in ``inference.forecast.gain_at_window``)."""
    from inference.forecast import gain_at_window

    theirs = {pair_label(r["gain"], r.get("velocity_steps", 1)): r for r in (recorded or [])}
    shared = [k for k in mine if k in theirs] if val_windows == run_windows else []
    equal = [k for k in shared if (mine[k]["ade"], mine[k]["fde"]) == (theirs[k]["ade"], theirs[k]["fde"])]
    out = {"shared_rows": len(shared), "equal_rows": len(equal), "rule_velocity_steps": rule_n}
    if rule_n is not None and shared and len(equal) == len(shared):
        union = list(theirs.values()) + [r for k, r in mine.items() if k not in theirs]
        out["run_gain_at_rule"] = gain_at_window(list(theirs.values()), rule_n)
        out["union_gain_at_rule"] = gain_at_window(union, rule_n)
    return out


def scene_result(run: Path, gains: tuple[float, ...], val_windows: int, splits: tuple[str, ...] = ("val", "test"),
                 steps: tuple[int, ...] | None = None, log=print) -> dict:
    from benchmarks.provenance import repo_relative
    from inference.forecast import history_velocity_window, seeded_windows, straight_lines_to_goals
    from inference.goals import draw_run_goals
    from inference.predict import load_run

    t0 = time.time()
    cfg, model = load_run(run)
    K = cfg.test_samples
    val = seeded_windows(load_split(cfg.data, "val"), val_windows, cfg.seed)  # inference.svi's goal-gain subset
    test = load_split(cfg.data, "test")
    out = {}
    for split, win in (("val", val), ("test", test)):
        if split not in splits:
            continue
        t = time.time()
        grid = grid_for_scenes(win.scenes, cfg.model.physics)
        goals, goals_from = draw_run_goals(run, win, cfg, K, "cpu")
        rows = _gain_rows(model, win, grid, goals, gains, K, cfg.seed, cfg.eval_chunk, steps)
        line = _best_of_k(win, straight_lines_to_goals(win, goals, K))
        out[split] = {"gains": rows, "goal_line": {"ade": line[0], "fde": line[1]}, "num_scored": int(win.num_scored),
                      "goals_from": goals_from, "wall_s": time.time() - t}
        log(f"[{run.name}] {split} ({win.num_scored} scored agents, {time.time() - t:.0f} s): "
            + " | ".join(f"{'' if steps else 'c='}{c}: {r['ade']:.4f}/{r['fde']:.4f}" for c, r in rows.items())
            + f" | goal line {line[0]:.4f}/{line[1]:.4f}", flush=True)
    res = {"run": repo_relative(run), "data": cfg.data, "units": test.scenes[0].unit, "K": K,
           "val_windows": int(len(val)), **out, "wall_time_s": time.time() - t0}
    if "val" in out:
        res["selected"] = min(out["val"]["gains"], key=lambda c: out["val"]["gains"][c]["ade"])
        if steps:
            metrics = run / "metrics.json"
            recorded = json.loads(metrics.read_text()).get("goal_gain") if metrics.exists() else None
            rule_n = (history_velocity_window(test, tuple(cfg.velocity_steps))[0]
                      if cfg.velocity_rule == "history" and len(cfg.velocity_steps) > 1 else None)
            res["against_run"] = against_run(out["val"]["gains"], (recorded or {}).get("val"), int(len(val)),
                                             int((recorded or {}).get("val_windows", -1)), rule_n)
            log(f"[{run.name}] against the run's own rows: {res['against_run']}", flush=True)
    return res


def markdown(results: dict, meta: dict) -> str:
    first = next(iter(results.values()))
    splits = [sp for sp in ("val", "test") if sp in first]
    rows0 = first[splits[0]]["gains"]
    pairs = any("velocity_steps" in r for r in rows0.values())
    lines = ["# Goal-attraction gain at forecast time (`python -m benchmarks.goal_gain`)", "",
             f"`{meta['command']}` at commit {meta['commit']}, {meta['machine']}, {meta['wall_time_s'] / 60:.1f} min. "
             f"Runs: `{meta['runs']}` (trained weights unchanged; c scales every k_goal draw). Best-of-20 ADE/FDE, "
             "model goals, predicted neighbours; test: every scored agent; m for ETH/UCY, px for SDD. "
             "The selection uses validation data only.", ""]
    if pairs:
        return "\n".join(lines + _pair_tables(results, splits)) + "\n"
    gains = list(rows0)
    lines += ["| scene | split | " + " | ".join(f"c = {c}" for c in gains) + " | goal line | selected on val |",
              "|---|---|" + "---|" * len(gains) + "---|---|"]
    for s, r in results.items():
        for split in splits:
            cells = [f"{r[split]['gains'][c]['ade']:.4f}/{r[split]['gains'][c]['fde']:.4f}" for c in gains]
            gl = r[split]["goal_line"]
            lines.append(f"| {s} | {split} ({r[split]['num_scored']}) | " + " | ".join(cells)
                         + f" | {gl['ade']:.4f}/{gl['fde']:.4f} | {r.get('selected', '') if split == 'val' else ''} |")
    eu = [s for s in ETH_UCY if s in results]
    if len(eu) == len(ETH_UCY) and "test" in splits:
        def avg(pick):
            return "/".join(f"{np.mean([p[k] for p in pick]):.4f}" for k in ("ade", "fde"))
        lines.append("")
        for c in gains:
            lines.append(f"- ETH/UCY test average at c = {c}: {avg([results[s]['test']['gains'][c] for s in eu])}")
        if "val" in splits:
            lines.append("- ETH/UCY test average, c selected per experiment on validation: "
                         + avg([results[s]["test"]["gains"][results[s]["selected"]] for s in eu]))
        lines.append(f"- goal line: {avg([results[s]['test']['goal_line'] for s in eu])}")
    return "\n".join(lines) + "\n"


def _pair_tables(results: dict, splits: list[str]) -> list[str]:
    """``--velocity-steps``: one line per scene, split and window n, a column per gain; then each scene against
    the run's own goal-gain rows (:func:`against_run`)."""
    lines = []
    first = next(iter(results.values()))[splits[0]]["gains"].values()
    gains = list(dict.fromkeys(r["gain"] for r in first))
    lines += ["| scene | split | n | " + " | ".join(f"c = {c:g}" for c in gains) + " | goal line |",
              "|---|---|---|" + "---|" * len(gains) + "---|"]
    for s, r in results.items():
        for split in splits:
            rows = r[split]["gains"].values()
            for n in dict.fromkeys(x["velocity_steps"] for x in rows):
                at = {x["gain"]: x for x in rows if x["velocity_steps"] == n}
                cells = [f"{at[c]['ade']:.4f}/{at[c]['fde']:.4f}" if c in at else "" for c in gains]
                gl = r[split]["goal_line"]
                lines.append(f"| {s} | {split} ({r[split]['num_scored']}) | {n} | " + " | ".join(cells)
                             + f" | {gl['ade']:.4f}/{gl['fde']:.4f} |")
    told = [(s, r["against_run"]) for s, r in results.items() if "against_run" in r]
    if told:
        lines += ["", "Against each run's own goal-gain rows (`metrics.json[\"goal_gain\"][\"val\"]`, the same subset "
                      "and seeds): the rows both scored, and whether they are equal; then, where the run forecasts with "
                      "the history rule, n from the test histories and the gain validation picks at that n among the "
                      "run's rows alone and among the run's rows and these together (only when every shared row is "
                      "equal).", "",
                  "| scene | shared rows | equal | rule's n | c from the run's grid | c from both grids |",
                  "|---|---|---|---|---|---|"]
        for s, a in told:
            def c(k):
                return f"{a[k]:g}" if k in a else "-"
            n = a["rule_velocity_steps"] if a["rule_velocity_steps"] is not None else "-"
            lines.append(f"| {s} | {a['shared_rows']} | {a['equal_rows']} | {n} | {c('run_gain_at_rule')} | "
                         f"{c('union_gain_at_rule')} |")
    return lines


@cli_errors
def main(argv=None) -> dict:
    ap = run_parser("goal_gain", __doc__, "eth,hotel,univ,zara1,zara2,sdd")
    ap.add_argument("--gains", default="1,1.25,1.5,2", help="comma-separated gains c > 0 (1 = the trained model)")
    ap.add_argument("--val-windows", type=int, default=192, help="seeded subset of validation windows")
    ap.add_argument("--velocity-steps", default="", help="comma-separated initial-velocity windows n: score every "
                    "(c, n) pair (default: each run's own n only)")
    ap.add_argument("--splits", default="val,test", help="val, test or both (comma-separated)")
    ap.set_defaults(out="benchmarks/results/goal_gain")
    args = ap.parse_args(argv)
    try:
        gains = tuple(float(g) for g in args.gains.split(",") if g.strip())
    except ValueError:
        raise DataError(f"--gains {args.gains!r}: expected comma-separated numbers") from None
    if not gains or min(gains) <= 0:
        raise DataError(f"--gains {args.gains!r}: expected numbers > 0")
    if args.val_windows < 1:
        raise DataError("--val-windows must be >= 1")
    splits = tuple(sp.strip() for sp in args.splits.split(",") if sp.strip())
    if not splits or any(sp not in ("val", "test") for sp in splits) or len(set(splits)) < len(splits):
        raise DataError(f"--splits {args.splits!r}: expected val, test or val,test")
    steps = None
    if args.velocity_steps.strip():
        from bnsp_pyro.data.batch import H_OBS

        try:
            steps = tuple(int(n) for n in args.velocity_steps.split(",") if n.strip())
        except ValueError:
            raise DataError(f"--velocity-steps {args.velocity_steps!r}: expected comma-separated integers") from None
        if not steps or min(steps) < 1 or max(steps) > H_OBS - 1:
            raise DataError(f"--velocity-steps {args.velocity_steps!r}: expected integers between 1 and {H_OBS - 1}")
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    return run_scenes("goal_gain", scene_result, Path(args.runs), scenes, args, argv, markdown, gains,
                      args.val_windows, splits, steps)


if __name__ == "__main__":
    main()
