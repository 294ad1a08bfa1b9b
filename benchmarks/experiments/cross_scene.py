"""Cross-scene generalisation (paper Sec. 4.3, Table 5): ETH/UCY -> SDD and SDD -> ETH/UCY.

``python -m benchmarks.experiments.cross_scene [--budget quick]`` (``make exp-cross-scene``).

* ETH/UCY -> SDD (the paper's Table 5): BNSP trained on all of ETH/UCY (the train/val parts of the 8
  sequences, :mod:`benchmarks.experiments.common`), tested on the SDD TrajNet test set in SDD pixels (the
  metric unit of SDD; the model itself runs in the pixels of each scene's image, ETH/UCY through its
  homography, SDD through its scale). Beside it, in-domain: the SDD-trained model on the same test windows.
* SDD -> ETH/UCY (the reverse): the SDD-trained model on each of the five leave-one-out ETH/UCY test sets,
  in metres. Beside it, in-domain: the leave-one-out models of ``benchmarks/results/accuracy/accuracy.json`` (the
  accuracy benchmark, its own budget and the full test sets; read, not retrained here, and labelled so),
  and constant velocity on the same test windows as a budget-free reference.

Standard sampling throughout: K = 20 goals from each model's own goal sampler (history only), neighbours
predicted, best-of-20 ADE/FDE. Each run's test windows are a seeded subset of the budget's size.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.errors import cli_errors
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows, load_predictions, save_predictions
from benchmarks.experiments import common
from inference.evaluate import block_ids
from inference.forecast import draw_goals, forecast

# Paper Table 5 (trained on ETH/UCY, tested on SDD, px) and the in-domain SDD numbers it quotes (Table 2).
PAPER_CROSS = {"BNSP-SFM": (6.55, 10.59), "NSP-SFM": (6.65, 10.60), "Y-net": (30.59, 51.43)}
PAPER_IN_DOMAIN = {"BNSP-SFM": (6.46, 10.49), "NSP-SFM": (6.52, 10.61), "Y-net": (7.85, 11.85)}
ACCURACY_JSON = common.REPO_ROOT / "benchmarks" / "results" / "accuracy" / "accuracy.json"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.experiments.cross_scene", description=__doc__.split("\n")[0])
    common.parse_common(ap)
    return ap.parse_args(argv)


def forecast_run(run: Path, windows, progress: bool, out_npz: Path, label: str) -> dict:
    """Forecast a finished run on ``windows`` (its goal sampler, K = its test_samples); score and save."""
    cfg, model, goal_fn = common.load_trained(run)
    grid = grid_for_scenes(windows.scenes, cfg.model.physics)
    pyro_seed = cfg.seed
    torch.manual_seed(pyro_seed)
    goals = draw_goals(windows, goal_fn, cfg.test_samples, chunk=cfg.eval_chunk)
    pred = forecast(model, windows, grid, cfg.test_samples, residual=True, goals=goals, chunk=cfg.eval_chunk,
                    progress=progress, desc=label)
    arrays = from_windows(windows, pred, layout="KWA")
    meta = {"units": windows.scenes[0].unit, "K": cfg.test_samples, "goals": "model", "neighbours": "predicted",
            "selection": "best-of-k", "run_id": run.name, "model": "bnsp (phase 1+2)", "data": label,
            "split": "test", "dt": 0.4, "collision_radius": float(windows.scenes[0].collision_radius)}
    save_predictions(out_npz, **arrays, meta=meta)
    return {**common.score_arrays(arrays["pred"].numpy(), arrays["gt"].numpy()), "units": meta["units"],
            "file": common.repo_relative(out_npz)}


def _pred_gt(path: Path):
    p = load_predictions(path)
    return p.pred, p.gt


def accuracy_in_domain() -> dict | None:
    """Leave-one-out BNSP numbers of the committed accuracy benchmark (its own budget), or None."""
    if not ACCURACY_JSON.exists():
        return None
    res = json.loads(ACCURACY_JSON.read_text())
    rows = res.get("rows", {})
    out = {s: {"ade": rows[s]["bnsp"]["ade"], "fde": rows[s]["bnsp"]["fde"]} for s in common.ETH_UCY_EXPERIMENTS
           if s in rows}
    return {"rows": out, "budget": res.get("budget"), "commit": res.get("commit")}


def markdown(res: dict) -> str:
    a, b = res["eth_ucy_to_sdd"], res["sdd_to_eth_ucy"]
    lines = ["# Cross-scene generalisation (paper Table 5)", "", *common.provenance_lines(res),
             "- standard sampling: K = 20 goals from each model's own goal sampler (history only), neighbours predicted, "
             "best-of-20 ADE/FDE; ultra-sampling (per-step nearest sample) is an ORACLE, shown for reference only.", "",
             f"## Trained on ETH/UCY, tested on SDD ({a['in_domain']['agents']} agents of a seeded subset of "
             f"{res['test_windows_sdd']} test windows, pixels)", "",
             "| model | trained on | ADE/FDE (px) | ultra-sampling ORACLE | paper ADE/FDE |", "|---|---|---|---|---|",
             f"| BNSP (ours) | ETH/UCY (cross-scene) | **{common.pair(a['cross'])}** | {common.pair(a['cross']['ultra_oracle'])} | "
             f"{PAPER_CROSS['BNSP-SFM'][0]}/{PAPER_CROSS['BNSP-SFM'][1]} |",
             f"| BNSP (ours) | SDD (in-domain) | **{common.pair(a['in_domain'])}** | {common.pair(a['in_domain']['ultra_oracle'])} | "
             f"{PAPER_IN_DOMAIN['BNSP-SFM'][0]}/{PAPER_IN_DOMAIN['BNSP-SFM'][1]} |",
             f"| constant velocity | none | {common.pair(a['cv'])} | | |",
             f"| Y-net (paper) | ETH/UCY / SDD | | | {PAPER_CROSS['Y-net'][0]}/{PAPER_CROSS['Y-net'][1]} / "
             f"{PAPER_IN_DOMAIN['Y-net'][0]}/{PAPER_IN_DOMAIN['Y-net'][1]} |",
             f"| NSP-SFM (paper) | ETH/UCY / SDD | | | {PAPER_CROSS['NSP-SFM'][0]}/{PAPER_CROSS['NSP-SFM'][1]} / "
             f"{PAPER_IN_DOMAIN['NSP-SFM'][0]}/{PAPER_IN_DOMAIN['NSP-SFM'][1]} |", "",
             f"## Trained on SDD, tested on ETH/UCY (seeded subsets of {res['test_windows_per_eth_ucy_scene']} windows per "
             "leave-one-out test set, metres)", "",
             "| test set | agents | BNSP trained on SDD (cross-scene) | constant velocity | in-domain leave-one-out BNSP "
             f"(accuracy.json, budget `{(b.get('accuracy_json') or {}).get('budget')}`, full test set) |", "|---|---|---|---|---|"]
    acc = (b.get("accuracy_json") or {}).get("rows", {})
    for s in common.ETH_UCY_EXPERIMENTS:
        r = b["scenes"][s]
        lines.append(f"| {s} | {r['cross']['agents']} | **{common.pair(r['cross'], 3)}** | {common.pair(r['cv'], 3)} | "
                     f"{common.pair(acc.get(s), 3)} |")
    avg = b["average"]
    lines.append(f"| **AVG** | | **{avg['cross']['ade']:.3f}/{avg['cross']['fde']:.3f}** | "
                 f"{avg['cv']['ade']:.3f}/{avg['cv']['fde']:.3f} | "
                 + (f"{avg['accuracy_json']['ade']:.3f}/{avg['accuracy_json']['fde']:.3f}" if avg.get("accuracy_json") else "n/a")
                 + " |")
    lines += ["", "## Against the paper", ""] + [f"- {c}" for c in res["claims"]]
    lines += ["", "Runs: " + ", ".join(f"`{k}`: {v}" for k, v in res["runs"].items()),
              "", "Train + test wall time of each run (its own metrics.json): "
              + ", ".join(f"{k} {v / 60:.1f} min" for k, v in res["train_wall_s"].items())]
    return "\n".join(lines) + "\n"


def claims(res: dict) -> list[str]:
    a, b = res["eth_ucy_to_sdd"], res["sdd_to_eth_ucy"]
    pc, pi = PAPER_CROSS["BNSP-SFM"], PAPER_IN_DOMAIN["BNSP-SFM"]
    ours = a["cross"]["ade"] / a["in_domain"]["ade"] - 1
    paper = pc[0] / pi[0] - 1
    cv_beat = a["cross"]["ade"] < a["cv"]["ade"]
    ch = res["eth_ucy_to_sdd_change"]
    if ch["verdict"] == "no measurable change":
        verdict = "holds (no measurable loss)."
    elif ch["verdict"] == "better":
        verdict = "holds (cross-scene is even better here)."
    elif ours <= paper:
        verdict = "holds (slightly worse, no more than the paper's loss)."
    else:
        verdict = (f"holds only qualitatively: slightly worse as in the paper, but our loss is larger than the "
                   f"paper's {100 * paper:.1f}%.")
    out = [
        f"Paper: trained on ETH/UCY, BNSP-SFM is slightly worse on SDD than trained on SDD ({pi[0]} -> {pc[0]} px, "
        f"+{100 * paper:.1f}%). Ours: {a['in_domain']['ade']:.2f} -> {a['cross']['ade']:.2f} px ({100 * ours:+.1f}%, "
        f"{common.change_text(ch, 'px')}): " + verdict,
        f"Paper: the cross-scene BNSP-SFM stays far better than Y-net's 30.59/51.43 px. Ours is "
        f"{common.pair(a['cross'])} px, {'better' if cv_beat else 'NOT better'} than constant velocity "
        f"({common.pair(a['cv'])} px); Y-net is not run here.",
    ]
    acc = b["average"].get("accuracy_json")
    rev = (f"in-domain leave-one-out {acc['ade']:.3f}/{acc['fde']:.3f} m (accuracy benchmark, its own budget)"
           if acc else "no in-domain ETH/UCY number (benchmarks/results/accuracy/accuracy.json missing)")
    out.append(f"Reverse direction (not in the paper): trained on SDD, AVG over the five ETH/UCY test sets "
               f"{b['average']['cross']['ade']:.3f}/{b['average']['cross']['fde']:.3f} m against {rev} and constant "
               f"velocity {b['average']['cv']['ade']:.3f}/{b['average']['cv']['fde']:.3f} m.")
    return out


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    t0 = time.time()
    torch.set_num_threads(1)
    budget, seed, runs, progress = args.budget, args.seed, Path(args.runs), not args.no_progress
    cap = common.BUDGETS[budget]["test_windows"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    spec_sdd = common.exp_spec("sdd", "sdd", test_windows=cap, seed=seed)
    spec_eth = common.exp_spec("eth_ucy_all", "sdd", test_windows=cap, seed=seed)
    print(f"cross-scene: budget {budget}; (1/3) in-domain SDD model", flush=True)
    run_sdd, m_sdd, wall_sdd = common.train_or_reuse(spec_sdd, budget, seed, runs, progress=progress)
    print("(2/3) ETH/UCY model, tested on SDD", flush=True)
    run_eth, m_eth, wall_eth = common.train_or_reuse(spec_eth, budget, seed, runs, progress=progress)
    sdd_test = common.load_experiment_split(spec_sdd, "test")
    a = {"cross": common.score_npz(run_eth / "predictions.npz"), "in_domain": common.score_npz(run_sdd / "predictions.npz"),
         "cv": common.cv_baseline(sdd_test)}
    print(f"  ETH/UCY -> SDD {common.pair(a['cross'])} px; SDD -> SDD {common.pair(a['in_domain'])} px; "
          f"CV {common.pair(a['cv'])} px", flush=True)
    print("(3/3) the SDD model on the five ETH/UCY test sets", flush=True)
    per = None if cap is None else max(cap // len(common.ETH_UCY_EXPERIMENTS), 1)
    scenes = {}
    for i, s in enumerate(common.ETH_UCY_EXPERIMENTS):  # loop over test sets (files), not agents
        w = common.seeded_subset(load_split(f"eth_ucy:{s}", "test"), n=per, seed=seed)
        with common.stage(f"  [{s}] {w.summary()}"):
            cross = forecast_run(run_sdd, w, progress, run_sdd / f"cross_{s}_predictions.npz", f"SDD model on eth_ucy:{s}")
        scenes[s] = {"cross": cross, "cv": common.cv_baseline(w)}
        print(f"  [{s}] SDD -> {s}: {common.pair(cross, 3)} m; CV {common.pair(scenes[s]['cv'], 3)} m", flush=True)
    acc = accuracy_in_domain()
    avg = {k: {m: float(np.mean([scenes[s][k][m] for s in scenes])) for m in ("ade", "fde")} for k in ("cross", "cv")}
    if acc and all(s in acc["rows"] for s in common.ETH_UCY_EXPERIMENTS):
        avg["accuracy_json"] = {m: float(np.mean([acc["rows"][s][m] for s in common.ETH_UCY_EXPERIMENTS]))
                                for m in ("ade", "fde")}
    res = {**common.provenance("cross_scene", budget, argv, t0),
           "eth_ucy_to_sdd": a, "sdd_to_eth_ucy": {"scenes": scenes, "average": avg, "accuracy_json": acc},
           "test_windows_sdd": len(sdd_test), "test_windows_per_eth_ucy_scene": per,
           "runs": {"sdd": common.repo_relative(run_sdd), "eth_ucy_all": common.repo_relative(run_eth)},
           "train_wall_s": {"sdd": wall_sdd, "eth_ucy_all": wall_eth}, "runs_wall_s": wall_sdd + wall_eth,
           "paper_cross": PAPER_CROSS, "paper_in_domain": PAPER_IN_DOMAIN}
    # Same SDD test windows in both runs, so their predictions.npz rows are the same agents in the same order.
    common.check_same_agents(run_sdd / "predictions.npz", run_eth / "predictions.npz")
    in_dom = common.per_agent_ade(*_pred_gt(run_sdd / "predictions.npz"))["best"]
    cross = common.per_agent_ade(*_pred_gt(run_eth / "predictions.npz"))["best"]
    change = common.paired(in_dom, cross, block_ids(load_predictions(run_sdd / "predictions.npz")))
    res["eth_ucy_to_sdd_change"] = {**change, "verdict": common.verdict(change)}
    res["claims"] = claims(res)
    fig, (ax1, ax2) = common.figure(2)
    common.grouped_bars(ax1, ["ADE", "FDE"],
                        {"ETH/UCY -> SDD (ours)": [a["cross"]["ade"], a["cross"]["fde"]],
                         "SDD -> SDD (ours)": [a["in_domain"]["ade"], a["in_domain"]["fde"]],
                         "constant velocity": [a["cv"]["ade"], a["cv"]["fde"]]},
                        "px", "tested on SDD (best-of-20)",
                        paper={"BNSP-SFM ETH/UCY -> SDD": list(PAPER_CROSS["BNSP-SFM"]),
                               "BNSP-SFM SDD -> SDD": list(PAPER_IN_DOMAIN["BNSP-SFM"])})
    ser = {"SDD -> ETH/UCY (ours)": [scenes[s]["cross"]["ade"] for s in scenes],
           "constant velocity": [scenes[s]["cv"]["ade"] for s in scenes]}
    if acc:
        ser["in-domain, accuracy.json"] = [acc["rows"].get(s, {}).get("ade") for s in scenes]
    common.grouped_bars(ax2, list(scenes), ser, "ADE (m)", "tested on ETH/UCY (best-of-20 ADE)")
    common.write_outputs("cross_scene", res, markdown(res), fig, out)
    common.write_summary(out)
    return res


if __name__ == "__main__":
    main()
