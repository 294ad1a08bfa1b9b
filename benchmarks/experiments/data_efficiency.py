"""Data efficiency (paper Sec. 4.6, Table 8): train on 25%, 50% and 100% of the SDD training windows.

``python -m benchmarks.experiments.data_efficiency [--budget quick] [--fractions 0.25,0.5,1]``
(``make exp-data-efficiency``).

Each fraction is a seeded random subset of the SDD training windows (validation split and test windows
untouched; the same seeded test subset for every fraction); all three models are trained with the same
budget (the same number of SVI steps, so a smaller training set is seen for more epochs). The 100% model
is the budget's SDD model shared with the other experiments. Metrics: best-of-20 ADE/FDE with the model's
own goals (our protocol), and ultra-sampling (per step, the sample nearest the truth: an ORACLE), the
protocol of the paper's Table 8.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from bnsp_pyro.errors import DataError, cli_errors
from benchmarks.experiments import common
from benchmarks.provenance import from_repo

PAPER_FRACTIONS = (0.25, 0.5, 1.0)
# Paper Table 8 (SDD, ultra-sampling, px): fraction -> (ADE, FDE).
PAPER = {"BNSP-SFM": {1.0: (1.52, 1.37), 0.5: (1.89, 1.80), 0.25: (2.01, 2.00)},
         "NSP-SFM": {1.0: (1.78, 3.44), 0.5: (2.03, 4.15), 0.25: (2.10, 4.32)},
         "S-CSR": {1.0: (2.77, 3.45), 0.5: (3.78, 5.09), 0.25: (4.60, 6.44)}}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.experiments.data_efficiency",
                                 description=__doc__.split("\n")[0])
    common.parse_common(ap)
    ap.add_argument("--fractions", default=",".join(f"{f:g}" for f in PAPER_FRACTIONS),
                    help="comma list of training fractions in (0, 1] (default %(default)s)")
    args = ap.parse_args(argv)
    try:
        args.fractions = sorted({float(x) for x in args.fractions.split(",") if x.strip()})
    except ValueError:
        raise DataError(f"--fractions: expected a comma list of numbers, got {args.fractions!r}") from None
    if not args.fractions or not all(0 < f <= 1 for f in args.fractions):
        raise DataError("--fractions: every fraction must be in (0, 1]")
    return args


def paired_changes(rows: list[dict]) -> dict:
    """Per-agent ADE change of each fraction against the largest one (the same test agents, in the same
    order in every run's predictions.npz), with block-bootstrap standard errors (:func:`inference.evaluate.block_ids`)."""
    from bnsp_pyro.predictions import load_predictions
    from inference.evaluate import block_ids

    common.check_same_agents(*[from_repo(r["file"]) for r in rows])
    per, blocks = {}, {}
    for r in rows:
        p = load_predictions(from_repo(r["file"]))
        per[r["fraction"]] = common.per_agent_ade(p.pred, p.gt)
        blocks[r["fraction"]] = block_ids(p)
    ref = max(per)
    out = {}
    for f in sorted(per):
        if f == ref:
            continue
        best = common.paired(per[ref]["best"], per[f]["best"], blocks[ref])
        ultra = common.paired(per[ref]["ultra"], per[f]["ultra"], blocks[ref])
        out[f"{ref:g} -> {f:g}"] = {"best_of_20": {**best, "verdict": common.verdict(best)},
                                    "ultra_oracle": {**ultra, "verdict": common.verdict(ultra)}}
    return out


def claims(rows: list[dict], changes: dict) -> list[str]:
    by = {r["fraction"]: r for r in rows}
    out = []
    p = PAPER["BNSP-SFM"]
    if 1.0 in by and 0.25 in by:
        full, quarter = by[1.0], by[0.25]
        c = changes["1 -> 0.25"]
        loss_u = quarter["ultra_oracle"]["ade"] / full["ultra_oracle"]["ade"] - 1
        paper_loss = p[0.25][0] / p[1.0][0] - 1
        out.append(f"Paper: BNSP-SFM degrades gracefully, 100% -> 25% of the data costs {100 * paper_loss:.0f}% "
                   f"ultra-sampling ADE ({p[1.0][0]} -> {p[0.25][0]} px). Ours: {full['ultra_oracle']['ade']:.2f} -> "
                   f"{quarter['ultra_oracle']['ade']:.2f} px ({100 * loss_u:+.0f}%, "
                   f"{common.change_text(c['ultra_oracle'], 'px')}), best-of-20 {full['ade']:.2f} -> {quarter['ade']:.2f} px "
                   f"({common.change_text(c['best_of_20'], 'px')}): "
                   + ("holds (no larger a loss than the paper's)." if loss_u <= paper_loss else
                      "does NOT hold (a larger loss than the paper's)."))
    worse = [k for k, c in changes.items() if c["best_of_20"]["verdict"] == "worse"]
    out.append("Paper: less data gives a worse error at every step (1.52 -> 1.89 -> 2.01 px). Ours, best-of-20 ADE by "
               "fraction " + ", ".join(f"{r['fraction']:g}: {r['ade']:.2f}" for r in rows) + "; measurably worse "
               f"(beyond {common.NOISE_SE:g} paired SEs) for: " + (", ".join(worse) if worse else "none")
               + (": holds." if len(worse) == len(changes) else ": does NOT hold at this budget."))
    out.append("Paper: BNSP-SFM degrades less than NSP-SFM and S-CSR; those are not run here.")
    return out


def markdown(res: dict) -> str:
    rows = res["rows"]
    lines = ["# Data efficiency (paper Table 8, SDD)", "", *common.provenance_lines(res),
             f"- seeded subsets of the SDD training windows, the same budget for every fraction; "
             f"{rows[0]['agents']} test agents (a seeded subset of {res['test_windows']} SDD test windows), pixels",
             "- best-of-20 with the model's own goals (our protocol); ultra-sampling = per-step nearest sample, an "
             "ORACLE (the paper's Table 8 protocol)", "",
             "| training data | train windows | best-of-20 ADE/FDE | ultra-sampling ORACLE | paper BNSP-SFM (ultra) | "
             "paper NSP-SFM | paper S-CSR | train+test min |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = r["fraction"]
        pp = {k: PAPER[k].get(f) for k in PAPER}
        fmt = lambda v: "n/a" if v is None else f"{v[0]}/{v[1]}"  # noqa: E731
        lines.append(f"| {100 * f:g}% | {r['train_windows']} | **{common.pair(r)}** | {common.pair(r['ultra_oracle'])} | "
                     f"{fmt(pp['BNSP-SFM'])} | {fmt(pp['NSP-SFM'])} | {fmt(pp['S-CSR'])} | {r['wall_s'] / 60:.1f} |")
    lines += ["", "## Against the paper", ""] + [f"- {c}" for c in res["claims"]]
    lines += ["", "Runs: " + ", ".join(f"{100 * r['fraction']:g}%: `{r['run']}`" for r in rows)]
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> dict:
    import torch

    args = parse_args(argv)
    t0 = time.time()
    torch.set_num_threads(1)
    cap = common.BUDGETS[args.budget]["test_windows"]
    rows = []
    for i, f in enumerate(args.fractions):
        spec = common.exp_spec("sdd", "sdd", train_fraction=f, test_windows=cap, seed=args.seed)
        print(f"[{i + 1}/{len(args.fractions)}] {100 * f:g}% of the SDD training windows", flush=True)
        run, metrics, wall = common.train_or_reuse(spec, args.budget, args.seed, Path(args.runs),
                                                    progress=not args.no_progress)
        sc = common.score_npz(run / "predictions.npz")
        n_train = len(common.load_experiment_split(spec, "train"))
        rows.append({"fraction": f, "spec": spec, "run": common.repo_relative(run), "train_windows": n_train, "wall_s": wall, **sc})
        print(f"  {100 * f:g}%: {common.pair(sc)} px (ultra-sampling ORACLE {common.pair(sc['ultra_oracle'])})", flush=True)
    test_w = len(common.load_experiment_split(rows[0]["spec"], "test"))
    res = {**common.provenance("data_efficiency", args.budget, argv, t0), "rows": rows, "test_windows": test_w,
           "runs_wall_s": sum(r["wall_s"] for r in rows),
           "paper": {k: {str(f): v for f, v in d.items()} for k, d in PAPER.items()}}
    res["paired_changes"] = paired_changes(rows)
    res["claims"] = claims(rows, res["paired_changes"])
    fig, (ax1, ax2) = common.figure(2)
    x = [100 * r["fraction"] for r in rows]
    common.curves(ax1, x, {"ours ADE": [r["ade"] for r in rows], "ours FDE": [r["fde"] for r in rows]},
                  "training data (%)", "best-of-20 error (px)", "best-of-20 (model goals)")
    paper_x = [100 * f for f in sorted(PAPER["BNSP-SFM"])]
    common.curves(ax2, x, {"ours ADE (ultra ORACLE)": [r["ultra_oracle"]["ade"] for r in rows],
                           "ours FDE (ultra ORACLE)": [r["ultra_oracle"]["fde"] for r in rows]},
                  "training data (%)", "ultra-sampling error (px)", "ultra-sampling ORACLE vs paper")
    for k, style in (("BNSP-SFM", "k--"), ("NSP-SFM", "k:")):
        ax2.plot(paper_x, [PAPER[k][f][0] for f in sorted(PAPER[k])], style, label=f"paper {k} ADE")
    ax2.legend(fontsize=7)
    common.write_outputs("data_efficiency", res, markdown(res), fig, Path(args.out))
    common.write_summary(Path(args.out))
    return res


if __name__ == "__main__":
    main()
