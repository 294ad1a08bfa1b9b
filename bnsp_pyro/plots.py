"""Figures that explain a BNSP forecast: force decomposition, its confidence, calibration.

Pure matplotlib on numpy arrays (no Pyro, no ArviZ): every function returns a
:class:`matplotlib.figure.Figure` with constrained layout, axes labelled with their units, and a legend.
The caller picks the frame: positions and forces must be in the *same* frame (model pixels, where the
reference image lives and where the forces were computed, is the natural one; see
:mod:`inference.diagnostics`).

Glossary: ``K`` posterior draws (samples), ``F`` = 12 future steps, ``H`` = 8 observed steps,
``M`` neighbours, ``Nn`` neighbour slots, ``2`` = (x, y). Forces are accelerations (position unit / s^2).

Colours follow the brief of the force-explanation figure: red = the agent's observed history,
blue = neighbours' observed histories, green = predicted samples, black = the true future; forces have
fixed colours (goal: purple, collision: orange, environment: brown) in every panel.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from bnsp_pyro.nets import (K_COL_PRIOR_MEAN, K_COL_PRIOR_SD, K_ENV_PRIOR_MEAN, K_ENV_PRIOR_SD, K_GOAL_PRIOR_MEAN,
                            K_GOAL_PRIOR_SD, k_col_law)

HISTORY_COLOUR = "tab:red"
NEIGHBOUR_COLOUR = "tab:blue"
SAMPLE_COLOUR = "tab:green"
TRUTH_COLOUR = "black"
FORCE_COLOURS = {"goal": "tab:purple", "collision": "tab:orange", "environment": "tab:brown"}
FORCE_KEYS = {"goal": "F_goal", "collision": "F_col", "environment": "F_env"}
CENTRAL = 0.90            # mass of the bands drawn around medians (5th-95th percentile)
SAMPLE_ALPHA = 0.35       # transparency of each predicted sample
ARROW_FRACTION = 3.0      # the longest mean-force arrow is this many median step lengths (auto scale)
DT = 0.4                  # s per step (DESIGN section 3)

# priors of the coefficients (DESIGN section 4, prior (code)): drawn as grey bands for reference
PRIOR_K_GOAL = (K_GOAL_PRIOR_MEAN, K_GOAL_PRIOR_SD)   # 1/s
PRIOR_K_COL = (K_COL_PRIOR_MEAN, K_COL_PRIOR_SD)      # m/s^2 (the collision physics is in metres), lognormal
PRIOR_K_ENV = (K_ENV_PRIOR_MEAN, K_ENV_PRIOR_SD)      # m^2/s^2 (the default obstacle rule, "disc")


def _band(ax, x, draws, colour, label, axis=0):
    """Median line and central band of ``draws`` along ``axis``; NaNs (empty slots) are ignored."""
    q = (1 - CENTRAL) / 2
    with np.errstate(all="ignore"):
        lo, med, hi = np.nanquantile(draws, [q, 0.5, 1 - q], axis=axis)
    ax.fill_between(x, lo, hi, color=colour, alpha=0.25, lw=0)
    ax.plot(x, med, color=colour, lw=2, marker="o", ms=3, label=f"{label}: median, {CENTRAL:.0%} band")


def _prior_band(ax, mean_sd, label, family="normal", law="prior"):
    """The prior's central 90% and median (``family`` as :func:`bnsp_pyro.nets.k_col_law`); ``law`` names it
    (``"prior"``, or ``"population law"`` when the run learned it)."""
    loc, scale = k_col_law(*mean_sd, family)
    lo, med, hi = loc - 1.645 * scale, loc, loc + 1.645 * scale
    if family == "lognormal":
        lo, med, hi = np.exp([lo, med, hi])
    ax.axhspan(lo, hi, color="0.85", zorder=0, label=f"{label} {law} 90%")
    ax.axhline(med, color="0.6", lw=1, ls="--", zorder=0)


def _xy_axes(ax, units, image, extent, image_frame, adjustable="box"):
    if image is not None:
        img = plt.imread(image) if isinstance(image, str) else np.asarray(image)
        ext = extent if extent is not None else (0, img.shape[1], img.shape[0], 0)
        ax.imshow(img, extent=ext, cmap="gray" if img.ndim == 2 else None, alpha=0.8, zorder=0)
    if image_frame and image is None:
        ax.invert_yaxis()  # pixel rows grow downwards
    ax.set_aspect("equal", adjustable=adjustable)
    ax.set_xlabel(f"x [{units}]")
    ax.set_ylabel(f"y [{units}]")


def _zoom(ax, pts, margin=0.15):
    pts = pts.reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(1)]
    lo, hi = pts.min(0), pts.max(0)
    pad = margin * max(float((hi - lo).max()), 1e-6)
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    y0, y1 = lo[1] - pad, hi[1] + pad
    ax.set_ylim((y1, y0) if ax.yaxis_inverted() else (y0, y1))


def plot_trajectories(ax, history, samples, truth=None, neighbours=None, sample_label="predicted samples"):
    """Draw history (red), neighbours (blue), samples (green) and truth (black) on ``ax``.

    Args:
        history: [H, 2]; samples: [K, F, 2]; truth: [F, 2] or None; neighbours: [M, H, 2] (NaN where
            not observed) or None. All in one frame.
    """
    history = np.asarray(history, float)
    last = history[-1:]
    for k, s in enumerate(np.asarray(samples, float)):
        ax.plot(*np.concatenate([last, s]).T, color=SAMPLE_COLOUR, alpha=SAMPLE_ALPHA, lw=1,
                label=f"{sample_label} (K={len(samples)})" if k == 0 else None)
    if neighbours is not None:
        for m, nb in enumerate(np.asarray(neighbours, float)):
            ax.plot(*nb.T, color=NEIGHBOUR_COLOUR, lw=1.2, alpha=0.8, marker=".", ms=3,
                    label="neighbours' observed histories" if m == 0 else None)
            ok = np.isfinite(nb).all(1)
            if ok.any():
                ax.plot(*nb[ok][-1], "o", color=NEIGHBOUR_COLOUR, ms=4)
    if truth is not None:
        ax.plot(*np.concatenate([last, truth]).T, color=TRUTH_COLOUR, lw=1.5, ls="--", label="true future")
    ax.plot(*history.T, color=HISTORY_COLOUR, lw=2.2, marker=".", ms=5, label="observed history")
    ax.plot(*history[-1], "o", color=HISTORY_COLOUR, ms=6)


def explanation_figure(history, samples, forces: Mapping[str, np.ndarray], *, truth=None, neighbours=None,
                       k_goal=None, k_col=None, neighbour_id=None, k_env=None, k_env_prior=PRIOR_K_ENV,
                       k_goal_prior=PRIOR_K_GOAL, k_col_prior=PRIOR_K_COL, k_col_family="lognormal", prior_law="prior",
                       k_env_unit="m^2/s^2", units="px", force_units="px/s^2", image=None, extent=None, image_frame=False, arrow_scale=None,
                       title=None, max_neighbour_lines=4) -> Figure:
    """Why did the agent steer, and how sure is the model? One agent, one figure.

    Left: observed history (red), neighbours' observed histories (blue), the K predicted samples (green),
    the true future (black, dashed) and, at each step's mean predicted position, the posterior-mean force
    vectors (goal, collision, environment) drawn as arrows of length ``arrow_scale * force``. Right, per
    force, its confidence over the steps: the force magnitude (median and 90% band over draws) and the
    coefficient behind it (``k_goal`` per step; ``k_col`` per neighbour, identified by ``neighbour_id``;
    ``k_env`` draws), each against its prior (grey band): the configured one, or the run's learned population
    law (``BNSPConfig.learn_population``).

    Args:
        history: [H, 2] observed positions. samples: [K, F, 2] predicted positions. truth: [F, 2].
        forces: ``{"goal": [K, F, 2], "collision": [K, F, 2], "environment": [K, F, 2]}`` force draws in
            ``force_units`` (same frame as the positions; keys may also be ``F_goal``/``F_col``/``F_env``).
        neighbours: [M, H, 2] observed histories of the other agents (NaN where absent), or None.
        k_goal: [K, F] 1/s. k_col: [K, F, Nn] (NaN = empty slot). neighbour_id: [K, F, Nn] (-1 = empty).
        k_env: [K] draws of the global environment coefficient, in ``k_env_unit``; k_env_prior: its prior's
            (mean, sd) (the run's, :func:`bnsp_pyro.physics.k_env_unit`). k_goal_prior: (mean, sd) of the law of
            every ``k_goal_t``, 1/s; k_col_prior: (mean, sd) of the law of every ``k_col_t``, m/s^2, of family
            ``k_col_family`` (``"lognormal"`` or ``"normal"``);
            prior_law: what those two are called in the legend (``"prior"`` or ``"population law"``).
        units: position unit label; force_units: force unit label.
        image: path or array of a background image whose pixel frame the positions are in (``extent``
            optional: (left, right, bottom, top)); image_frame: invert y (pixel rows go down) without image.
        arrow_scale: arrow length per force unit (position unit per force unit = s^2); default: the
            longest mean arrow spans ``ARROW_FRACTION`` median step lengths. Stated in the panel title.

    Returns:
        The Figure (constrained layout).
    """
    forces = {_force_name(k): np.asarray(v, float) for k, v in forces.items()}
    samples = np.asarray(samples, float)
    history = np.asarray(history, float)
    K, F, _ = samples.shape
    fig = plt.figure(figsize=(16, 8.5), layout="constrained")
    gs = fig.add_gridspec(3, 3, width_ratios=[1.5, 1, 1])
    ax = fig.add_subplot(gs[:, 0])
    _xy_axes(ax, units, image, extent, image_frame)
    plot_trajectories(ax, history, samples, truth, neighbours)

    # mean-force arrows at the mean predicted position of each step
    base = samples.mean(0)  # [F, 2]
    means = {k: v.mean(0) for k, v in forces.items()}  # [F, 2] each
    if arrow_scale is None:
        steps = np.linalg.norm(np.diff(np.concatenate([history, base]), axis=0), axis=-1)
        step_len = float(np.median(steps[steps > 0])) if (steps > 0).any() else 1.0
        longest = max([float(np.linalg.norm(m, axis=-1).max()) for m in means.values()] + [1e-9])
        arrow_scale = ARROW_FRACTION * step_len / longest
    for name, m in means.items():
        ax.quiver(base[:, 0], base[:, 1], m[:, 0] * arrow_scale, m[:, 1] * arrow_scale, angles="xy",
                  scale_units="xy", scale=1, color=FORCE_COLOURS.get(name, "k"), width=0.005, zorder=5,
                  label=f"mean {name} force")
    pts = [history, samples.reshape(-1, 2)]
    pts += [base + m * arrow_scale for m in means.values()]
    if truth is not None:
        pts.append(np.asarray(truth, float))
    if neighbours is not None:
        pts.append(np.asarray(neighbours, float).reshape(-1, 2))
    _zoom(ax, np.concatenate(pts))
    ax.set_title(f"trajectories and posterior-mean forces\narrows: 1 {force_units} = {arrow_scale:.3g} {units}")
    ax.legend(loc="best", fontsize=8, framealpha=0.85)

    steps_x = np.arange(1, F + 1)
    # column 2: force magnitudes
    for r, name in enumerate(("goal", "collision", "environment")):
        a = fig.add_subplot(gs[r, 1])
        if name in forces:
            mag = np.linalg.norm(forces[name], axis=-1)
            _band(a, steps_x, mag, FORCE_COLOURS[name], f"|F_{name}|")
            if not np.any(mag > 0):
                a.text(0.5, 0.5, f"{name} force is zero in every draw\n(nothing within reach)",
                       transform=a.transAxes, ha="center", va="center", fontsize=9, color="0.3")
        a.set_ylabel(f"|F_{name}| [{force_units}]")
        a.set_title(f"{name} force magnitude", fontsize=10)
        a.set_xlabel("future step (0.4 s each)")
        a.set_ylim(bottom=0)
        a.legend(fontsize=7, loc="upper right")

    # column 3: coefficients
    a = fig.add_subplot(gs[0, 2])
    if k_goal is not None:
        _prior_band(a, k_goal_prior, "k_goal", law=prior_law)
        _band(a, steps_x, np.asarray(k_goal, float), FORCE_COLOURS["goal"], "k_goal")
    a.set(title="goal coefficient k_goal (= 1/tau)", xlabel="future step (0.4 s each)", ylabel="k_goal [1/s]")
    a.legend(fontsize=7, loc="upper right")

    a = fig.add_subplot(gs[1, 2])
    if k_col is not None:
        _prior_band(a, k_col_prior, "k_col", k_col_family, law=prior_law)
        _plot_k_col(a, steps_x, np.asarray(k_col, float), neighbour_id, max_neighbour_lines)
    a.set(title="collision coefficient k_col per neighbour", xlabel="future step (0.4 s each)",
          ylabel="k_col [m/s^2]")
    a.legend(fontsize=7, loc="upper right")

    a = fig.add_subplot(gs[2, 2])
    if k_env is not None:
        k_env = np.asarray(k_env, float).reshape(-1)
        m, s = k_env_prior
        grid = np.linspace(min(m - 4 * s, k_env.min()), max(m + 4 * s, k_env.max()), 200)
        a.plot(grid, np.exp(-0.5 * ((grid - m) / s) ** 2) / (s * np.sqrt(2 * np.pi)), color="0.5", ls="--",
               label=f"prior Normal({m:.3g}, {s:.2g})")
        a.hist(k_env, bins=max(5, min(30, len(k_env) // 2)), density=True, color=FORCE_COLOURS["environment"],
               alpha=0.6, label=f"posterior draws (K={len(k_env)})")
    a.set(title="environment coefficient k_env (global)", xlabel=f"k_env [{k_env_unit}]", ylabel="density")
    a.legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def _force_name(key: str) -> str:
    inv = {v: k for k, v in FORCE_KEYS.items()}
    return inv.get(key, key)


def _plot_k_col(ax, steps_x, k_col, neighbour_id, max_lines):
    """k_col median/band per neighbour identity (slots change meaning across steps, ids do not)."""
    K, F, Nn = k_col.shape
    if neighbour_id is None:  # no ids: pool every occupied slot
        _band(ax, steps_x, k_col.transpose(0, 2, 1).reshape(K * Nn, F), FORCE_COLOURS["collision"], "all slots")
        return
    nid = np.asarray(neighbour_id)
    ids, counts = np.unique(nid[nid >= 0], return_counts=True)
    if ids.size == 0:
        ax.text(0.5, 0.5, "no neighbour in the field of view", transform=ax.transAxes, ha="center", va="center")
        return
    cmap = plt.get_cmap("tab10")
    for c, j in enumerate(ids[np.argsort(-counts)][:max_lines]):
        per = np.where(nid == j, k_col, np.nan)  # [K, F, Nn]
        with np.errstate(all="ignore"), _quiet():
            vals = np.nanmean(per, axis=-1)  # one slot per id and step: [K, F], NaN when j is not a neighbour
        colour = cmap((c + 1) % 10)
        q = (1 - CENTRAL) / 2
        with np.errstate(all="ignore"), _quiet():
            lo, med, hi = np.nanquantile(vals, [q, 0.5, 1 - q], axis=0)
        ax.fill_between(steps_x, lo, hi, color=colour, alpha=0.2, lw=0)
        ax.plot(steps_x, med, color=colour, marker="o", ms=3, lw=1.5, label=f"neighbour id {int(j)}")


class _quiet:
    """Silence numpy's all-NaN slice warnings (a neighbour absent at a step is expected)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def spread_per_step(samples) -> np.ndarray:
    """Root-mean-square distance of the K samples from their mean, per step: [K, F, 2] -> [F]."""
    s = np.asarray(samples, float)
    return np.sqrt(((s - s.mean(0)) ** 2).sum(-1).mean(0))


def aleatoric_vs_epistemic_figure(pred_aleatoric, pred_full, obs, gt, *, units="m", neighbours=None,
                                  title=None) -> Figure:
    """One agent forecast twice: phase-1 physics only (aleatoric) vs phase 1+2 (physics + CVAE residual).

    Args:
        pred_aleatoric: [K, F, 2] samples without the residual. pred_full: [K2, F, 2] with it.
        obs: [H, 2] observed history. gt: [F, 2] true future. neighbours: [M, H, 2] or None. One frame.

    Returns:
        Figure: the two forecasts side by side on shared axes, and the spread of each per step.
    """
    fig = plt.figure(figsize=(15, 5.5), layout="constrained")
    gs = fig.add_gridspec(1, 3, width_ratios=[1, 1, 0.9])
    a0 = fig.add_subplot(gs[0])
    a1 = fig.add_subplot(gs[1], sharex=a0, sharey=a0)
    everything = np.concatenate([np.asarray(obs, float), np.asarray(gt, float),
                                 np.asarray(pred_aleatoric, float).reshape(-1, 2),
                                 np.asarray(pred_full, float).reshape(-1, 2)])
    for ax, pred, name in ((a0, pred_aleatoric, "phase 1 only (aleatoric: physics noise)"),
                           (a1, pred_full, "phase 1+2 (aleatoric + epistemic residual)")):
        _xy_axes(ax, units, None, None, False, adjustable="box")
        plot_trajectories(ax, obs, pred, gt, neighbours)
        ax.set_title(name, fontsize=10)
        ax.legend(fontsize=8, loc="best")
    _zoom(a0, everything)
    a2 = fig.add_subplot(gs[2])
    steps_x = np.arange(1, np.asarray(gt).shape[0] + 1)
    a2.plot(steps_x, spread_per_step(pred_aleatoric), "o-", color="tab:cyan", label="phase 1 only")
    a2.plot(steps_x, spread_per_step(pred_full), "s-", color=SAMPLE_COLOUR, label="phase 1+2")
    err = np.linalg.norm(np.asarray(pred_full, float).mean(0) - np.asarray(gt, float), axis=-1)
    a2.plot(steps_x, err, "--", color=TRUTH_COLOUR, label="error of phase 1+2 mean")
    a2.set(xlabel="future step (0.4 s each)", ylabel=f"RMS distance to sample mean [{units}]",
           title="sample spread per step")
    a2.set_ylim(bottom=0)
    a2.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def coverage_figure(nominal, empirical, *, labels: Sequence[str] | None = None, title=None,
                    highlight=(0.5, 0.8, 0.95)) -> Figure:
    """Calibration curve: empirical coverage of central predictive regions against their nominal mass.

    Args:
        nominal: [L] nominal levels in (0, 1).
        empirical: [L] or [C, L] empirical coverages (C curves, e.g. phase 1 vs phase 1+2 or horizons).
        labels: [C] curve names.
        highlight: levels marked on each curve with their value.

    Returns:
        Figure with the diagonal (perfect calibration); above it = under-confident, below = over-confident.
    """
    nominal = np.asarray(nominal, float)
    emp = np.atleast_2d(np.asarray(empirical, float))
    labels = list(labels) if labels is not None else [f"curve {i}" for i in range(len(emp))]
    fig, ax = plt.subplots(figsize=(6.2, 6), layout="constrained")
    ax.plot([0, 1], [0, 1], color="0.5", ls="--", label="perfect calibration")
    ax.fill_between([0, 1], [0, 1], [1, 1], color="tab:blue", alpha=0.06, lw=0,
                    label="above: under-confident (regions too wide)")
    ax.fill_between([0, 1], [0, 0], [0, 1], color="tab:red", alpha=0.06, lw=0,
                    label="below: over-confident (regions too narrow)")
    cmap = plt.get_cmap("tab10")
    for i, (curve, lab) in enumerate(zip(emp, labels)):
        ax.plot(nominal, curve, "o-", ms=3, color=cmap(i % 10), label=lab)
    for h in highlight:
        ax.axvline(h, color="0.8", lw=0.8, zorder=0)
    ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="nominal mass of the central region",
           ylabel="empirical coverage (fraction of truths inside)", title=title or "calibration of positions")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    return fig


def force_comparison_figure(draws: Mapping[str, Mapping[str, np.ndarray]], *, force_units="px/s^2",
                            title=None) -> Figure:
    """Compare the force decomposition of several agents over the steps.

    Args:
        draws: ``{agent label: {"goal"|"collision"|"environment" (or F_goal/F_col/F_env): [K, F, 2]}}``.

    Returns:
        Figure, one panel per force: per agent the median magnitude and its 90% band over the draws, and a
        panel of the collision share |F_col| / (|F_goal| + |F_col| + |F_env|) (posterior median).
    """
    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2), layout="constrained")
    cmap = plt.get_cmap("tab10")
    for c, (label, forces) in enumerate(draws.items()):
        mags = {_force_name(k): np.linalg.norm(np.asarray(v, float), axis=-1) for k, v in forces.items()}
        F = next(iter(mags.values())).shape[1]
        x = np.arange(1, F + 1)
        for ax, name in zip(axes[:3], ("goal", "collision", "environment")):
            if name in mags:
                _band(ax, x, mags[name], cmap(c % 10), label)
        total = sum(mags.values())
        with np.errstate(all="ignore"):
            share = np.where(total > 0, mags.get("collision", 0 * total) / total, np.nan)
        with _quiet():
            axes[3].plot(x, np.nanmedian(share, 0), "o-", ms=3, color=cmap(c % 10), label=label)
    for ax, name in zip(axes[:3], ("goal", "collision", "environment")):
        ax.set(title=f"{name} force magnitude", xlabel="future step (0.4 s each)", ylabel=f"|F_{name}| [{force_units}]")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
    axes[3].set(title="collision share of the total force", xlabel="future step (0.4 s each)",
                ylabel="|F_col| / sum of |F| (median)", ylim=(0, 1))
    axes[3].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def final_position_figure(pred, gt, *, units="m", title=None) -> Figure:
    """Posterior predictive check of the final displacement: predicted vs true, per axis.

    Args:
        pred: [N, K, F, 2] predicted positions; gt: [N, F, 2] truth; both relative to anything fixed
            per agent (the function subtracts the first predicted step's origin: the last observed
            position is not needed, displacements from step 1 to F are compared).

    Returns:
        Figure with histograms of predicted (green) vs observed (black) displacement per axis and of its
        length.
    """
    pred, gt = np.asarray(pred, float), np.asarray(gt, float)
    dp = (pred[:, :, -1] - pred[:, :, 0]).reshape(-1, 2)
    dg = gt[:, -1] - gt[:, 0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), layout="constrained")
    for i, (ax, name) in enumerate(zip(axes, ("x", "y", "length"))):
        p = np.linalg.norm(dp, axis=-1) if i == 2 else dp[:, i]
        g = np.linalg.norm(dg, axis=-1) if i == 2 else dg[:, i]
        bins = np.histogram_bin_edges(np.concatenate([p, g]), bins=30)
        ax.hist(p, bins=bins, density=True, color=SAMPLE_COLOUR, alpha=0.5, label="posterior predictive")
        ax.hist(g, bins=bins, density=True, histtype="step", color=TRUTH_COLOUR, lw=1.5, label="observed")
        ax.set(xlabel=f"displacement step 1 -> {pred.shape[2]}, {name} [{units}]", ylabel="density")
        ax.legend(fontsize=8)
    fig.suptitle(title or "posterior predictive check: displacement over the forecast")
    return fig


def counterfactual_figure(factual, counterfactual, obs, gt, *, removed: str, shift: float, units="m",
                          removed_history=None, neighbours=None, force_per_step=None, force_units="px/s^2",
                          title=None) -> Figure:
    """One pedestrian forecast with and without one neighbour (or the environment), beside the force the model
    attributed to what was removed.

    Args:
        factual, counterfactual: [K, F, 2] paired samples (same goals and random numbers). obs: [H, 2]. gt: [F, 2].
        removed: what was removed, for the legend (e.g. ``"neighbour 17"``). shift: mean distance between the
            paired samples. removed_history: [H, 2] the removed neighbour's observed positions, or None.
        neighbours: [M, H, 2] the other neighbours' histories, or None.
        force_per_step: [K, F] the removed neighbour's signed collision force on her (positive = repulsion).

    Returns:
        Figure: both forecasts on shared axes; with ``force_per_step``, its median and 90% band per step.
    """
    fig = plt.figure(figsize=(13 if force_per_step is not None else 7.5, 5.5), layout="constrained")
    gs = fig.add_gridspec(1, 2 if force_per_step is not None else 1,
                          width_ratios=[1.2, 1] if force_per_step is not None else [1])
    ax = fig.add_subplot(gs[0])
    _xy_axes(ax, units, None, None, False, adjustable="box")
    plot_trajectories(ax, obs, factual, gt, neighbours, sample_label="forecast (factual)")
    cf = np.asarray(counterfactual, float)
    for k, path in enumerate(cf):
        ax.plot(path[:, 0], path[:, 1], "--", color="tab:purple", alpha=0.6, lw=1,
                label=f"forecast without {removed}" if k == 0 else None)
    pts = [np.asarray(obs, float), np.asarray(gt, float), np.asarray(factual, float).reshape(-1, 2), cf.reshape(-1, 2)]
    if removed_history is not None:
        rh = np.asarray(removed_history, float)
        ax.plot(rh[:, 0], rh[:, 1], "x-", color="tab:orange", lw=2, label=f"{removed} (observed; removed)")
        pts.append(rh[~np.isnan(rh).any(1)])
    _zoom(ax, np.concatenate(pts))
    ax.set_title(f"mean shift of the paired samples: {shift:.3g} {units}", fontsize=10)
    ax.legend(fontsize=8, loc="best")
    if force_per_step is not None:
        a2 = fig.add_subplot(gs[1])
        f = np.asarray(force_per_step, float)
        steps_x = np.arange(1, f.shape[1] + 1)
        _band(a2, steps_x, f, FORCE_COLOURS["collision"], f"collision force of {removed} on her")
        a2.axhline(0.0, color="0.5", lw=0.8)
        a2.set(xlabel="future step (0.4 s each)", ylabel=f"k_col exp(-d / r_col) [{force_units}], + = repulsion",
               title="what the model attributes to the removed neighbour")
        a2.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return fig
