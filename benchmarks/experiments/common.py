"""What the four experiments share: budgets, the experiment data specs, train-or-reuse, provenance, plots.

Budgets (``--budget``): ``default`` is :class:`inference.config.TrainConfig` as shipped on the whole test
sets (about 15 min per SDD model on 2 CPU cores, plus the test passes); ``standard`` trains the same but
scores the seeded 300-window test subset; ``quick`` also shortens training (600/80/100 SVI steps for
phases 0/1/2, about 5 min per SDD model); ``smoke`` is for tests (seconds of training, meaningless numbers).
Every result file states the budget it was produced with.

Experiment data specs. ``inference.svi.train`` loads its three splits (``inference.phases.load_data``) with ``load_split(cfg.data, split)``;
the experiments need splits it does not name (all of ETH/UCY as one training set, a fraction of the
training windows, another dataset as the test set, a capped test set), so :func:`train_or_reuse` runs
``train`` in-process with ``inference.phases.load_split`` replaced by :func:`load_experiment_split`, which
understands ``exp:train=<source>,test=<source>[,train_fraction=f][,test_windows=n][,seed=s]`` and
hands every other spec to :func:`bnsp_pyro.data.load_split`. Sources:

* ``sdd``: the SDD TrajNet split in pixels (``bnsp_pyro.data.sdd``; train/val from the TrajNet train
  files, test = the Y-net TrajNet test set, 2829 samples, with neighbours);
* ``eth_ucy_all``: train/val = the ``*_train`` / ``*_val`` parts of all 8 ETH/UCY sequences (the union
  of the five leave-one-out experiments' train/val folders; same-named files are identical); test = the
  five leave-one-out test sets together (biwi_eth, biwi_hotel, students001/003, crowds_zara01/02). These
  test files are the full sequences whose time-cut parts are in train/val, so ``eth_ucy_all`` is only
  ever tested on by a model trained on *another* dataset.

``train_fraction`` keeps a seeded random subset of the training windows (validation and test untouched);
``test_windows`` keeps a seeded random subset of the test windows (the same subset for every model that
uses the same test source, budget and seed).
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from functools import lru_cache
from pathlib import Path
from unittest import mock

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from bnsp_pyro.data import load_split  # noqa: E402
from bnsp_pyro.data.batch import SceneWindows  # noqa: E402
from bnsp_pyro.data.paths import REPO_ROOT  # noqa: E402
from bnsp_pyro.errors import DataError  # noqa: E402
from benchmarks.provenance import from_repo, repo_relative  # noqa: E402,F401  (re-exported)

RESULTS_DIR = REPO_ROOT / "benchmarks" / "results" / "experiments"
RUNS_DIR = REPO_ROOT / "runs" / "experiments"
EXP_PREFIX = "exp:"
SOURCES = ("sdd", "eth_ucy_all")
ETH_UCY_EXPERIMENTS = ("eth", "hotel", "univ", "zara1", "zara2")

# Training overrides of TrainConfig per budget, and the test-window cap (None = the whole test split).
BUDGETS = {
    "default": {"train": {"test_extras": False}, "test_windows": None},
    "standard": {"train": {"test_extras": False}, "test_windows": 300},
    "quick": {"train": {"phase0_steps": 600, "phase1_steps": 80, "phase2_steps": 100, "eval_every": 20,
                        "checkpoint_every": 20, "test_extras": False},
              "test_windows": 300},
    "smoke": {"train": {"phase0_steps": 6, "phase0_batch_size": 32, "batch_size": 4, "phase1_steps": 2,
                        "phase2_steps": 2, "eval_every": 1, "checkpoint_every": 1, "val_windows": 4,
                        "val_samples": 2, "test_samples": 4, "eval_chunk": 16, "test_extras": False},
              "test_windows": 8},
}


# ---------------------------------------------------------------------------------------------- specs
def exp_spec(train: str, test: str, train_fraction: float = 1.0, test_windows: int | None = None,
             seed: int = 0) -> str:
    """The data spec string of an experiment split set (see the module docstring)."""
    for s in (train, test):
        if s not in SOURCES:
            raise DataError(f"unknown experiment data source {s!r} (choose from {', '.join(SOURCES)})")
    if not 0.0 < train_fraction <= 1.0:
        raise DataError(f"train_fraction must be in (0, 1], got {train_fraction}")
    parts = [f"train={train}", f"test={test}"]
    if train_fraction < 1.0:
        parts.append(f"train_fraction={train_fraction:g}")
    if test_windows is not None:
        parts.append(f"test_windows={int(test_windows)}")
    parts.append(f"seed={int(seed)}")
    return EXP_PREFIX + ",".join(parts)


def parse_exp_spec(spec: str) -> dict:
    """``exp:train=sdd,test=sdd,...`` -> dict (raises DataError naming the bad part)."""
    if not spec.startswith(EXP_PREFIX):
        raise DataError(f"{spec}: not an experiment spec (expected {EXP_PREFIX}train=...,test=...)")
    out = {"train_fraction": 1.0, "test_windows": None, "seed": 0}
    for part in spec[len(EXP_PREFIX):].split(","):
        key, sep, val = part.partition("=")
        if not sep:
            raise DataError(f"{spec}: {part!r} is not key=value")
        if key in ("train", "test"):
            if val not in SOURCES:
                raise DataError(f"{spec}: unknown source {val!r} (choose from {', '.join(SOURCES)})")
            out[key] = val
        elif key == "train_fraction":
            out[key] = float(val)
        elif key in ("test_windows", "seed"):
            out[key] = int(val)
        else:
            raise DataError(f"{spec}: unknown key {key!r}")
    if "train" not in out or "test" not in out:
        raise DataError(f"{spec}: needs train=<source> and test=<source>")
    return out


def _eth_ucy_all(split: str) -> SceneWindows:
    """All of ETH/UCY: the train/val parts of the 8 sequences, or the five leave-one-out test sets."""
    from bnsp_pyro.data.eth_ucy import FRAME_STEP, eth_ucy_root, scene_info
    from bnsp_pyro.data.tracks import read_tracks, scene_name
    from bnsp_pyro.data.windows import make_windows

    root = eth_ucy_root()
    files = {}
    for exp in ETH_UCY_EXPERIMENTS:  # union by file name (same-named files are byte-identical)
        folder = root / exp / split
        found = sorted(folder.glob("*.txt"))
        if not found:
            raise DataError(f"{folder}: no .txt track files")
        for f in found:
            files.setdefault(f.name, f)
    parts = [make_windows(read_tracks(f, frame_step=FRAME_STEP), scene_info(scene_name(f)))
             for _, f in sorted(files.items())]
    return SceneWindows.concat(parts)


@lru_cache(maxsize=8)
def _source_split(source: str, split: str) -> SceneWindows:
    """One split of a source, cached per process (windows are immutable; data efficiency reuses them)."""
    return _eth_ucy_all(split) if source == "eth_ucy_all" else load_split(source, split)


def seeded_subset(windows: SceneWindows, n: int | None = None, fraction: float | None = None,
                  seed: int = 0) -> SceneWindows:
    """A seeded random subset of windows (in their original order): ``n`` of them or a ``fraction``."""
    total = len(windows)
    keep = total if n is None else min(int(n), total)
    if fraction is not None:
        keep = max(int(round(fraction * total)), 1)
    if keep >= total:
        return windows
    g = torch.Generator().manual_seed(seed)
    return windows.index(torch.randperm(total, generator=g)[:keep].sort().values)


def load_experiment_split(spec: str, split: str) -> SceneWindows:
    """``load_split`` for experiment specs (module docstring); other specs go to the shared loader."""
    if not spec.startswith(EXP_PREFIX):
        return load_split(spec, split)
    d = parse_exp_spec(spec)
    if split == "test":
        return seeded_subset(_source_split(d["test"], "test"), n=d["test_windows"], seed=d["seed"])
    w = _source_split(d["train"], split)
    if split == "train" and d["train_fraction"] < 1.0:
        w = seeded_subset(w, fraction=d["train_fraction"], seed=d["seed"])
    return w


# ---------------------------------------------------------------------------------------------- training
def budget_config(budget: str, spec: str, seed: int) -> dict:
    """The TrainConfig fields of an experiment at a budget: ``quick`` and ``smoke`` start from inference.svi's quick
    budget (one goal sampler, a small policy search), the others from its default."""
    from inference.config import BUDGETS as SVI_BUDGETS, merge

    if budget not in BUDGETS:
        raise DataError(f"--budget: unknown {budget!r} (choose from {', '.join(BUDGETS)})")
    base = {k: v for k, v in SVI_BUDGETS["quick"].items() if k != "test_windows"} if budget in ("quick", "smoke") else {}
    return merge({**base, "data": spec, "seed": seed}, BUDGETS[budget]["train"])


def run_name(spec: str, budget: str) -> str:
    d = parse_exp_spec(spec)
    frac = "" if d["train_fraction"] >= 1.0 else f"-frac{d['train_fraction']:g}"
    return f"{d['train']}{frac}-test_{d['test']}-{budget}-s{d['seed']}"


def _finished(run: Path) -> bool:
    return (run / "metrics.json").exists() and (run / "checkpoint.pt").exists()


def train_or_reuse(spec: str, budget: str, seed: int, runs: Path = RUNS_DIR, progress: bool = True,
                   log=print) -> tuple[Path, dict, float]:
    """Train ``inference.svi`` on an experiment spec, or reuse the finished run of the same config.

    Returns:
        (run directory, its metrics.json, training + test wall seconds of the run).
    """
    from inference import phases, svi
    from inference.config import from_dict

    cfg_d = budget_config(budget, spec, seed)
    run = Path(runs) / run_name(spec, budget)
    cfg = from_dict(cfg_d, f"budget {budget}")
    if _finished(run):
        saved = from_dict(json.loads((run / "config.json").read_text()), str(run / "config.json"))
        if saved != cfg:
            raise DataError(f"{run}: holds a finished run with another config; remove it to retrain")
        metrics = json.loads((run / "metrics.json").read_text())
        log(f"reusing the finished run {run}")
        return run, metrics, float(metrics.get("wall_time_s", float("nan")))
    resume = (run / "checkpoint.pt").exists()
    log(f"training {spec} ({budget} budget) into {run}" + (" (resuming)" if resume else ""))
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    with mock.patch.object(phases, "load_split", load_experiment_split):
        metrics = svi.train(cfg, run, resume=resume, progress=progress, log=log)
    return run, metrics, float(metrics["wall_time_s"])


def load_trained(run: Path):
    """(TrainConfig, BNSP, goal function from the history alone) of a finished run."""
    from inference.api import Forecaster
    from inference.goals import model_goals

    fc = Forecaster.load(run)
    return fc.cfg, fc.model, model_goals(fc.sampler, fc.policy, seed=fc.cfg.seed)


# ---------------------------------------------------------------------------------------------- provenance
def commit() -> str:
    from benchmarks.provenance import git_commit

    return git_commit(short=True).removesuffix("-dirty")  # modified files are listed by provenance()


OWN_PATHS = ("benchmarks/experiments", "benchmarks/results/experiments", "tests/test_experiments.py", "Makefile")


def tree_state() -> dict:
    """Uncommitted changes to tracked files other than this package's (others may edit the shared code
    while an experiment runs): their names and the sha1 of their ``git diff HEAD``."""
    import hashlib

    excl = [f":(exclude){p}" for p in OWN_PATHS]
    names = subprocess.run(["git", "diff", "HEAD", "--name-only", "--", ".", *excl], capture_output=True, text=True,
                           cwd=str(REPO_ROOT)).stdout.split()
    diff = subprocess.run(["git", "diff", "HEAD", "--", ".", *excl], capture_output=True, cwd=str(REPO_ROOT)).stdout
    return {"modified_tracked_files": names, "diff_sha1": hashlib.sha1(diff).hexdigest()[:12] if names else None}


def own_code_state() -> dict:
    """This package's own code: the last commit that touched it and whether it has uncommitted changes."""
    last = subprocess.run(["git", "log", "-1", "--format=%h", "--", *OWN_PATHS[:1], OWN_PATHS[2]], capture_output=True,
                          text=True, cwd=str(REPO_ROOT)).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--", "benchmarks/experiments"], capture_output=True,
                           text=True, cwd=str(REPO_ROOT)).stdout.strip()
    return {"last_commit": last, "uncommitted_changes": bool(dirty)}


def machine() -> str:
    from bnsp_pyro.runtime import machine as where

    return f"{where()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}"


def provenance(name: str, budget: str, argv, t0: float) -> dict:
    return {"experiment": name, "budget": budget, "budget_settings": BUDGETS[budget], "commit": commit(),
            "working_tree": tree_state(), "experiments_code": own_code_state(),
            "command": f"python -m benchmarks.experiments.{name} " + " ".join(sys.argv[1:] if argv is None else argv),
            "machine": machine(), "wall_time_s": time.time() - t0,
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def provenance_lines(res: dict) -> list[str]:
    tree = res.get("working_tree") or {}
    dirty = (f"; uncommitted changes to shared files at run time: {', '.join(tree['modified_tracked_files'])} "
             f"(diff sha1 {tree['diff_sha1']})" if tree.get("modified_tracked_files") else "")
    own = res.get("experiments_code") or {}
    code = (f"; benchmarks/experiments code of commit `{own['last_commit']}`"
            + (" plus uncommitted changes" if own.get("uncommitted_changes") else "") if own else "")
    given = " --run " in f" {res['command']} "  # the model is a finished run: the budget trained nothing
    budget = f"budget `{res['budget']}` " + ("(the model is the run given by `--run`, trained under its own config)"
                                             if given else f"({json.dumps(res['budget_settings'])})")
    return [f"- {budget}, commit `{res['commit']}`{code}{dirty}",
            f"- command `{res['command']}`; wall time of this invocation {res['wall_time_s'] / 60:.1f} min ({res['finished']})"
            + (f"; training + test of the runs it used {res['runs_wall_s'] / 60:.1f} min (their metrics.json; a "
               "finished run of the same config is reused, not retrained)" if res.get("runs_wall_s") else ""),
            f"- machine: {res['machine']}"]


def write_outputs(name: str, res: dict, md: str, fig, out: Path = RESULTS_DIR) -> list[Path]:
    """Write ``<name>.json``, ``<name>.md`` and ``<name>.png`` into ``out``; print and return the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{name}.json", out / f"{name}.md", out / f"{name}.png"]
    paths[0].write_text(json.dumps(res, indent=2, default=_json_default))
    paths[1].write_text(md)
    fig.savefig(paths[2], dpi=110)
    plt.close(fig)
    print(md)
    print("wrote " + ", ".join(str(p) for p in paths))
    return paths


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, (np.ndarray, torch.Tensor)):
        return np.asarray(x).tolist()
    if isinstance(x, Path):
        return str(x)
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


# ---------------------------------------------------------------------------------------------- plots
LEGEND_HEADROOM = 1.35  # bar charts: the y range is stretched by this factor to leave the legend room above the bars
def grouped_bars(ax, groups: list[str], series: dict[str, list[float]], ylabel: str, title: str,
                 paper: dict[str, list[float]] | None = None):
    """Bars of several series side by side per group; ``paper`` series are drawn hatched."""
    allser = {**series, **{f"paper: {k}": v for k, v in (paper or {}).items()}}
    n = max(len(allser), 1)
    width = 0.8 / n
    x = np.arange(len(groups))
    for i, (label, vals) in enumerate(allser.items()):
        vals = np.asarray([np.nan if v is None else v for v in vals], float)
        ax.bar(x + (i - (n - 1) / 2) * width, vals, width, label=label,
               hatch="//" if label.startswith("paper") else None, alpha=0.6 if label.startswith("paper") else 1.0)
    ax.set_xticks(x)
    ax.set_xticklabels(groups, rotation=15, ha="right")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.set_ylim(top=ax.get_ylim()[1] * LEGEND_HEADROOM)
    ax.legend(fontsize=7, loc="upper right")


def curves(ax, x, series: dict[str, list[float]], xlabel: str, ylabel: str, title: str):
    """Line plot of several series against ``x`` (markers at the points)."""
    for label, ys in series.items():
        ax.plot(x, ys, marker="o", label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def figure(ncols: int = 1, width: float = 5.0, height: float = 3.6):
    fig, axes = plt.subplots(1, ncols, figsize=(width * ncols, height), constrained_layout=True, squeeze=False)
    return fig, list(axes[0])


def pair(d, digits: int = 2) -> str:
    if d is None:
        return "n/a"
    return f"{d['ade']:.{digits}f}/{d['fde']:.{digits}f}"


@contextmanager
def stage(msg: str):
    """Print a stage and its duration."""
    t0 = time.time()
    print(f"{msg} ...", flush=True)
    yield
    print(f"  {msg}: {time.time() - t0:.0f} s", flush=True)


def parse_common(ap):
    ap.add_argument("--budget", default="quick", choices=list(BUDGETS), help="training/test budget (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", default=str(RUNS_DIR), help="training run directories (default %(default)s)")
    ap.add_argument("--out", default=str(RESULTS_DIR), help="where <name>.{json,md,png} go (default %(default)s)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bars")
    return ap


# ---------------------------------------------------------------------------------------------- scoring
def score_arrays(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Best-of-K ADE/FDE and the ultra-sampling ORACLE (per step, the sample nearest the truth).

    Args:
        pred: float [N, K, F, 2] world units; gt: float [N, F, 2].
    """
    from bnsp_pyro.metrics import ade_fde
    from bnsp_pyro.metrics import per_step_oracle

    pred, gt = np.asarray(pred), np.asarray(gt)
    best = ade_fde(torch.as_tensor(pred), torch.as_tensor(gt))
    ultra = ade_fde(torch.as_tensor(per_step_oracle(pred, gt)), torch.as_tensor(gt))
    return {"ade": float(best["ade"]), "fde": float(best["fde"]), "ade_mean": float(best["ade_mean"]),
            "fde_mean": float(best["fde_mean"]), "agents": int(pred.shape[0]), "K": int(pred.shape[1]),
            "ultra_oracle": {"ade": float(ultra["ade"]), "fde": float(ultra["fde"])}}


def score_npz(path: Path) -> dict:
    """:func:`score_arrays` of a ``predictions.npz`` (the file outside checks read)."""
    from bnsp_pyro.predictions import load_predictions

    p = load_predictions(path)
    return {**score_arrays(p.pred, p.gt), "units": p.meta.get("units"), "file": repo_relative(path)}


def cv_baseline(windows: SceneWindows) -> dict:
    """Constant velocity (K = 1) on the same windows, world units."""
    from bnsp_pyro.predictions import from_windows
    from inference.forecast import constant_velocity

    arr = from_windows(windows, constant_velocity(windows.world), layout="WAK")  # [W, A, 1, F, 2]
    return score_arrays(arr["pred"].numpy(), arr["gt"].numpy())


EXPERIMENTS = ("cross_scene", "simulation", "data_efficiency", "ablations")
TITLES = {"cross_scene": "Cross-scene (Table 5)", "simulation": "High-density simulation (Figs. col_rate, col_number)",
          "data_efficiency": "Data efficiency (Table 8)", "ablations": "Ablations (Table 9)"}


def write_summary(out: Path = RESULTS_DIR) -> Path:
    """``README.md`` of the results folder: each finished experiment's provenance and its one-line
    comparisons with the paper (read back from the ``<name>.json`` files)."""
    out = Path(out)
    lines = ["# The paper's experiments: results against the paper's claims", "",
             "Written by every `python -m benchmarks.experiments.<name>` run from the `<name>.json` files present; "
             "tables and plots are in `<name>.md` / `<name>.png`.", ""]
    for name in EXPERIMENTS:
        path = out / f"{name}.json"
        if not path.exists():
            lines += [f"## {TITLES[name]}", "", "not run yet", ""]
            continue
        res = json.loads(path.read_text())
        lines += [f"## {TITLES[name]} ([table]({name}.md), [plot]({name}.png))", "", *provenance_lines(res), ""]
        lines += [f"- {c}" for c in res.get("claims", [])] + [""]
    others = sorted(d.name for d in out.iterdir() if d.is_dir() and any(d.glob("*.json")))
    if others:
        lines += ["Results of other budgets (same commands with `--budget NAME --out <this folder>/NAME`): "
                  + ", ".join(f"[{d}]({d}/README.md)" for d in others), ""]
    path = out / "README.md"
    path.write_text("\n".join(lines))
    print(f"wrote {path}")
    return path


def per_agent_ade(pred: np.ndarray, gt: np.ndarray) -> dict:
    """Per-agent best-of-K ADE and ultra-sampling (ORACLE) ADE, float [N] each (world units)."""
    from bnsp_pyro.metrics import ade_fde
    from bnsp_pyro.metrics import per_step_oracle

    pred, gt = np.asarray(pred), np.asarray(gt)
    best = ade_fde(torch.as_tensor(pred), torch.as_tensor(gt))["ade_per_agent"].numpy()
    ultra = ade_fde(torch.as_tensor(per_step_oracle(pred, gt)), torch.as_tensor(gt))["ade_per_agent"].numpy()
    return {"best": best, "ultra": ultra}


def paired(a: np.ndarray, b: np.ndarray, cluster: np.ndarray | None = None) -> dict:
    """Mean per-agent change ``b - a`` of the same agents and its standard error (N >= 2): the block bootstrap's
    (:func:`bnsp_pyro.metrics.cluster_bootstrap_se`) over ``cluster`` [N] (e.g. :func:`window_blocks`), else as if the
    agents were independent."""
    from bnsp_pyro.metrics import cluster_bootstrap_se

    d = np.asarray(b, float) - np.asarray(a, float)
    if cluster is not None:
        return {"diff": float(d.mean()), "se": float(cluster_bootstrap_se(d, np.asarray(cluster), 2000))}
    return {"diff": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")}


def window_blocks(windows) -> np.ndarray:
    """int64 [W] the time block of each window of a :class:`bnsp_pyro.data.batch.SceneWindows`
    (:func:`bnsp_pyro.metrics.time_blocks` of its scene and first frame): overlapping windows share their people,
    so paired changes resample whole blocks."""
    from bnsp_pyro.metrics import time_blocks

    return time_blocks(windows.scene_idx.numpy(), windows.frames[:, 0].numpy())


NOISE_SE = 2.0  # a change counts only beyond 2 standard errors of the paired per-agent difference


def verdict(change: dict, want_lower: bool = True) -> str:
    """"better" / "worse" / "no measurable change" for a :func:`paired` change (lower is better)."""
    if not np.isfinite(change["se"]) or abs(change["diff"]) <= NOISE_SE * change["se"]:
        return "no measurable change"
    return "better" if (change["diff"] < 0) == want_lower else "worse"


def change_text(change: dict, unit: str) -> str:
    d = 3 if unit == "px" else 4  # metres: a tenth of a millimetre
    return f"{change['diff']:+.{d}f} {unit} +- {change['se']:.{d}f} (paired SE)"


def check_same_agents(*paths: Path) -> None:
    """Raise DataError unless every ``predictions.npz`` holds the same agents in the same order (paired tests)."""
    from bnsp_pyro.predictions import load_predictions

    keys = []
    for path in paths:
        p = load_predictions(path)
        keys.append((list(map(str, p.scene)), np.asarray(p.frame).tolist(), np.asarray(p.agent_id).tolist()))
    for path, k in zip(paths[1:], keys[1:]):
        if k != keys[0]:
            raise DataError(f"{path}: holds other agents than {paths[0]}; the paired comparison needs the same test windows")
