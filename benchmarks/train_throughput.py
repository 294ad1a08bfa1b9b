"""Training throughput of both SVI phases, and peak resident memory, per dataset and batch size.

``python -m benchmarks.train_throughput [--data synthetic eth_ucy:zara1] [--steps 5] [--batch-sizes 16 32 64]``

The default run (2 datasets x 3 batch sizes x 5 + 1 steps per phase) takes ~3-4 min on 2 busy cores.

Each (data, batch size) runs in its own subprocess, so ``ru_maxrss`` (the peak resident set of that
process) belongs to that configuration alone; the delta is the peak minus the resident set after
imports, data loading and model construction, i.e. what training itself adds. A configuration:

* phase 1: ``steps`` SVI steps (``Trace_ELBO``, ``ClippedAdam`` as in :func:`inference.fit.fit`) of
  the free-running rollout, alternating ``goal`` / ``collision_env`` as Algorithm 1, on batches of
  ``batch_size`` training windows (seeded permutation); one untimed warm-up step first.
* phase 2: ``steps`` SVI steps of the residual CVAE pair on ``teacher_forced`` residuals of the same
  batches (the teacher-forcing pass is timed separately; ``inference.svi`` runs it once per split).

Throughput is in agent-windows per second: *rolled* agents (every real agent of a window is rolled
out and enters the ELBO's rollout) and *scored* agents (present in all 20 frames; the only ones whose
residuals phase 2 fits). Results go to ``benchmarks/results/train_throughput/train_throughput.json`` with the commit,
the machine and the command.

Torch runs with ``--threads`` intra-op threads (default 1): on a shared 2-core machine two threads
make each small LSTM call ~100x slower (spin-waiting against the other load).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.provenance import git_commit

RESULTS = Path(__file__).resolve().parent / "results" / "train_throughput" / "train_throughput.json"
REPO = Path(__file__).resolve().parent.parent
DEFAULT_DATA = ("synthetic", "eth_ucy:zara1")
DEFAULT_BATCH_SIZES = (16, 32, 64)
WARMUP_STEPS = 1
WORKER_TIMEOUT_S = 600


def _maxrss_mib() -> float:
    """Peak resident set of this process, MiB (Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def worker(data: str, batch_size: int, steps: int, threads: int, seed: int) -> dict:
    """Time one configuration in this process (see the module docstring)."""
    import pyro
    import torch
    from pyro.infer import SVI, Trace_ELBO

    from bnsp_pyro.data import load_split
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.config import TrainConfig
    from models.bnsp import BNSP, rollout_batch
    from models.residual import residual_guide, residual_model, teacher_forced

    warnings.filterwarnings("ignore", message=".*requires_grad=False.*")
    torch.set_num_threads(threads)
    tc = TrainConfig()
    t0 = time.perf_counter()
    win = load_split(data, "train")
    grid = grid_for_scenes(win.scenes, tc.model.physics)
    load_s = time.perf_counter() - t0
    model = BNSP(tc.model)
    pyro.set_rng_seed(seed)
    perm = torch.randperm(len(win), generator=torch.Generator().manual_seed(seed))
    n_batches = WARMUP_STEPS + steps
    reps = -(-n_batches * batch_size // len(win))  # epochs needed
    perm = perm.repeat(reps)
    idx = [perm[k * batch_size:(k + 1) * batch_size] for k in range(n_batches)]
    batches = [win.index(i) for i in idx]
    rss_base = _maxrss_mib()

    def phase(svi_step, make, groups):
        items = [make(b) for b in batches]
        times = []
        for k, item in enumerate(items):
            if groups:
                model.train_only(*groups[k % len(groups)])
            t = time.perf_counter()
            loss = svi_step(item)
            times.append(time.perf_counter() - t)
            if not torch.isfinite(torch.tensor(loss)):
                raise FloatingPointError(f"{data}: non-finite ELBO at step {k}")
        return times[WARMUP_STEPS:]

    # phase 1
    pyro.clear_param_store()
    svi1 = SVI(model.model, model.guide, pyro.optim.ClippedAdam({"lr": tc.lr_phase1, "clip_norm": 10.0}),
               loss=Trace_ELBO())
    t1 = phase(svi1.step, lambda b: rollout_batch(b, grid, num_windows=len(win)), [("goal",), ("collision_env",)])
    rss_p1 = _maxrss_mib()
    # phase 2 (teacher forcing timed on its own)
    t = time.perf_counter()
    res = [teacher_forced(model, b, grid) for b in batches]
    tf_s = (time.perf_counter() - t) / len(batches)
    it = iter(res)
    model.train_only("cvae")
    pyro.clear_param_store()
    svi2 = SVI(lambda d: residual_model(model, d), lambda d: residual_guide(model, d),
               pyro.optim.ClippedAdam({"lr": tc.lr_phase2, "clip_norm": 10.0}), loss=Trace_ELBO())
    t2 = phase(svi2.step, lambda b: next(it), None)
    rss_end = _maxrss_mib()

    timed = batches[WARMUP_STEPS:]
    rolled = sum(int(b.rolled.sum()) for b in timed)
    scored = sum(int(b.scored.sum()) for b in timed)
    slots = sum(b.rolled.numel() for b in timed)

    def rates(times):
        s = sum(times)
        return {"step_s_mean": s / len(times), "step_s_min": min(times), "rolled_agents_per_s": rolled / s,
                "scored_agents_per_s": scored / s, "windows_per_s": len(timed) * batch_size / s}

    return {
        "data": data, "batch_size": batch_size, "steps": steps, "threads": threads,
        "train_windows": len(win), "mean_rolled_per_batch": rolled / len(timed),
        "mean_scored_per_batch": scored / len(timed), "mean_agent_slots_per_batch": slots / len(timed),
        "phase1": rates(t1), "phase2": {**rates(t2), "teacher_forced_s_per_batch": tf_s},
        "load_s": load_s,
        "maxrss_mib": {"after_load": rss_base, "after_phase1": rss_p1, "peak": rss_end,
                       "delta_training": rss_end - rss_base, "delta_phase1": rss_p1 - rss_base},
    }


def _table(rows: list[dict]) -> str:
    head = (f"{'data':16s} {'batch':>5s} {'agents':>7s} | {'p1 s/step':>9s} {'p1 rolled/s':>11s} "
            f"{'p1 scored/s':>11s} | {'p2 s/step':>9s} {'p2 rolled/s':>11s} {'p2 scored/s':>11s} | "
            f"{'maxrss MiB':>10s} {'delta':>7s}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['data']:16s} {r['batch_size']:5d}  error: {r['error']}")
            continue
        p1, p2, m = r["phase1"], r["phase2"], r["maxrss_mib"]
        lines.append(f"{r['data']:16s} {r['batch_size']:5d} {r['mean_rolled_per_batch']:7.0f} | "
                     f"{p1['step_s_mean']:9.3f} {p1['rolled_agents_per_s']:11.1f} {p1['scored_agents_per_s']:11.1f} | "
                     f"{p2['step_s_mean']:9.3f} {p2['rolled_agents_per_s']:11.1f} {p2['scored_agents_per_s']:11.1f} | "
                     f"{m['peak']:10.0f} {m['delta_training']:7.0f}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.train_throughput", description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", default=list(DEFAULT_DATA), help="data specs (train split)")
    ap.add_argument("--steps", type=int, default=5, help="timed SVI steps per phase (after 1 warm-up)")
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=list(DEFAULT_BATCH_SIZES))
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads in each worker")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON file written")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.data[0], args.batch_sizes[0], args.steps, args.threads, args.seed)))
        return {}

    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads), "MKL_NUM_THREADS": str(args.threads)}
    rows = []
    t_all = time.perf_counter()
    for data in args.data:
        for bs in args.batch_sizes:
            cmd = [sys.executable, "-m", "benchmarks.train_throughput", "--worker", "--data", data,
                   "--batch-sizes", str(bs), "--steps", str(args.steps), "--threads", str(args.threads),
                   "--seed", str(args.seed)]
            print(f"running {data} batch {bs} ...", file=sys.stderr, flush=True)
            proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=WORKER_TIMEOUT_S)
            if proc.returncode != 0:
                last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
                rows.append({"data": data, "batch_size": bs, "error": last})
                continue
            rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    import torch

    result = {
        "benchmark": "train_throughput",
        "commit": git_commit(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m benchmarks.train_throughput " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": {"nproc": os.cpu_count(), "platform": platform.platform(), "processor": platform.processor(),
                    "python": platform.python_version(), "torch": torch.__version__,
                    "torch_threads": args.threads, "loadavg_1min_at_end": os.getloadavg()[0]},
        "units": {"throughput": "agent-windows per second", "memory": "MiB (ru_maxrss, per subprocess)"},
        "wall_s": time.perf_counter() - t_all,
        "configs": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(_table(rows))
    print(f"wrote {args.out} ({result['wall_s']:.0f} s)")
    return result


if __name__ == "__main__":
    main()
