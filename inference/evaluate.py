"""Evaluate ``predictions.npz`` files: best-of-K ADE/FDE, sample-mean ADE/FDE, collision rate.

Usage::

    python -m inference.evaluate runs/<id>/predictions.npz
    python -m inference.evaluate runs/cv/*/predictions.npz --json runs/cv/metrics.json

Per file: one row per source scene plus an ``all`` row pooled over the file's agents (the experiment's
number, e.g. univ = students001 + students003). With several files (the five ETH/UCY leave-one-out
experiments) a last table lists each file's ``all`` row and their unweighted mean, the usual
"AVG" of the literature. Metrics are in the file's world units (see ``bnsp_pyro.metrics``).

Collision rate: rows sharing ``(scene, frame)`` came from one window, so each window's agents are
rebuilt from the file; the rate is over the *scored* agents of a window (the only ones the file holds),
averaged over the K joint samples, and over windows with at least two agents. ``col(gt)`` is the same
measure on the true futures, for reference. Files without frame ids (``frame < 0``) get no rate.

Calibration (K >= 3): ``cov50``/``cov80``/``cov95`` are the fractions of true (agent, step) positions
inside the central 50/80/95% region of the predictive distribution at that step (a Gaussian fitted to
the K samples, Hotelling predictive region; :func:`inference.diagnostics.central_region_coverage`), and
``nll_kde`` is the mean negative log-likelihood of the truth under a Gaussian KDE of the K samples per
step (Trajectron++'s sample-based NLL, nats, density per unit^2 of the file's units). A calibrated
forecaster has ``covXX`` = XX%; lower NLL is better.

Uncertainty of the estimate: ``ade_se``/``fde_se`` are block-bootstrap standard errors of the best-of-K
ADE/FDE (:func:`block_ids`: whole blocks of windows resampled with replacement, 2000 seeded replicates; every row
is its own block in a file without frame ids; :func:`bnsp_pyro.metrics.cluster_bootstrap_se`). A block holds the
windows of one scene file that start in one block of 20 steps (a window's span): consecutive windows share 19
of their 20 steps and most of their people, so resampling single windows would treat near-copies as independent
(on the eighth table it gave 1.4-3.6 times smaller ADE standard errors). The mean over files gets
``sqrt(sum se^2) / n`` (independent test sets). :func:`paired_difference` gives the standard error of the
difference between two forecasts of the same rows (e.g. BNSP against the straight lines to the same goals),
which is much smaller than either's, since both see the same hard and easy windows. ``collision_se`` (over the
windows with two or more agents, blocks resampled) and ``cov95_se`` (per-agent coverage) are the same bootstrap's
standard errors of the collision rate and of cov95, so that a rate or a coverage can be read against a bar.
A person can still straddle two neighbouring blocks, so these standard errors may still lean low, though much
less than the window bootstrap's did.

Results that use the future (oracle goals, per-step oracle selection) are flagged ``ORACLE``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.metrics import (BLOCK_STEPS, ade_fde, cluster_bootstrap_se, collision_rate, default_collision_radius,
                               time_blocks)
from bnsp_pyro.predictions import Predictions, load_predictions

METRICS = ("ade", "fde", "ade_mean", "fde_mean", "collision", "collision_gt", "cov50", "cov80", "cov95", "nll_kde")
SE_METRICS = ("ade_se", "fde_se", "collision_se", "cov95_se")  # block-bootstrap standard errors (block_ids)
BOOTSTRAP_REPS = 2000
COVERAGE_LEVELS = (0.5, 0.8, 0.95)
PROGRESS_ROWS = 50_000  # print a progress line before evaluating a file this large (rows)


def group_windows(scene: np.ndarray, frame: np.ndarray, agent_id: np.ndarray, where: str = ""):
    """Rebuild windows from rows: rows with the same ``(scene, frame)`` are one window.

    Args:
        scene: str [N]. frame: int64 [N]. agent_id: int64 [N].

    Returns:
        (group int64 [N] window index, slot int64 [N] rank within the window, G windows,
        A max agents per window, group_scene str [G]).

    Raises:
        DataError: an agent appears twice in one window.
    """
    codes, scode = np.unique(scene, return_inverse=True)  # scode: [N]
    key = np.stack([scode.reshape(-1), frame], 1)  # [N, 2]
    ukey, group = np.unique(key, axis=0, return_inverse=True)
    group = group.reshape(-1)
    trip = np.stack([group, agent_id], 1)
    if np.unique(trip, axis=0).shape[0] != trip.shape[0]:
        raise DataError(f"{where}: an agent appears twice in one window (same scene, frame and agent_id)")
    counts = np.bincount(group, minlength=ukey.shape[0])  # [G]
    order = np.argsort(group, kind="stable")
    starts = np.cumsum(counts) - counts
    slot = np.empty_like(group)
    slot[order] = np.arange(group.size) - starts[group[order]]
    return group, slot, int(ukey.shape[0]), int(counts.max(initial=1)), codes[ukey[:, 0]]


def _window_collisions(p: Predictions, radius: float):
    """Per-window collision rates (pred averaged over K, and gt) and each window's scene: [G] each, and the window of
    each row: [N] (:func:`group_windows`)."""
    group, slot, G, A, gscene = group_windows(p.scene, p.frame, p.agent_id, p.path)
    K, F = p.pred.shape[1], p.pred.shape[2]
    traj = torch.zeros(K, G, A, F, 2)  # [K, G, A, F, 2]
    traj[:, group, slot] = torch.from_numpy(p.pred).transpose(0, 1)  # rows [N, K, F, 2] -> [K, N, F, 2]
    gt = torch.zeros(G, A, F, 2)
    gt[group, slot] = torch.from_numpy(p.gt)
    valid = torch.zeros(G, A, dtype=torch.bool)
    valid[group, slot] = True
    pred_rate = collision_rate(traj, valid, radius)["per_window"].mean(0)  # [G] (NaN where N < 2)
    gt_rate = collision_rate(gt, valid, radius)["per_window"]  # [G]
    return pred_rate.numpy(), gt_rate.numpy(), gscene, group


def _nanmean(x: np.ndarray) -> float:
    x = x[~np.isnan(x)]
    return float(x.mean()) if x.size else math.nan


def experiment_label(p: Predictions) -> str:
    """``meta['experiment']``, else the folder name for ``.../<exp>/predictions.npz``, else the stem."""
    if p.meta.get("experiment"):
        return str(p.meta["experiment"])
    path = Path(p.path)
    return path.parent.name if path.stem == "predictions" and path.parent.name else path.stem


def labels(meta: dict) -> list[str]:
    """Loud labels for results that are not plain forecasts."""
    out = []
    if meta.get("goals") == "oracle":
        out.append("ORACLE goals (true endpoints)")
    if "oracle" in str(meta.get("selection", "")):
        out.append(f"ORACLE selection ({meta['selection']}: keeps the candidate nearest the truth)")
    if meta.get("neighbours") == "ground-truth":
        out.append("GROUND-TRUTH neighbours (paper setup: others follow their true future)")
    return out


def evaluate_predictions(p: Predictions) -> dict:
    """Metrics of one loaded file.

    Returns:
        dict with ``path``, ``experiment``, ``meta``, ``units``, ``K``, ``collision_radius``, ``oracle``,
        ``labels``, ``scenes`` (list of rows) and ``all`` (the pooled row). A row holds ``scene``,
        ``agents``, ``K``, ``windows`` (with >= 2 agents), ``ade``, ``fde``, ``ade_mean``, ``fde_mean``,
        ``collision``, ``collision_gt`` (fractions; NaN where not available), ``cov50``, ``cov80``,
        ``cov95`` (coverage fractions) and ``nll_kde`` (nats), NaN for K < 3, and ``ade_se``, ``fde_se``
        (block-bootstrap standard errors; NaN with fewer than two blocks), ``collision_se`` and ``cov95_se``.
    """
    units = str(p.meta.get("units", "m"))
    radius = float(p.meta.get("collision_radius", default_collision_radius(units)))
    m = ade_fde(torch.from_numpy(p.pred), torch.from_numpy(p.gt))
    per = {k: m[f"{k}_per_agent"].numpy() for k in ("ade", "fde", "ade_mean", "fde_mean")}  # [N] each
    has_frames = len(p) > 0 and bool((p.frame >= 0).all())
    if has_frames:
        col, col_gt, gscene, group = _window_collisions(p, radius)
    else:
        col = col_gt = np.zeros(0)
        gscene = np.zeros(0, dtype=str)
    cluster = block_ids(p)
    wblock = np.zeros(gscene.shape[0], dtype=np.int64)  # the block of each window (the order of _window_collisions)
    if has_frames:
        wblock[group] = cluster

    def row(name: str, agents: np.ndarray, wins: np.ndarray) -> dict:
        r = {"scene": name, "agents": int(agents.sum()), "K": p.num_samples,
             "windows": int((~np.isnan(col[wins])).sum()) if has_frames else 0}
        r.update({k: float(v[agents].mean()) if agents.any() else math.nan for k, v in per.items()})
        se = (cluster_bootstrap_se(np.stack([per["ade"][agents], per["fde"][agents]], 1), cluster[agents],
                                   BOOTSTRAP_REPS) if agents.any() else np.full(2, math.nan))
        r.update(ade_se=float(se[0]), fde_se=float(se[1]))
        r["collision"] = _nanmean(col[wins]) if has_frames else math.nan
        r["collision_gt"] = _nanmean(col_gt[wins]) if has_frames else math.nan
        rates = col[wins][~np.isnan(col[wins])] if has_frames else col
        r["collision_se"] = (float(cluster_bootstrap_se(rates, wblock[wins][~np.isnan(col[wins])], BOOTSTRAP_REPS))
                             if rates.size else math.nan)
        return r

    def calib(r: dict, agents: np.ndarray) -> dict:
        from bnsp_pyro.metrics import central_region_coverage, kde_nll

        if p.num_samples < 3 or not agents.any():
            r.update({f"cov{int(100 * q)}": math.nan for q in COVERAGE_LEVELS}, nll_kde=math.nan, cov95_se=math.nan)
            return r
        cov = central_region_coverage(p.pred[agents], p.gt[agents], COVERAGE_LEVELS, "gaussian", per_agent=True)
        r.update({f"cov{int(100 * q)}": float(c.mean()) for q, c in zip(COVERAGE_LEVELS, cov)})
        r["cov95_se"] = float(cluster_bootstrap_se(cov[COVERAGE_LEVELS.index(0.95)], cluster[agents], BOOTSTRAP_REPS))
        r["nll_kde"] = kde_nll(p.pred[agents], p.gt[agents])["nll"]
        return r

    scenes = [calib(row(str(s), p.scene == s, gscene == s), p.scene == s) for s in np.unique(p.scene)]
    if len(scenes) == 1:
        pooled = dict(scenes[0], scene="all")
        pooled["windows"] = row("all", np.ones(len(p), bool), np.ones(gscene.shape[0], bool))["windows"]
    else:
        pooled = calib(row("all", np.ones(len(p), bool), np.ones(gscene.shape[0], bool)), np.ones(len(p), bool))
    return {"path": p.path, "experiment": experiment_label(p), "meta": p.meta, "units": units, "K": p.num_samples,
            "collision_radius": radius, "oracle": p.is_oracle(), "labels": labels(p.meta),
            "scenes": scenes, "all": pooled}


def block_ids(p: Predictions, steps: int = BLOCK_STEPS) -> np.ndarray:
    """int64 [N] the time block of each row (:func:`bnsp_pyro.metrics.time_blocks` of its scene and frame): rows of
    one window are always in one block, windows that start ``steps`` steps or more apart never are. Without frame
    ids every row is its own block."""
    if not (len(p) > 0 and bool((p.frame >= 0).all())):
        return np.arange(len(p))
    return time_blocks(p.scene, p.frame, steps)


def paired_difference(a: Predictions, b: Predictions) -> dict:
    """Best-of-K ADE/FDE of ``a`` minus ``b`` on the same rows, with block-bootstrap standard errors (:func:`block_ids`).

    The rows are matched on ``(scene, frame, agent_id)``; both files must hold the same rows (any order).

    Returns:
        ``{"ade", "fde", "ade_se", "fde_se", "agents"}`` (a minus b: negative = ``a`` better).

    Raises:
        DataError: the files do not hold the same rows.
    """
    if len(a) != len(b):
        raise DataError(f"{a.path} ({len(a)} rows) and {b.path} ({len(b)} rows): not the same rows, cannot pair them")
    codes = np.unique(np.concatenate([a.scene, b.scene]))
    ia, ib = (np.lexsort((p.agent_id, p.frame, np.searchsorted(codes, p.scene))) for p in (a, b))
    ka, kb = (np.stack([np.searchsorted(codes, p.scene)[i], p.frame[i], p.agent_id[i]], 1) for p, i in ((a, ia), (b, ib)))
    if not np.array_equal(ka, kb) or (len(ka) > 1 and not (np.diff(ka, axis=0) != 0).any(1).all()):
        raise DataError(f"{a.path} and {b.path}: not the same rows (scene, frame, agent_id), cannot pair them")
    ma = ade_fde(torch.from_numpy(a.pred[ia]), torch.from_numpy(a.gt[ia]))
    mb = ade_fde(torch.from_numpy(b.pred[ib]), torch.from_numpy(b.gt[ib]))
    if not np.allclose(a.gt[ia], b.gt[ib], atol=1e-4):
        raise DataError(f"{a.path} and {b.path}: the same rows hold different ground truth, cannot pair them")
    d = np.stack([(ma["ade_per_agent"] - mb["ade_per_agent"]).numpy(),
                  (ma["fde_per_agent"] - mb["fde_per_agent"]).numpy()], 1)  # [N, 2]
    se = cluster_bootstrap_se(d, block_ids(a)[ia], BOOTSTRAP_REPS)
    return {"ade": float(d[:, 0].mean()), "fde": float(d[:, 1].mean()), "ade_se": float(se[0]),
            "fde_se": float(se[1]), "agents": int(d.shape[0])}


def average_over_files(results: list[dict]) -> dict:
    """Unweighted mean of each file's pooled row (the five-scene average); ``ade_se``/``fde_se`` combine the
    files' standard errors as independent: ``sqrt(sum se^2) / n``."""
    avg = {"scene": "mean", "files": len(results), "agents": sum(r["all"]["agents"] for r in results),
           "K": sorted({r["K"] for r in results})}
    for k in METRICS:
        vals = np.array([r["all"][k] for r in results], dtype=np.float64)
        avg[k] = math.nan if np.isnan(vals).any() else float(vals.mean())
    for k in SE_METRICS:
        vals = np.array([r["all"].get(k, math.nan) for r in results], dtype=np.float64)
        avg[k] = float(np.sqrt((vals ** 2).sum()) / len(vals)) if len(vals) else math.nan
    avg["units"] = sorted({r["units"] for r in results})
    avg["oracle"] = any(r["oracle"] for r in results)
    return avg


def _fmt(v, pct=False) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "n/a"
    return f"{100 * v:.2f}" if pct else f"{v:.3f}"


def format_table(rows: list[dict], first: str = "scene") -> str:
    head = (f"{first:<16} {'agents':>7} {'K':>4} {'ADE':>7} {'FDE':>7} {'ADEmean':>8} {'FDEmean':>8} "
            f"{'col%':>6} {'col%gt':>7} {'cov50':>6} {'cov80':>6} {'cov95':>6} {'NLLkde':>7} {'ADEse':>6} {'FDEse':>6} "
            f"{'col%se':>6} {'c95se':>6}")
    lines = [head, "-" * len(head)]
    for r in rows:
        k = r["K"] if not isinstance(r["K"], list) else "/".join(map(str, r["K"]))
        lines.append(f"{str(r['scene'])[:16]:<16} {r['agents']:>7} {k:>4} {_fmt(r['ade']):>7} {_fmt(r['fde']):>7} "
                     f"{_fmt(r['ade_mean']):>8} {_fmt(r['fde_mean']):>8} {_fmt(r['collision'], True):>6} "
                     f"{_fmt(r['collision_gt'], True):>7} {_fmt(r['cov50']):>6} {_fmt(r['cov80']):>6} "
                     f"{_fmt(r['cov95']):>6} {_fmt(r['nll_kde']):>7} {_fmt(r.get('ade_se', math.nan)):>6} "
                     f"{_fmt(r.get('fde_se', math.nan)):>6} {_fmt(r.get('collision_se', math.nan), True):>6} "
                     f"{_fmt(r.get('cov95_se', math.nan)):>6}")
    return "\n".join(lines)


def _header(r: dict) -> str:
    meta = r["meta"]
    out = [f"== {r['path']}  [{r['experiment']}]",
           f"   run {meta.get('run_id', '?')}  units {r['units']}  K={r['K']}  goals={meta.get('goals', '?')}  "
           f"neighbours={meta.get('neighbours', '?')}  selection={meta.get('selection', '?')}  "
           f"collision radius {r['collision_radius']:g} {r['units']}"]
    for lab in r["labels"]:
        out.append(f"   !!! {lab} !!!")
    if r["oracle"]:
        out.append("   !!! ORACLE: these numbers use the true future; not a forecast, report only as an oracle !!!")
    return "\n".join(out)


def _jsonable(x):
    if isinstance(x, float) and math.isnan(x):
        return None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def default_json_path(files: list[str]) -> Path:
    """``<dir>/<first stem>_metrics.json``: next to a single file, in the files' common folder otherwise
    (the first file's folder when that common folder is the filesystem root)."""
    first = Path(files[0])
    folder = first.parent
    if len(files) > 1:
        try:
            common = Path(os.path.commonpath([str(Path(f).resolve().parent) for f in files]))
        except ValueError:
            common = None
        if common is not None and common.parent != common:  # not "/" (nor a drive root)
            folder = common
    return folder / f"{first.stem}_metrics.json"


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m inference.evaluate", description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", help="predictions.npz file(s)")
    p.add_argument("--json", default=None, help="where to write the metrics (default: <dir>/<stem>_metrics.json)")
    return p.parse_args(argv)


@cli_errors
def main(argv=None) -> dict:
    """Evaluate; returns ``{"files": [per-file result], "average": ... (several files), "oracle", "json"}``."""
    args = parse_args(argv)
    results = []
    for i, f in enumerate(args.files, 1):
        p = load_predictions(f)
        if len(args.files) > 1 or len(p) > PROGRESS_ROWS:
            print(f"[{i}/{len(args.files)}] evaluating {f} ({len(p)} agents, K={p.num_samples}) ...", flush=True)
        r = evaluate_predictions(p)
        results.append(r)
        print(_header(r))
        print(format_table(r["scenes"] + [r["all"]]))
        print()
    out = {"files": results, "oracle": any(r["oracle"] for r in results)}
    if len(results) > 1:
        out["average"] = average_over_files(results)
        rows = [dict(r["all"], scene=r["experiment"] + (" ORACLE" if r["oracle"] else "")) for r in results]
        print(f"== average over {len(results)} files (unweighted mean of each file's 'all' row)")
        if len(out["average"]["units"]) > 1:
            print(f"   !!! files mix units {out['average']['units']}: the mean is not meaningful !!!")
        if out["oracle"]:
            print("   !!! ORACLE: at least one file uses the true future; the mean is an oracle number !!!")
        print(format_table(rows + [out["average"]], first="experiment"))
        print()
    path = Path(args.json) if args.json else default_json_path(args.files)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(_jsonable(out), indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)
    out["json"] = str(path)
    print(f"wrote {path}")
    return out


if __name__ == "__main__":
    main()
