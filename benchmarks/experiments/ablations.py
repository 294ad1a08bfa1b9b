"""Ablations (paper Sec. 4.7, Table 9): the collision and environment terms, the aleatoric and the epistemic part.

``python -m benchmarks.experiments.ablations [--budget quick]`` (``make exp-ablations``), or
``python -m benchmarks.experiments.ablations --run RUN [--out DIR]``: the same switches on a finished run of
``python -m inference.svi`` (any data), on its whole test split; written to ``RUN/ablations/`` by default.

**Test-time switches on one trained model** (the budget's SDD model, shared with the other experiments),
not retrained variants: the paper retrains each column; with our budget we switch parts off at prediction
time, which measures what each part contributes to *this* model's forecasts. The switches wrap the
forecast (``models/bnsp.py`` is untouched):

* no collision term: every ``k_col_t`` site is set to 0 (F_col = 0);
* no environment term: ``k_env`` = 0 (F_env = 0);
* no aleatoric part: every ``k_goal_t``, ``k_col_t`` and ``k_env`` takes the mean of its guide distribution
  instead of a draw (:class:`CoefficientSwitch`, a Pyro messenger), so the forces are deterministic given
  the goal;
* no epistemic part: no residual (``residual=False``, phase-1 physics only).

Each single switch is also scored on the metric its part exists for (:func:`part_metrics`, paired against the
full model): the collision term on the joint-sample collision rate (of all pairs, and of the pairs apart at the
last observed step, which the forces can still keep apart), the environment term on the fraction of
predicted positions off the walkable map, the aleatoric and epistemic parts on cov95 and the KDE NLL.

Every variant uses the identical K = 20 goals per agent (drawn once from the model's goal sampler, from the
history alone), predicted neighbours and the same seed, so differences are the switch's alone. Metrics:
best-of-20 ADE/FDE (our protocol), and ultra-sampling (per step, the sample nearest the truth: an ORACLE)
because the paper's Table 9 columns with uncertainty (2.32/2.66 and 1.52/1.37 px) are ultra-sampling numbers.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from pyro.poutine.messenger import Messenger

from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.obstacles import grid_for_scenes
from bnsp_pyro.predictions import from_windows
from benchmarks.experiments import common
from inference.forecast import draw_goals, forecast
from models import sites as S

COEFFICIENTS = (S.K_GOAL, S.K_COL, S.K_ENV)
# Paper Table 9 (SDD, px): (F_att, F_eva, F_env, aleatoric, epistemic) -> BNSP-SFM ADE/FDE.
PAPER = {"goal force only, no uncertainty": (6.52, 10.57), "all forces, no uncertainty": (6.46, 10.49),
         "all forces + aleatoric": (2.32, 2.66), "full (all forces + aleatoric + epistemic)": (1.52, 1.37)}
# name -> (zeroed coefficients, coefficients at their means, residual)
VARIANTS = {
    "full (all forces + aleatoric + epistemic)": ((), (), True),
    "no collision term": ((S.K_COL,), (), True),
    "no environment term": ((S.K_ENV,), (), True),
    "no aleatoric part (coefficients at their means)": ((), COEFFICIENTS, True),
    "no epistemic part (no residual)": ((), (), False),
    "all forces + aleatoric": ((), (), False),
    "all forces, no uncertainty": ((), COEFFICIENTS, False),
    "goal force only, no uncertainty": ((S.K_COL, S.K_ENV), COEFFICIENTS, False),
}
PAPER_COLUMNS = ("goal force only, no uncertainty", "all forces, no uncertainty", "all forces + aleatoric",
                 "full (all forces + aleatoric + epistemic)")


def coefficient_of(site: str) -> str | None:
    """``k_goal_3`` -> ``k_goal``, ``k_env`` -> ``k_env``, anything else -> None."""
    if site == S.K_ENV:
        return S.K_ENV
    base, _, t = site.rpartition("_")
    return base if base in (S.K_GOAL, S.K_COL) and t.isdigit() else None


class CoefficientSwitch(Messenger):
    """Replace the sampled value of coefficient sites: 0 for ``zero``, the distribution's mean for ``mean``.

    Zeroing wins over the mean. Used around a forecast, it acts on the guide's draws (which drive the
    rollout). It sits below the handlers the forecast enters itself, so Pyro processes it after them: a
    ``k_env`` fixed by ``poutine.condition`` inside the forecast is overridden too.
    """

    def __init__(self, zero=(), mean=()):
        super().__init__()
        self.zero, self.mean = set(zero), set(mean)
        unknown = (self.zero | self.mean) - set(COEFFICIENTS)
        if unknown:
            raise ValueError(f"CoefficientSwitch: unknown coefficients {sorted(unknown)} (choose from {COEFFICIENTS})")
        self.hits = {c: 0 for c in COEFFICIENTS}

    def _pyro_sample(self, msg):
        c = coefficient_of(msg["name"])
        if c is None or (c not in self.zero and c not in self.mean):
            return
        mean = msg["fn"].mean
        msg["value"] = torch.zeros_like(mean) if c in self.zero else mean
        self.hits[c] += 1


# Each single switch is also scored on the metric its part exists for (issue 37), beside best-of-20 ADE.
PART_METRIC = {"no collision term": "collision", "no environment term": "off_map",
               "no aleatoric part (coefficients at their means)": "calibration",
               "no epistemic part (no residual)": "calibration"}


def _off_map(windows, pred_world: np.ndarray, rows: np.ndarray) -> np.ndarray | None:
    """Per scored agent: the fraction of her K x F predicted positions on a non-walkable pixel of her scene's map
    (or outside its image); None when a scene has no map."""
    out = np.zeros(len(rows))
    for si, info in enumerate(windows.scenes):
        here = windows.scene_idx.numpy()[rows[:, 0]] == si
        if not here.any():
            continue
        if info.walkable is None:
            return None
        walk = np.asarray(info.walkable) != 0
        px = np.asarray(info.transform.to_model(pred_world[here]))  # [n, K, F, 2] model frame (x, y)
        c, r = np.floor(px[..., 0]).astype(np.int64), np.floor(px[..., 1]).astype(np.int64)
        inside = (r >= 0) & (r < walk.shape[0]) & (c >= 0) & (c < walk.shape[1])
        on = np.zeros(c.shape, bool)
        on[inside] = walk[r[inside], c[inside]]
        out[here] = (~on).mean((1, 2))
    return out


def part_metrics(windows, pred: torch.Tensor) -> tuple[dict, dict]:
    """Each part's own metric of one forecast of ``windows`` (its scored agents), and the per-unit values that pair
    two forecasts of the same agents.

    * ``collision``: the joint-sample collision rate (sample k of every scored agent of a window together; discs
      of the scene's collision radius), per window averaged over the K samples;
    * ``collision_apart``: the same over the pairs apart at the last observed step only (a pair overlapping there has
      collided before the forecast starts: :func:`bnsp_pyro.metrics.collision_rate` with ``start``);
    * ``off_map``: the fraction of predicted positions on non-walkable pixels of the scene's map, per agent (None
      without maps);
    * ``cov95``: the fraction of true positions inside the 95% Gaussian central predictive region, per agent;
    * ``nll``: the KDE negative log-likelihood of the truth (nats), per agent.

    Args:
        pred: float [K, W, A, F, 2] world units (:func:`inference.forecast.forecast`).

    Returns:
        (scalars, per-unit arrays: ``collision`` [W] (NaN below two agents), the others [N]).
    """
    from bnsp_pyro.metrics import central_region_coverage, collision_rate, kde_nll

    sc = windows.scored
    radius = float(windows.scenes[0].collision_radius)
    traj = pred[:, :, :sc.shape[1]]
    per_window = collision_rate(traj, sc, radius)["per_window"].mean(0).numpy()  # [W]
    arr = from_windows(windows, pred, layout="KWA")
    samples, gt = arr["pred"].numpy(), arr["gt"].numpy()  # [N, K, F, 2], [N, F, 2]
    rows = sc.nonzero().numpy()  # [N, 2] (window, slot), the order of from_windows
    start = torch.zeros(*sc.shape, 2, dtype=traj.dtype)  # [W, A, 2] world, the last observed positions
    start[rows[:, 0], rows[:, 1]] = arr["obs"][:, -1].to(traj.dtype)
    apart = collision_rate(traj, sc, radius, start=start)["per_window"].mean(0).numpy()  # [W] (NaN: no pair apart)
    cov = central_region_coverage(samples, gt, (0.95,), "gaussian", per_agent=True)[0]  # [N]
    nll = kde_nll(samples, gt)["per_agent"]
    off = _off_map(windows, samples, rows)
    units = {"collision": per_window, "collision_apart": apart, "cov95": cov, "nll": nll}
    scal = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            for k, v in (("collision", per_window), ("collision_apart", apart))}
    scal.update(cov95=float(cov.mean()), nll=float(nll.mean()), off_map=None)
    if off is not None:
        units["off_map"], scal["off_map"] = off, float(off.mean())
    return scal, units


def paired_units(a: np.ndarray, b: np.ndarray, cluster: np.ndarray | None = None) -> dict:
    """:func:`common.paired` of per-unit values, over the units where both are finite (windows with two agents);
    ``cluster`` [units]: their time blocks (:func:`common.window_blocks`), resampled whole."""
    keep = np.isfinite(a) & np.isfinite(b)
    return {**common.paired(a[keep], b[keep], None if cluster is None else np.asarray(cluster)[keep]),
            "units": int(keep.sum())}


WINDOW_UNITS = ("collision", "collision_apart")  # part metrics with one value per window (the others: per agent)


def part_changes(parts: dict, blocks: dict | None = None) -> dict:
    """``switch`` -> the change of its part's own metric(s) when switched off (paired, from the full model).

    Args:
        blocks: ``{"window": [W], "agent": [N]}`` time blocks of the units (:func:`common.window_blocks`), for
            block-bootstrap standard errors; None = units independent.
    """
    out = {}
    for name, metric in PART_METRIC.items():
        if name not in parts or FULL not in parts:
            continue
        keys = {"calibration": ("cov95", "nll"), "collision": ("collision", "collision_apart")}.get(metric, (metric,))
        out[name] = {k: paired_units(parts[FULL][k], parts[name][k],
                                     None if blocks is None else blocks["window" if k in WINDOW_UNITS else "agent"])
                     for k in keys if k in parts[name]}
    return out


# --switches names -> the single-switch variants (the full model is always forecast beside them)
SWITCHES = {"collision": "no collision term", "environment": "no environment term",
            "aleatoric": "no aleatoric part (coefficients at their means)", "epistemic": "no epistemic part (no residual)"}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.experiments.ablations", description=__doc__.split("\n")[0])
    common.parse_common(ap)
    ap.add_argument("--run", default=None, help="a finished run of python -m inference.svi to ablate on its whole test "
                    "split, instead of training the budget's SDD model (default --out: RUN/ablations)")
    ap.add_argument("--switches", default=None, help=f"comma list of single switches ({', '.join(SWITCHES)}) to forecast "
                    "beside the full model, instead of all eight variants (the paper's cumulative columns need all)")
    ap.add_argument("--test-windows", type=int, default=None, help="with --run: a seeded subset of this many test "
                    "windows instead of the whole split (labelled as such in the outputs)")
    args = ap.parse_args(argv)
    if args.switches is not None:
        names = [x.strip() for x in args.switches.split(",") if x.strip()]
        bad = [x for x in names if x not in SWITCHES]
        if bad or not names:
            raise DataError(f"--switches: expected a comma list of {', '.join(SWITCHES)}, got {args.switches!r}")
        args.switches = names
    if args.test_windows is not None and (args.run is None or args.test_windows < 1):
        raise DataError("--test-windows: needs --run and a positive number of windows")
    if args.run is not None and args.out == str(common.RESULTS_DIR):
        args.out = str(Path(args.run) / "ablations")
    return args


def run_variants(model, cfg, windows, goal_fn, seed: int, progress: bool, variants=VARIANTS) -> tuple[dict, dict, dict]:
    """Forecast every variant with the identical goals and seed.

    Returns:
        (name -> scores, name -> per-agent ADE arrays ``{"best", "ultra"}`` for paired comparisons,
        name -> the per-unit values of :func:`part_metrics`).
    """
    grid = grid_for_scenes(windows.scenes, cfg.model.physics)
    torch.manual_seed(seed)
    goals = draw_goals(windows, goal_fn, cfg.test_samples, chunk=cfg.eval_chunk)
    out, per_agent, parts = {}, {}, {}
    for i, (name, (zero, mean, residual)) in enumerate(variants.items()):
        t0 = time.time()
        torch.manual_seed(seed)
        switch = CoefficientSwitch(zero, mean)
        with switch:
            pred = forecast(model, windows, grid, cfg.test_samples, residual=residual, goals=goals,
                            chunk=cfg.eval_chunk, progress=progress, desc=name[:24])
        arr = from_windows(windows, pred, layout="KWA")
        per_agent[name] = common.per_agent_ade(arr["pred"].numpy(), arr["gt"].numpy())
        own, parts[name] = part_metrics(windows, pred)
        out[name] = {**common.score_arrays(arr["pred"].numpy(), arr["gt"].numpy()), **own,
                     "switch": {"zero": sorted(zero), "mean": sorted(mean), "residual": residual},
                     "sites_switched": switch.hits, "seconds": time.time() - t0}
        print(f"[{i + 1}/{len(variants)}] {name}: {common.pair(out[name])} (ultra-sampling ORACLE "
              f"{common.pair(out[name]['ultra_oracle'])}), {out[name]['seconds']:.0f} s", flush=True)
    return out, per_agent, parts


FULL = "full (all forces + aleatoric + epistemic)"
# (from, to) pairs whose per-agent change the claims test: the paper's cumulative steps and the single switches.
COMPARISONS = (("goal force only, no uncertainty", "all forces, no uncertainty"),
               ("all forces, no uncertainty", "all forces + aleatoric"),
               ("all forces + aleatoric", FULL),
               (FULL, "no collision term"), (FULL, "no environment term"),
               (FULL, "no aleatoric part (coefficients at their means)"), (FULL, "no epistemic part (no residual)"))


SWITCH_EFFECT = {"better": "the forecast better (the part hurts)", "worse": "the forecast worse (the part helps)",
                 "no measurable change": "no measurable change"}


def paired_changes(per_agent: dict, blocks: np.ndarray | None = None) -> dict:
    """``"a -> b"`` -> paired per-agent ADE change (best-of-20 and ultra-sampling ORACLE) and verdicts; ``blocks`` [N]:
    the agents' time blocks (block-bootstrap standard errors; None = agents independent)."""
    out = {}
    for a, b in COMPARISONS:
        if a in per_agent and b in per_agent:
            best = common.paired(per_agent[a]["best"], per_agent[b]["best"], blocks)
            ultra = common.paired(per_agent[a]["ultra"], per_agent[b]["ultra"], blocks)
            out[f"{a} -> {b}"] = {"best_of_20": {**best, "verdict": common.verdict(best)},
                                  "ultra_oracle": {**ultra, "verdict": common.verdict(ultra)}}
    return out


def claims(rows: dict, changes: dict, unit: str = "px") -> list[str]:
    """One line per paper claim of Table 9 and per single switch; a change counts beyond 2 paired SEs."""
    fmt = ".2f" if unit == "px" else ".4f"

    def line(a, b, paper, key="best_of_20"):
        c = changes[f"{a} -> {b}"]
        u, bo = c["ultra_oracle"], c["best_of_20"]
        held = (u if key == "ultra_oracle" else bo)["verdict"] == "better"
        return (f"{paper} Ours, {a} -> {b}: best-of-20 ADE {rows[a]['ade']:{fmt}} -> {rows[b]['ade']:{fmt}} {unit} "
                f"({common.change_text(bo, unit)}, {bo['verdict']}); ultra-sampling ORACLE "
                f"{rows[a]['ultra_oracle']['ade']:{fmt}} -> {rows[b]['ultra_oracle']['ade']:{fmt}} {unit} "
                f"({common.change_text(u, unit)}, {u['verdict']}): " + ("holds." if held else "does NOT hold."))

    out = []
    if all(n in rows for n in PAPER_COLUMNS):
        out = [line(*PAPER_COLUMNS[0:2], "Paper: the collision and environment terms improve on the goal force alone "
                    "(6.52 -> 6.46 px ADE, no uncertainty)."),
               line(*PAPER_COLUMNS[1:3], "Paper: the aleatoric part gives a large gain (6.46 -> 2.32 px ADE; its "
                    "uncertainty columns are ultra-sampling).", key="ultra_oracle"),
               line(*PAPER_COLUMNS[2:4], "Paper: the epistemic part improves further (2.32 -> 1.52 px ADE, "
                    "ultra-sampling).", key="ultra_oracle")]
    for a, b in COMPARISONS[3:]:
        if f"{a} -> {b}" not in changes:
            continue
        c = changes[f"{a} -> {b}"]["best_of_20"]
        out.append(f"Single switch (not in the paper), {b}: best-of-20 ADE {rows[a]['ade']:{fmt}} -> {rows[b]['ade']:{fmt}} "
                   f"{unit} ({common.change_text(c, unit)}): switching it off makes {SWITCH_EFFECT[c['verdict']]}.")
    return out


PART_TEXT = {"collision": ("joint-sample collision rate", "lower", True),
             "collision_apart": ("collision rate of the pairs apart at the last observation", "lower", True),
             "off_map": ("off-map fraction", "lower", True),
             "cov95": ("cov95", "closer to 0.95", None), "nll": ("KDE NLL", "lower", True)}


def part_claims(rows: dict, changes: dict) -> list[str]:
    """One line per single switch on its part's own metric: does switching the part off make it worse?"""
    out = []
    for name, per in changes.items():
        for key, c in per.items():
            label, better, _ = PART_TEXT[key]
            a, b = rows[FULL][key], rows[name][key]
            if key == "cov95":  # the part earns its place if it brings cov95 closer to 0.95
                gap_on, gap_off = abs(a - 0.95), abs(b - 0.95)
                beyond = abs(c["diff"]) > common.NOISE_SE * c["se"]
                verdict = ("the part helps" if gap_off > gap_on else "the part hurts") if beyond else "no measurable change"
            else:
                verdict = {"better": "the part hurts", "worse": "the part helps",
                           "no measurable change": "no measurable change"}[common.verdict(c)]
            out.append(f"Own metric, {name}: {label} {a:.4g} -> {b:.4g} ({c['diff']:+.4g} +- {c['se']:.2g} paired SE over "
                       f"{c['units']} {'windows' if key.startswith('collision') else 'agents'}; {better} is better): {verdict}.")
    return out


def _pct(x) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{100 * x:.2f}%"


def _num(x, digits: int) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def markdown(res: dict) -> str:
    rows = res["rows"]
    unit = res.get("units", "px")
    digits = 2 if unit == "px" else 3
    which = (f"a seeded subset of {res['test_windows']} of the {res['subset_of']} test windows of {res['data']}"
             if res.get("subset_of") else
             f"the whole test split of {res['data']}, {res['test_windows']} windows" if res.get("data") else
             f"a seeded subset of {res['test_windows']} SDD test windows")
    lines = [f"# Ablations (paper Table 9{', SDD' if not res.get('data') else ''})", "", *common.provenance_lines(res),
             f"- model: {res['model_run']}; test-time switches on this one trained model (not retrained); "
             f"{res['agents']} agents of {which}, {'pixels' if unit == 'px' else unit}",
             "- identical K = 20 goals per agent for every row (the model's goal sampler, history only), predicted "
             "neighbours; ultra-sampling = per-step nearest sample, an ORACLE (the paper's Table 9 uses it for its "
             "uncertainty columns)", "",
             "| variant | F_col | F_env | aleatoric | epistemic | best-of-20 ADE/FDE | ultra-sampling ORACLE | collision | "
             "collision, pairs apart | off-map | cov95 | KDE NLL | paper BNSP-SFM |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        sw = r["switch"]
        mark = lambda on: "yes" if on else "no"  # noqa: E731
        paper = PAPER.get(name)
        lines.append(f"| {name} | {mark(S.K_COL not in sw['zero'])} | {mark(S.K_ENV not in sw['zero'])} | "
                     f"{mark(not sw['mean'])} | {mark(sw['residual'])} | **{common.pair(r, digits)}** | "
                     f"{common.pair(r['ultra_oracle'], digits)} | {_pct(r.get('collision'))} | "
                     f"{_pct(r.get('collision_apart'))} | {_pct(r.get('off_map'))} | "
                     f"{_num(r.get('cov95'), 3)} | {_num(r.get('nll'), 3)} | "
                     f"{'n/a' if paper is None else f'{paper[0]}/{paper[1]}'} |")
    lines += ["", "Collision, pairs apart: the joint-sample collision rate over the pairs at least two disc radii apart at "
              "the last observed step (a pair overlapping there has collided before the forecast starts, whatever its forces)."]
    lines += ["", f"A change counts (better/worse) only beyond {common.NOISE_SE:g} standard errors of the paired per-agent "
              "difference (same agents, same goals; block bootstrap: the windows that start in one 20-step block of a recording "
              "resampled together).", "", "## Against the paper, and each part on its own metric", ""] + [f"- {c}" for c in res["claims"]]
    return "\n".join(lines) + "\n"


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    t0 = time.time()
    torch.set_num_threads(1)
    extra = {}
    if args.run is None:
        cap = common.BUDGETS[args.budget]["test_windows"]
        spec = common.exp_spec("sdd", "sdd", test_windows=cap, seed=args.seed)
        run, _, wall = common.train_or_reuse(spec, args.budget, args.seed, Path(args.runs),
                                             progress=not args.no_progress)
        cfg, model, goal_fn = common.load_trained(run)
        windows = common.load_experiment_split(spec, "test")
    else:
        from bnsp_pyro.data import load_split

        from inference.forecast import seeded_windows

        run, wall = Path(args.run), None
        cfg, model, goal_fn = common.load_trained(run)
        windows = load_split(cfg.data, "test")
        extra = {"data": cfg.data, "units": windows.scenes[0].unit}
        if args.test_windows is not None and args.test_windows < len(windows):
            extra["subset_of"] = len(windows)
            windows = seeded_windows(windows, args.test_windows, args.seed)
    unit = extra.get("units", "px")
    variants = VARIANTS if args.switches is None else {n: VARIANTS[n] for n in [FULL, *(SWITCHES[x] for x in args.switches)]}
    print(f"ablations on {windows.summary()}" + (f" (a seeded subset of {extra['subset_of']} test windows)"
                                                  if "subset_of" in extra else ""), flush=True)
    rows, per_agent, parts = run_variants(model, cfg, windows, goal_fn, args.seed, not args.no_progress, variants)
    wblocks = common.window_blocks(windows)
    blocks = {"window": wblocks, "agent": wblocks[windows.scored.nonzero()[:, 0].numpy()]}  # from_windows' order
    changes = paired_changes(per_agent, blocks["agent"])
    res = {**common.provenance("ablations", args.budget, argv, t0), "model_run": common.repo_relative(run), "runs_wall_s": wall,
           **extra, "test_windows": len(windows), "agents": windows.num_scored, "rows": rows, "paired_changes": changes,
           "paper": PAPER, "part_metrics": part_changes(parts, blocks)}
    res["claims"] = claims(rows, changes, unit) + part_claims(rows, res["part_metrics"])
    fig, (ax1, ax2) = common.figure(2, width=6.0)
    names = list(rows)
    common.grouped_bars(ax1, [n.split(" (")[0] for n in names], {"best-of-20 ADE": [rows[n]["ade"] for n in names],
                                                                  "best-of-20 FDE": [rows[n]["fde"] for n in names]},
                        unit, "ablations: best-of-20")
    if all(n in rows for n in PAPER_COLUMNS):
        common.grouped_bars(ax2, ["goal only", "all forces", "+ aleatoric", "+ epistemic"],
                            {"ours, ultra-sampling ORACLE ADE": [rows[n]["ultra_oracle"]["ade"] for n in PAPER_COLUMNS],
                             "ours, best-of-20 ADE": [rows[n]["ade"] for n in PAPER_COLUMNS]},
                            f"ADE ({unit})", "paper Table 9 columns",
                            paper={"BNSP-SFM ADE": [PAPER[n][0] for n in PAPER_COLUMNS]})
    else:
        ax2.set_axis_off()
        ax2.set_title("paper Table 9 columns: not run (--switches)")
    common.write_outputs("ablations", res, markdown(res), fig, Path(args.out))
    if args.run is None:
        common.write_summary(Path(args.out))
    return res


if __name__ == "__main__":
    main()
