"""How noisy each split's observed tracks are, and which initial-velocity window the history rule picks.

``python -m benchmarks.velocity_backtest [--specs eth_ucy:eth,...] [--windows 1,2,4] [--out DIR]``

For every data spec and split (train, val, test) this reports :func:`inference.forecast.history_backtest`: the mean
error (world units) of predicting each fully observed history's last two positions from one and two steps before
with the mean velocity of the last n steps, for each window n, and the n it picks
(:func:`inference.policy.history_velocity_window`, what the forecast policy's history rule forecasts a
split with). It reads the observed histories only.

As a check of the rule **against the future** (analysis only, never used by a forecast), it also gives, per split,
the error of a constant-velocity extrapolation over the first six future steps from the last observed position with
each window's velocity (mean over the scored agents), and the n that would have been best there.

Writes ``OUT/velocity_backtest.json`` and ``OUT/velocity_backtest.md`` (default OUT ``benchmarks/results/velocity_backtest``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.runtime import machine

SPECS = ("eth_ucy:eth", "eth_ucy:hotel", "eth_ucy:univ", "eth_ucy:zara1", "eth_ucy:zara2", "sdd", "sdd:nsp")
SPLITS = ("train", "val", "test")
FUTURE_STEPS = 6  # the future check: the first six steps, where the initial velocity matters most


def future_check(windows, choices) -> dict[int, float]:
    """ANALYSIS ONLY (reads the future): mean error over the first :data:`FUTURE_STEPS` future steps of a
    constant-velocity extrapolation from the last observed position with each window's velocity (scored agents)."""
    x = windows.world[windows.scored].double()  # [N, T, 2]
    last = x[:, H_OBS - 1]
    k = torch.arange(1, FUTURE_STEPS + 1, dtype=x.dtype)[None, :, None]
    out = {}
    for n in choices:
        v = (last - x[:, H_OBS - 1 - n]) / n
        out[int(n)] = float((last[:, None] + k * v[:, None] - x[:, H_OBS:H_OBS + FUTURE_STEPS]).norm(dim=-1).mean())
    return out


def run(specs, choices) -> dict:
    from inference.policy import history_velocity_window

    rows = []
    for spec in specs:
        for split in SPLITS:
            w = load_split(spec, split)
            if len(w) == 0:
                raise DataError(f"{spec}: the {split} split has no windows")
            n, scores = history_velocity_window(w, choices)
            fut = future_check(w, choices)
            rows.append({"spec": spec, "split": split, "units": w.scenes[0].unit, "windows": len(w),
                         "backtest": {str(k): v for k, v in scores.items()}, "picked": n,
                         "future_cv6 (analysis only)": {str(k): v for k, v in fut.items()},
                         "future_best (analysis only)": min(fut, key=fut.get)})
            print(f"{spec} {split}: backtest " + ", ".join(f"n={k}: {v:.4f}" for k, v in scores.items())
                  + f" -> n = {n}; future check best n = {rows[-1]['future_best (analysis only)']}", flush=True)
    return {"rows": rows, "windows": list(choices)}


def markdown(res: dict) -> str:
    ns = res["windows"]
    lines = ["# Initial-velocity window from the observed histories (the history rule of the forecast policy)", "",
             f"- {res['command']}; commit `{res['commit']}`; {res['machine']}; {res['elapsed_s'] / 60:.1f} min",
             "- backtest: mean error (world units) of predicting each fully observed history's last two positions "
             "from one and two steps before with the mean velocity of the last n observed steps "
             "(`inference.forecast.history_backtest`; observed positions only); **picked**: the n a forecast of that "
             "split uses",
             f"- future check (ANALYSIS ONLY, reads the future, never used by a forecast): error of a constant-velocity "
             f"extrapolation over the first {FUTURE_STEPS} future steps with each window's velocity, scored agents", "",
             "| data | split | windows | " + " | ".join(f"backtest n={n}" for n in ns) + " | picked | "
             + " | ".join(f"future n={n}" for n in ns) + " | future best |",
             "|---|---|---|" + "---|" * (2 * len(ns) + 2)]
    for r in res["rows"]:
        lines.append(f"| {r['spec']} | {r['split']} | {r['windows']} | "
                     + " | ".join(f"{r['backtest'][str(n)]:.4f}" for n in ns) + f" | **{r['picked']}** | "
                     + " | ".join(f"{r['future_cv6 (analysis only)'][str(n)]:.4f}" for n in ns)
                     + f" | {r['future_best (analysis only)']} |")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.velocity_backtest", description=__doc__.split("\n")[0])
    ap.add_argument("--specs", default=",".join(SPECS), help="comma-separated data specs")
    ap.add_argument("--windows", default="1,2,4", help="initial-velocity windows n to compare (default 1,2,4)")
    ap.add_argument("--out", default="benchmarks/results/velocity_backtest")
    return ap.parse_args(argv)


@cli_errors
def main(argv=None) -> dict:
    import sys

    args = parse_args(argv)
    specs = [s for s in args.specs.split(",") if s]
    if not specs:
        raise DataError("--specs: name at least one data spec")
    from inference.policy import check_velocity_steps

    try:
        windows = [int(n) for n in args.windows.split(",")]
    except ValueError:
        raise DataError(f"--windows: expected comma-separated integers, got {args.windows!r}") from None
    choices = tuple(check_velocity_steps(n, "--windows") for n in windows)
    t0 = time.time()
    try:
        res = run(specs, choices)
    except ValueError as err:  # a window too long for the backtest, or a split without a whole history
        raise DataError(f"--windows: {err}") from None
    from benchmarks.provenance import git_commit

    commit = git_commit(short=True)
    res.update(command="`" + " ".join(["python -m benchmarks.velocity_backtest", *(sys.argv[1:] if argv is None else argv)])
               + "`", commit=commit, machine=machine(), elapsed_s=time.time() - t0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "velocity_backtest.json").write_text(json.dumps(res, indent=2))
    (out / "velocity_backtest.md").write_text(markdown(res))
    print(f"wrote {out / 'velocity_backtest.json'}, {out / 'velocity_backtest.md'}")
    return res


if __name__ == "__main__":
    main()
