"""The accuracy benchmark: ETH/UCY leave-one-out and SDD, best-of-20, our default protocol.

``python -m benchmarks.accuracy [--scenes eth,hotel,univ,zara1,zara2,sdd] [--budget default|quick|smoke]
[--jobs N] [--runs DIR] [--out DIR] [--reuse | --reforecast] [--oracle-rows SCENES]``
(``make bench-accuracy``).

Per experiment it trains ``python -m inference.svi`` (phase 0 goal sampler, phases 1-2, selection on the
validation split only) into ``--runs/<scene>`` and scores the test split under the **default protocol**:
goals from our own goal sampler (observed positions only), neighbours predicted (every visible agent rolled out
jointly, never their true future), all K = 20 samples kept (best-of-20). Beside it: the same goals
joined by straight lines ("goal line", the baseline the physics must beat: the identical 20 goals of
every agent, redrawn with the run's seed and chunking), constant velocity, sampled
constant velocity, and the paper's Table 3 (ETH/UCY, m) and Table 2 (SDD, px) numbers. SDD:

* (a) ``sdd``: trained on the TrajNet train files in pixels, tested on the full 2829-sample Y-net
  TrajNet test set (neighbours from its frame and track ids), with our own goals;
* (b) ``sdd:nsp``: the same model on the NSP test set (2123 samples) with the precomputed Y-net goals;
  those files carry no frame or track ids, so (b) has **no neighbour data** (each sample alone).

Every number is recomputed from the written ``predictions.npz`` by :mod:`inference.evaluate` (the file an
outside check reads). Collision rate: the fraction of scored agent pairs of a window whose discs
(0.2 m / 7.5 px) overlap, averaged over samples (paper Table 6 setting). Budgets: ``default`` is
:class:`inference.config.TrainConfig` as shipped; ``quick`` and ``smoke`` shorten training (and are
labelled). Each experiment runs in its own process (``OMP_NUM_THREADS=1``); ``--jobs 2`` runs two at
once on a 2-core machine. ``--oracle-rows`` also forecasts the named scenes under the paper's ORACLE
evaluation settings (every neighbour on its true future; best-of-20 and the per-step pick nearest the truth,
its Table 4 "ultra-sampling"), shown in a separate table labelled ORACLE. ``--reuse`` scores finished runs
as they are; ``--reforecast`` keeps their trained weights and chooses the forecast policy and forecasts again
with the current code (their earlier outputs and ``policy.json`` go to ``before_reforecast/``; ``inference.svi
--resume`` finds every phase trained and goes straight to the policy and the test).
Writes ``--out/accuracy.json`` and ``--out/accuracy.md``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.provenance import repo_relative
from bnsp_pyro.data.paths import REPO_ROOT
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.runtime import machine

SPECS = {"eth": "eth_ucy:eth", "hotel": "eth_ucy:hotel", "univ": "eth_ucy:univ", "zara1": "eth_ucy:zara1",
         "zara2": "eth_ucy:zara2", "sdd": "sdd"}
ETH_UCY = ("eth", "hotel", "univ", "zara1", "zara2")
# Paper Table 3 (ETH/UCY standard sampling, m) and Table 2 (SDD, px): BNSP-SFM and NSP-SFM, ADE/FDE.
PAPER = {"eth": (0.25, 0.25), "hotel": (0.09, 0.11), "univ": (0.20, 0.38), "zara1": (0.16, 0.27),
         "zara2": (0.12, 0.19), "avg": (0.16, 0.24), "sdd": (6.46, 10.49), "sdd_nsp": (6.46, 10.49)}
PAPER_NSP = {"eth": (0.25, 0.24), "hotel": (0.09, 0.13), "univ": (0.21, 0.38), "zara1": (0.16, 0.27),
             "zara2": (0.12, 0.20), "avg": (0.17, 0.24), "sdd": (6.52, 10.61), "sdd_nsp": (6.52, 10.61)}
YNET_SDD = (7.85, 11.85)
# Paper Table 4 (ultra-sampling: 20 destinations, a per-step pick among the sampled positions), BNSP-SFM.
PAPER_ULTRA = {"eth": (0.05, 0.04), "hotel": (0.03, 0.02), "univ": (0.03, 0.03), "zara1": (0.02, 0.02),
               "zara2": (0.02, 0.02), "avg": (0.03, 0.03), "sdd": (1.52, 1.37)}
PAPER_COLLISION = {"eth": 0.0, "hotel": 0.0, "univ": 0.0148, "zara1": 0.0, "zara2": 0.0066, "sdd": 0.0040}
# The named budgets of inference.svi (inference.config.BUDGETS), and "smoke": the quick budget cut to a few steps
# (tests of this benchmark's plumbing; its numbers mean nothing).
SMOKE = {"phase0_steps": 20, "phase0_batch_size": 64, "phase1_steps": 2, "phase2_steps": 2, "eval_every": 1,
         "checkpoint_every": 1, "val_windows": 4, "val_samples": 2}
BUDGET_NAMES = ("default", "quick", "demo", "smoke")


LONGEST_FIRST = ("univ", "sdd", "zara2", "zara1", "hotel", "eth")  # training order of train_all


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.accuracy", description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=",".join(SPECS), help="comma list of " + ", ".join(SPECS))
    ap.add_argument("--budget", default="default", choices=BUDGET_NAMES, help="training budget (default %(default)s)")
    ap.add_argument("--jobs", type=int, default=1, help="experiments trained at once (one torch thread each)")
    ap.add_argument("--runs", default=str(REPO_ROOT / "runs" / "accuracy"), help="run directories (default %(default)s)")
    ap.add_argument("--out", default=str(REPO_ROOT / "benchmarks" / "results" / "accuracy"), help="where accuracy.{json,md} go")
    ap.add_argument("--reuse", action="store_true", help="score existing finished runs instead of retraining them")
    ap.add_argument("--reforecast", action="store_true",
                    help="keep the finished runs' trained weights but forecast and score them again with this code "
                         "(their earlier outputs move to <run>/before_reforecast/; training is not redone)")
    ap.add_argument("--test-extras", action="store_true",
                    help="also forecast with phase 1 only and with ORACLE goals (two more test passes)")
    ap.add_argument("--oracle-rows", default="",
                    help="comma list of scenes also forecast under the paper's ORACLE evaluation settings (ground-truth "
                         "neighbour futures, with best-of-20 and with the per-step pick nearest the truth): two more "
                         "test passes each, shown apart and labelled ORACLE")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    bad = [s for s in scenes if s not in SPECS]
    if bad:
        raise DataError(f"--scenes: unknown {bad} (choose from {', '.join(SPECS)})")
    if args.jobs < 1:
        raise DataError("--jobs must be >= 1")
    if args.reuse and args.reforecast:
        raise DataError("--reuse scores the runs' existing forecasts, --reforecast redoes them: pass one")
    args.scenes = scenes
    args.oracle_rows = [s.strip() for s in args.oracle_rows.split(",") if s.strip()]
    bad = [s for s in args.oracle_rows if s not in scenes]
    if bad:
        raise DataError(f"--oracle-rows: {bad} not among --scenes")
    return args


def _config_file(runs: Path, scene: str, args) -> Path:
    cfg = {"data": SPECS[scene], "seed": args.seed, "test_extras": bool(args.test_extras),
           **(SMOKE if args.budget == "smoke" else {})}
    path = runs / f"{scene}.config.json"
    path.write_text(json.dumps(cfg, indent=2))
    return path


def _finished(run: Path) -> bool:
    return (run / "metrics.json").exists() and (run / "predictions.npz").exists()


def _started(run: Path) -> bool:
    """A run that ``inference.svi --resume`` continues: phases 1-2's checkpoint, or only phase 0's (killed in phase 0)."""
    from inference.goals import GOAL_SAMPLER_FILE

    return (run / "checkpoint.pt").exists() or (run / GOAL_SAMPLER_FILE).exists()


def _launch(cmd: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    fh = open(log, "a" if "--resume" in cmd else "w")  # a resumed run's log keeps what came before
    return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, cwd=str(REPO_ROOT))


FORECAST_OUTPUTS = ("metrics.json", "policy.json", "predictions.npz", "predictions_phase1.npz", "posterior.nc", "nsp",
                    "test_goals.npz", "baselines")


def set_aside_forecasts(run: Path) -> Path:
    """``--reforecast``: move a finished run's policy, forecasts and scores to ``run/before_reforecast/`` (replacing
    an earlier set there), so that ``inference.svi --resume`` finds every phase trained, chooses the forecast policy
    again and forecasts."""
    import shutil

    old = run / "before_reforecast"
    if old.exists():
        shutil.rmtree(old)
    old.mkdir()
    for name in (*FORECAST_OUTPUTS, *(f"oracle_{n}" for n in ORACLE_SETTINGS)):
        if (run / name).exists():
            shutil.move(str(run / name), str(old / name))
    shutil.copy2(run / "config.json", old / "config.json")
    return old


def train_all(args, runs: Path) -> dict[str, float]:
    """Train every requested scene (``--jobs`` at a time); returns wall seconds per scene."""
    todo = []
    for scene in args.scenes:
        run = runs / scene
        if getattr(args, "reforecast", False):
            if not _finished(run):
                raise DataError(f"{run}: --reforecast needs a finished run (metrics.json and predictions.npz); "
                                f"to finish an interrupted one, run again without --reforecast")
            print(f"[{scene}] reforecasting the trained run {run} (earlier outputs -> {set_aside_forecasts(run)})")
        elif args.reuse and _finished(run):
            print(f"[{scene}] reusing the finished run {run}")
            continue
        if _started(run) and not _finished(run):
            cmd_extra = ["--resume"]  # an interrupted run continues from its last checkpoint (phase 0's included)
        elif run.exists() and _finished(run):
            raise DataError(f"{run}: already holds a finished run; pass --reuse, or remove it to retrain")
        else:
            cmd_extra = []
        budget = "quick" if args.budget == "smoke" else args.budget
        cmd = [sys.executable, "-m", "inference.svi", "--budget", budget, "--config", str(_config_file(runs, scene, args)),
               "--out", str(run), "--no-progress", *cmd_extra]
        todo.append((scene, cmd))
    # Longest first (measured: univ's test split has 38k rolled agents, SDD's 17k, zara2's 9k, ...), so that with
    # --jobs 2 the two cores finish close together instead of one waiting on a long experiment started last.
    todo.sort(key=lambda t: LONGEST_FIRST.index(t[0]) if t[0] in LONGEST_FIRST else len(LONGEST_FIRST))
    walls, running = {}, {}
    while todo or running:
        while todo and len(running) < args.jobs:
            scene, cmd = todo.pop(0)
            log = runs / f"{scene}.log"
            print(f"[{scene}] training: {' '.join(cmd[1:])}  (log: {log})", flush=True)
            running[scene] = (_launch(cmd, log), time.time(), log)
        time.sleep(5)
        for scene, (proc, t0, log) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[scene]
            walls[scene] = time.time() - t0
            if proc.returncode != 0:
                tail = log.read_text().strip().splitlines()[-3:]
                raise DataError(f"[{scene}] inference.svi failed (exit {proc.returncode}); see {log}: {' | '.join(tail)}")
            print(f"[{scene}] done in {walls[scene] / 60:.1f} min", flush=True)
    return walls


def predict_nsp(runs: Path) -> Path:
    """SDD (b): the ``sdd`` run on the NSP test set with the Y-net goals (no neighbour data)."""
    out = runs / "sdd" / "nsp"
    if (out / "predictions.npz").exists():
        return out / "predictions.npz"
    cmd = [sys.executable, "-m", "inference.predict", "--run", str(runs / "sdd"), "--data", "sdd:nsp",
           "--goals", "ynet", "--num-samples", "20", "--out", str(out), "--no-posterior", "--no-progress"]
    print(f"[sdd_nsp] forecasting: {' '.join(cmd[1:])}", flush=True)
    log = runs / "sdd_nsp.log"
    proc = _launch(cmd, log)
    if proc.wait() != 0:
        raise DataError(f"[sdd_nsp] inference.predict failed; see {log}")
    return out / "predictions.npz"


ORACLE_SETTINGS = {  # name -> inference.predict flags; both read the neighbours' true futures (ORACLE)
    "gt_neighbours_best_of_20": ["--neighbours", "ground-truth", "--selection", "best-of-k"],
    "gt_neighbours_per_step_oracle": ["--neighbours", "ground-truth", "--selection", "per-step-oracle"],
}


def predict_oracle(runs: Path, scene: str, name: str) -> Path:
    """One ORACLE evaluation setting (:data:`ORACLE_SETTINGS`) of a finished run, model goals, K = 20."""
    out = runs / scene / f"oracle_{name}"
    if (out / "predictions.npz").exists():
        return out / "predictions.npz"
    cmd = [sys.executable, "-m", "inference.predict", "--run", str(runs / scene), *ORACLE_SETTINGS[name],
           "--num-samples", "20", "--out", str(out), "--no-posterior", "--no-progress"]
    print(f"[{scene}] ORACLE setting {name}: {' '.join(cmd[1:])}", flush=True)
    log = runs / f"{scene}_oracle_{name}.log"
    proc = _launch(cmd, log)
    if proc.wait() != 0:
        raise DataError(f"[{scene}] inference.predict ({name}) failed; see {log}")
    return out / "predictions.npz"


def baselines(spec: str, seed: int, run: Path) -> dict:
    """Constant velocity (K = 1), sampled constant velocity (K = 20) and the run's goal sampler's goals joined
    by straight lines: the identical 20 goals of every agent that the run's BNSP forecast used, read from its
    ``test_goals.npz`` (``inference.baselines --model goal-line --run``). Each is written, as
    ``inference.baselines`` writes it, to ``run/baselines/<name>/predictions.npz``, for an outside check."""
    from inference.baselines import BaselineConfig, run_experiment

    out = {}
    for name in ("cv", "cv-sampled", "goal-line"):
        cfg = BaselineConfig(model=name, data=spec, seed=seed, run=str(run))
        r = run_experiment(spec, cfg, run / "baselines" / name / "predictions.npz")
        out[name] = {"ade": r["ade"], "fde": r["fde"], "file": repo_relative(Path(r["path"]))}
    return out


def score_file(path: Path) -> dict:
    from bnsp_pyro.predictions import load_predictions
    from inference.evaluate import evaluate_predictions

    r = evaluate_predictions(load_predictions(path))
    keys = ("agents", "ade", "fde", "ade_mean", "fde_mean", "collision", "collision_gt", "cov50", "cov80", "cov95", "nll_kde",
            "ade_se", "fde_se", "collision_se", "cov95_se")
    return {**{k: r["all"][k] for k in keys},
            "K": r["K"], "units": r["units"], "labels": r["labels"], "file": repo_relative(path)}


def paired_goal_line(run: Path) -> dict:
    """BNSP minus the goal-line baseline (same goals, same rows), best-of-20 ADE/FDE with block-bootstrap
    standard errors (:func:`inference.evaluate.paired_difference`)."""
    from bnsp_pyro.predictions import load_predictions
    from inference.evaluate import paired_difference

    return paired_difference(load_predictions(run / "predictions.npz"),
                             load_predictions(run / "baselines" / "goal-line" / "predictions.npz"))


def _goal_members(run: Path) -> int:
    """The size of the run's goal-sampler seed ensemble (``GoalSamplerConfig.members``, 1 for older runs)."""
    from inference.config import from_dict

    return int(from_dict(json.loads((run / "config.json").read_text()), str(run / "config.json")).goal.members)


def _ensemble_words(rows: dict) -> str:
    """'a seed ensemble of 3 CVAEs ...' from the rows' ``goal_members`` (empty for tables written before it)."""
    sizes = sorted({r["goal_members"] for r in rows.values() if r.get("goal_members")})
    if not sizes:
        return ""
    if sizes == [1]:
        return "one CVAE, `GoalSamplerConfig.members` = 1; "
    return (f"a seed ensemble of {' or '.join(map(str, sizes))} CVAEs trained with seeds seed, seed + 1, ..., whose "
            "candidates are pooled before the reducer, `GoalSamplerConfig.members`; ")


def collect(args, runs: Path, walls: dict) -> dict:
    rows = {}
    for scene in args.scenes:
        run = runs / scene
        metrics = json.loads((run / "metrics.json").read_text())
        print(f"[{scene}] scoring the forecast and the baselines (cv, cv-sampled, goal-line) ...", flush=True)
        bnsp = score_file(run / "predictions.npz")
        test = metrics["test"]
        row = {"scene": scene, "data": SPECS[scene], "units": bnsp["units"], "bnsp": bnsp,
               "bnsp_phase1": test.get("phase1"),
               "oracle_goals (ORACLE)": test.get("phase1+2 with oracle goals (oracle)"),
               "baselines": baselines(SPECS[scene], args.seed, run), "paper": PAPER.get(scene), "paper_nsp_sfm": PAPER_NSP.get(scene),
               "paper_collision": PAPER_COLLISION.get(scene), "train_wall_s": walls.get(scene, metrics.get("wall_time_s")),
               "wall_s": metrics.get("wall_s"),
               "test_residual": metrics.get("test_residual"), "k_env_posterior": metrics.get("k_env_posterior"),
               "goal_members": _goal_members(run), **_forecast_choice(metrics), "run": repo_relative(run),
               "trained_on": metrics.get("machine")}
        if scene in args.oracle_rows:
            row["oracle_settings (ORACLE)"] = {n: score_file(predict_oracle(runs, scene, n)) for n in ORACLE_SETTINGS}
        row["goal_line"] = row["baselines"]["goal-line"]
        row["bnsp_minus_goal_line"] = paired_goal_line(run)
        row["goal_line_independent_draws"] = test.get("goal sampler + straight line")
        rows[scene] = row
        print(f"[{scene}] BNSP {bnsp['ade']:.3f}/{bnsp['fde']:.3f} {bnsp['units']}; goal line "
              f"{row['goal_line']['ade']:.3f}/{row['goal_line']['fde']:.3f}", flush=True)
        if scene == "sdd":
            nsp_file = predict_nsp(runs)
            nsp = score_file(nsp_file)
            from bnsp_pyro.predictions import load_predictions

            nsp_meta = load_predictions(nsp_file).meta
            rows["sdd_nsp"] = {"scene": "sdd_nsp", "data": "sdd:nsp", "units": nsp["units"], "bnsp": nsp,
                               "goal_gain": nsp_meta.get("goal_gain"), "velocity_steps": nsp_meta.get("velocity_steps"),
                               "history_backtest": nsp_meta.get("velocity_backtest"),
                               "goals": "ynet (precomputed Y-net goals)", "neighbours": "none (the NSP files carry no ids)",
                               "paper": PAPER["sdd_nsp"], "paper_nsp_sfm": PAPER_NSP["sdd_nsp"], "run": repo_relative(run)}
            print(f"[sdd_nsp] BNSP with Y-net goals, no neighbours {nsp['ade']:.2f}/{nsp['fde']:.2f} px", flush=True)
    done = [s for s in ETH_UCY if s in rows]
    avg = None
    if len(done) == len(ETH_UCY):
        avg = {k: float(np.mean([_get(rows[s], k) for s in done])) for k in
               ("bnsp.ade", "bnsp.fde", "goal_line.ade", "goal_line.fde", "cv.ade", "cv.fde", "cvs.ade", "cvs.fde")}
        # independent test sets: the standard error of a mean of five is sqrt(sum se^2) / 5
        avg.update({k: float(np.sqrt(np.sum([_get(rows[s], k) ** 2 for s in done])) / len(done))
                    for k in ("bnsp.ade_se", "bnsp.fde_se", "bnsp_minus_goal_line.ade_se", "bnsp_minus_goal_line.fde_se")})
        avg.update({k: float(np.mean([_get(rows[s], k) for s in done]))
                    for k in ("bnsp_minus_goal_line.ade", "bnsp_minus_goal_line.fde")})
    return {"rows": rows, "eth_ucy_average": avg}


def _get(row: dict, key: str) -> float:
    part, m = key.split(".")
    if part == "cv":
        return row["baselines"]["cv"][m]
    if part == "cvs":
        return row["baselines"]["cv-sampled"][m]
    return row[part][m]


def _pair(d, digits=3) -> str:
    if d is None:
        return "n/a"
    a, f = (d["ade"], d["fde"]) if isinstance(d, dict) else d
    return f"{a:.{digits}f}/{f:.{digits}f}"


def _trained_on_line(rows: dict, here: str) -> list[str]:
    """Where the runs were trained (their ``metrics.json``), when that is known and not only this machine."""
    where = {}
    for s, r in rows.items():
        if r.get("trained_on"):
            where.setdefault(r["trained_on"], []).append(s)
    if not where or set(where) == {here}:
        return []
    return ["- runs trained on: " + "; ".join(f"{m} ({', '.join(ss)})" for m, ss in where.items())]


def _se_pair(d, digits=3) -> str:
    """``ade_se/fde_se`` of a scored row; n/a for results scored before standard errors existed."""
    if not d or d.get("ade_se") is None or d.get("fde_se") is None:
        return "n/a"
    return f"{d['ade_se']:.{digits}f}/{d['fde_se']:.{digits}f}"


def _diff(d, digits=3) -> str:
    """``+0.008 (0.001)``: a paired ADE difference and its standard error; n/a where not scored."""
    if not d:
        return "n/a"
    return f"{d['ade']:+.{digits}f} ({d['ade_se']:.{digits}f})"


def _pct(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}%"


def _with_se(x, se, fmt) -> str:
    """``x`` (formatted by ``fmt``) and, where the row has it, ``± se`` (rows scored before it existed have none)."""
    out = fmt(x)
    return out if se is None or (isinstance(se, float) and math.isnan(se)) or out == "n/a" else f"{out} ± {fmt(se)}"


def _forecast_choice(metrics: dict) -> dict:
    """The goal gain c and initial-velocity window n the run's test forecast used (its ``policy.json`` resolved on
    the test split's observed histories), and the policy itself."""
    chosen = metrics.get("test_policy") or {}
    return {"goal_gain": chosen.get("goal_gain"), "velocity_steps": chosen.get("velocity_steps"),
            "history_backtest": chosen.get("backtest"), "policy": metrics.get("policy")}


def _gain_line(rows: dict) -> list[str]:
    """The forecast-time goal gain and initial-velocity window of each run's test forecast."""
    chosen = [(s, r["goal_gain"], r.get("velocity_steps") or 1) for s, r in rows.items()
              if r.get("goal_gain") is not None]
    if not chosen:
        return []
    return ["- forecast policy (`policy.json`): initial velocity n from the test split's own observed histories (the "
            "history rule; no future read) and the goal gain c (1 unless the run's config searched it on validation; "
            "c = 1, n = 1 = the model as trained): " + ", ".join(f"{s} c = {c:g}, n = {n}" for s, c, n in chosen)]


def markdown(res: dict) -> str:
    rows, avg = res["rows"], res["eth_ucy_average"]
    lines = ["# Accuracy benchmark (best-of-20 ADE/FDE)", "",
             f"- commit `{res['commit']}`, budget `{res['budget']}`, command `{res['command']}`",
             *_trained_on_line(rows, res["machine"]),
             f"- machine: {res['machine']}; this invocation {res['wall_time_s'] / 60:.1f} min; training + test of the "
             f"experiments {sum((r.get('train_wall_s') or 0) for r in rows.values()) / 60:.0f} min in all (last column; "
             "one torch thread each, experiments run concurrently (`--jobs`) and beside other work on the same cores, so they are not clean timings; "
             "with `--reuse` the column is the run's own `metrics.json` wall time, which after a `--resume` "
             "counts only the resumed part)",
             *(["- `--reforecast`: the runs' trained weights come from an earlier invocation and were not retrained "
                "here; the forecast policy, the forecasts and every score are this commit's, and the last column is "
                "the forecasting pass alone"]
              if res.get("reforecast") else []),
             *_gain_line(rows),
             "- protocol (default): goals from our goal sampler (" + _ensemble_words(rows) + "observed positions only: each agent's history and "
             "its nearest neighbours' last two observed positions, `GoalSamplerConfig.social_neighbours`), neighbours predicted (all visible "
             "agents rolled out jointly; sample k of a scene gives each agent its k-th goal, each agent's K goals "
             "ordered by bearing in its heading frame, `ForecastPolicy.order_by_bearing`, then permuted to lower the "
             "conflicts of the joint samples' straight paths, `ForecastPolicy.decollide`; neither changes any agent's own "
             "goals), checkpoints selected "
             "on the validation split only, K = 20, all samples kept (best-of-20). Numbers recomputed from each run's `predictions.npz` by `inference.evaluate`.",
             "- cov95: fraction of true positions inside the central 95% region of a Gaussian fitted to the K "
             "samples per step (calibrated = 0.95); NLL: KDE negative log-likelihood per position (nats, per unit^2).",
             "- paper: BNSP-SFM (NSP-SFM) from Tables 3 and 2; the authors score with ground-truth neighbour futures "
             "and select checkpoints on the test set, so the protocols differ.", "",
             "- s.e.: the block-bootstrap standard error of BNSP's best-of-20 ADE/FDE (the test windows that start in one block "
             "of 20 steps, one window span, of a recording resampled together, 2000 seeded replicates; `inference.evaluate.block_ids`): "
             "how far a test set drawn afresh would move it. "
             "BNSP - line: BNSP's best-of-20 ADE minus the straight lines' to the same goals, on the same agents, and the "
             "standard error of that paired difference (negative = the physics wins). The average's standard errors "
             "combine the five as independent (sqrt(sum se^2) / 5). Neither includes the variation from training: "
             "retrained on another CPU, the same seeds give other weights (README, Reproducibility). The collision rate and cov95 "
             "carry the same bootstrap's standard error (± s.e.). Resampling single windows, which share 19 of their 20 "
             "steps with the next, gave 1.4-3.6 times smaller standard errors (tables before the tenth session).", "",
             "| scene | units | BNSP (ours) | s.e. | goal sampler + straight line | BNSP - line ADE (s.e.) | CV | CV sampled "
             "| paper BNSP-SFM | paper NSP-SFM | collision ours | collision GT | collision paper | cov95 | NLL (KDE) "
             "| train+test min |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in [*ETH_UCY, "sdd"]:
        if s not in rows:
            continue
        r = rows[s]
        dig = 2 if r["units"] == "px" else 3
        lines.append(f"| {s} | {r['units']} | **{_pair(r['bnsp'], dig)}** | {_se_pair(r['bnsp'], dig)} | "
                     f"{_pair(r['goal_line'], dig)} | {_diff(r.get('bnsp_minus_goal_line'), dig)} | "
                     f"{_pair(r['baselines']['cv'], dig)} | {_pair(r['baselines']['cv-sampled'], dig)} | "
                     f"{_pair(r['paper'], 2)} | {_pair(r['paper_nsp_sfm'], 2)} | {_with_se(r['bnsp']['collision'], r['bnsp'].get('collision_se'), _pct)} | "
                     f"{_pct(r['bnsp']['collision_gt'])} | {_pct(r['paper_collision'])} | "
                     f"{_with_se(r['bnsp']['cov95'], r['bnsp'].get('cov95_se'), '{:.3f}'.format)} | "
                     f"{r['bnsp']['nll_kde']:.2f} | {(r['train_wall_s'] or float('nan')) / 60:.1f} |")
    if avg:
        se = {"ade_se": avg.get("bnsp.ade_se"), "fde_se": avg.get("bnsp.fde_se")}
        diff = ({"ade": avg["bnsp_minus_goal_line.ade"], "ade_se": avg["bnsp_minus_goal_line.ade_se"]}
                if "bnsp_minus_goal_line.ade" in avg else None)
        lines.append(f"| **ETH/UCY avg** | m | **{avg['bnsp.ade']:.3f}/{avg['bnsp.fde']:.3f}** | {_se_pair(se, 3)} | "
                     f"{avg['goal_line.ade']:.3f}/{avg['goal_line.fde']:.3f} | {_diff(diff, 3)} | "
                     f"{avg['cv.ade']:.3f}/{avg['cv.fde']:.3f} | "
                     f"{avg['cvs.ade']:.3f}/{avg['cvs.fde']:.3f} | 0.16/0.24 | 0.17/0.24 | | | | | | |")
    else:
        missing = [s for s in ETH_UCY if s not in rows]
        lines.append(f"| ETH/UCY avg | m | not computed: {', '.join(missing)} not run | | | | | | 0.16/0.24 | 0.17/0.24 "
                     "| | | | | | |")
    if "sdd_nsp" in rows:
        r = rows["sdd_nsp"]
        src = r if r.get("goal_gain") is not None else rows.get("sdd", {})  # older rows: the SDD run's own choice
        gain, vn = src.get("goal_gain"), src.get("velocity_steps") or 1
        chosen = "" if gain is None else f" (goal gain c = {gain:g}" + (f", initial velocity n = {vn}" if vn != 1 else "")
        if r.get("history_backtest"):
            chosen += ", n from the NSP test histories' backtest, c the run's"
        lines += ["", "SDD (b): the same SDD model" + (chosen + " included)" if chosen else "")
                  + " on the NSP test set (2123 samples) with the **precomputed Y-net goals** "
                  "and **no neighbour data** (the NSP files carry no frame or track ids):", "",
                  "| experiment | BNSP (ours) | paper BNSP-SFM | paper NSP-SFM | Y-net |", "|---|---|---|---|---|",
                  f"| sdd:nsp, Y-net goals, no neighbours | **{_pair(r['bnsp'], 2)}** | 6.46/10.49 | 6.52/10.61 | 7.85/11.85 |"]
    if "sdd" in rows:
        lines += ["", f"SDD (a) with our own goals against Y-net's 7.85/11.85 px: {_pair(rows['sdd']['bnsp'], 2)} px."]
    timed = [(s, r["wall_s"]) for s, r in rows.items() if r.get("wall_s")]
    if timed:
        keys = ("load", "phase0", "phase1", "phase2", "policy", "test")
        lines += ["", "Wall seconds of each run's stages (`metrics.json[\"wall_s\"]`; one torch thread; a resumed run "
                  "counts only what it ran):", "", "| scene | " + " | ".join(keys) + " |",
                  "|---|" + "---|" * len(keys)]
        lines += [f"| {s} | " + " | ".join(f"{w.get(k, float('nan')):.0f}" for k in keys) + " |" for s, w in timed]
        lines += ["", f"This invocation: {res['wall_time_s']:.0f} s wall; runs reused: "
                  f"{'yes' if res.get('reused') else 'no'}."]
    orc = [(s, r) for s, r in rows.items() if r.get("oracle_settings (ORACLE)")]
    if orc:
        lines += ["", "**ORACLE evaluation settings** (for comparison with the paper's protocol only; not forecasts): the "
                  "same models and model goals, but every neighbour follows its TRUE future (`--neighbours "
                  "ground-truth`), scored best-of-20, and with the per-step pick of the sample nearest the truth "
                  "(`--selection per-step-oracle`, the paper's Table 4 \"ultra-sampling\"). Checkpoints are still "
                  "selected on validation.", "",
                  "| scene | default protocol | ORACLE: true neighbour futures, best-of-20 | ORACLE: true neighbours + "
                  "per-step pick | paper Table 3 (standard) | paper Table 4 (ultra-sampling) |", "|---|---|---|---|---|---|"]
        for s, r in orc:
            o = r["oracle_settings (ORACLE)"]
            d = 2 if r["units"] == "px" else 3
            lines.append(f"| {s} | {_pair(r['bnsp'], d)} | {_pair(o['gt_neighbours_best_of_20'], d)} | "
                         f"{_pair(o['gt_neighbours_per_step_oracle'], d)} | {_pair(r['paper'], 2)} | "
                         f"{_pair(PAPER_ULTRA.get(s), 2)} |")
    extra = [(s, r) for s, r in rows.items() if r.get("oracle_goals (ORACLE)")]
    if extra:
        lines += ["", "For analysis only, the same models given the TRUE endpoint as their goal (ORACLE goals):", "",
                  "| scene | BNSP, ORACLE goals |", "|---|---|"]
        lines += [f"| {s} | {_pair(r['oracle_goals (ORACLE)'])} |" for s, r in extra]
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    t0 = time.time()
    runs = Path(args.runs)
    runs.mkdir(parents=True, exist_ok=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"accuracy benchmark: {', '.join(args.scenes)}; budget {args.budget}; runs in {runs}", flush=True)
    walls = train_all(args, runs)
    res = collect(args, runs, walls)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=str(REPO_ROOT)).stdout.strip()
    res.update(commit=commit, budget=args.budget, reforecast=bool(args.reforecast), reused=bool(args.reuse or args.reforecast),
               command=shlex.join(["python", "-m", "benchmarks.accuracy", *(argv if argv is not None else sys.argv[1:])]),
               machine=machine(),
               wall_time_s=time.time() - t0)
    (out / "accuracy.json").write_text(json.dumps(res, indent=2, default=float))
    (out / "accuracy.md").write_text(markdown(res))
    print(markdown(res))
    print(f"wrote {out / 'accuracy.json'}, {out / 'accuracy.md'}")
    return res


if __name__ == "__main__":
    main()
