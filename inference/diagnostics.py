"""``python -m inference.diagnostics --run DIR``: figures and calibration numbers of a run's forecast.

Reads ``DIR/posterior.nc`` and ``DIR/predictions.npz`` (written by ``python -m inference.predict``) and
writes PNGs and ``index.md`` to ``DIR/figures/``:

* one force-explanation figure per chosen pedestrian (default: the ``--num-agents`` with the largest
  posterior-mean collision-force magnitude), drawn in the model (pixel) frame where the forces live,
  over the scene's reference image when it has one;
* aleatoric vs epistemic: the same pedestrians forecast again with phase 1 only and with phase 1+2
  (``inference.forecast.forecast`` with ``residual`` False / True, the same seed and goals);
* counterfactual: each chosen pedestrian forecast again without the neighbour the model attributes the largest
  collision force to (:mod:`inference.counterfactual`: same goals, common random numbers), beside that force;
* ArviZ: ``plot_forest`` of ``k_goal`` over the steps of the chosen pedestrians, ``plot_dist`` of ``k_env``,
  ``plot_ppc_dist`` of the per-step speed, and the ``arviz_stats.summary`` table (CSV and markdown);
* the calibration curve of the positions and its numbers (coverage, KDE NLL) in ``index.md``.

Calibration definitions (pure functions below, used by the tests and the notebooks):

* **Gaussian central region** (default): per agent and step, fit a Gaussian to the K samples (mean,
  unbiased covariance). The central region of mass q is the ellipse of the *predictive* distribution of
  a new draw, which for a Gaussian with estimated mean and covariance is Hotelling's T^2:
  ``d^2 <= (K+1)/K (K-1) ((1-q)^(-2/(K-2)) - 1)`` (-> the chi^2_2 quantile ``-2 ln(1-q)`` as K -> inf),
  ``d^2`` the Mahalanobis distance of the truth. It is exact when the samples and the truth are i.i.d.
  Gaussian, at any K >= 3, so a calibrated model reads on the diagonal even with K = 20.
* **Rank region** (distribution-free): per agent and step, pool the K samples and the truth, take the
  Mahalanobis distance of each of the K+1 points to the pooled mean and covariance (symmetric in the
  K+1 points), and the rank r of the truth among them. The truth is inside the region of mass q with
  weight ``clip(q (K+1) - (r-1), 0, 1)``; when the truth is exchangeable with the samples the expected
  coverage is exactly q, at any K >= 3 (with K + 1 <= 3 points every distance is equal), whatever the
  distribution.
* **KDE NLL** (Trajectron++): per agent and step, a Gaussian KDE of the K samples with Scott's rule
  (kernel covariance = sample covariance x K^(-2/(d+4)) = K^(-1/3) for d = 2, as ``scipy.stats.gaussian_kde``),
  log density of the truth clipped below at -20 (Trajectron++'s ``log_pdf_lower_bound``), negated and
  averaged over agents (per step) and over steps. In nats, with densities per world unit^2 (1/m^2 for
  ETH/UCY): it depends on the unit, so compare only within one unit.
"""
from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bnsp_pyro import physics
from bnsp_pyro.errors import DataError, cli_errors

from bnsp_pyro.metrics import (GRID, LEVELS, LOG_PDF_FLOOR, calibration, central_region_coverage,  # noqa: F401
                               gaussian_threshold, kde_nll)

NEIGHBOUR_VIEW = 1.5                            # show neighbours within this many neighbour ranges of the agent
DEFAULT_NUM_AGENTS = 3


# ------------------------------------------------------------------------------------ calibration
@dataclass
class RunDiagnostics:
    """Everything the figures need from one run directory.

    Attributes:
        run: the run directory. dt: the ``posterior.nc`` DataTree. pred: ``predictions.npz``.
        phase1: ``predictions_phase1.npz`` when it holds the same agents (else None).
        windows: the predicted split re-loaded (transforms, images, neighbours), or None if unavailable.
        rows: [N, 2] (window, slot) of each ``agent`` of ``dt`` in ``windows``.
        note: why ``windows`` is None.
        laws: :func:`coefficient_laws` of the run, read on first use.
    """

    run: Path
    dt: object
    pred: object
    phase1: object = None
    windows: object = None
    rows: np.ndarray | None = None
    note: str = ""
    laws: dict | None = None

    @property
    def units(self) -> str:
        return str(self.pred.meta.get("units", "?"))

    def label(self, i: int) -> str:
        """``SCENE:FRAME:ID`` of agent row ``i`` (what ``--agent`` takes)."""
        return f"{self.pred.scene[i]}:{int(self.pred.frame[i])}:{int(self.pred.agent_id[i])}"


def load_run_diagnostics(run, load_data: bool = True) -> RunDiagnostics:
    """Open a run's ``posterior.nc`` + ``predictions.npz`` (and re-load its split for the scene frames).

    Raises:
        DataError: the run directory or either file is missing (one line: run ``inference.predict``).
    """
    from bnsp_pyro.predictions import load_predictions
    from inference.posterior import load_posterior

    run = Path(run)
    if not run.is_dir():
        raise DataError(f"{run}: no such run directory")
    for name in ("posterior.nc", "predictions.npz"):
        if not (run / name).is_file():
            raise DataError(f"{run / name}: missing; run python -m inference.predict --run {run} first")
    pred = load_predictions(run / "predictions.npz")
    try:
        dt = load_posterior(run / "posterior.nc")
    except Exception as err:  # noqa: BLE001 - any reader error is a bad file for the user
        raise DataError(f"{run / 'posterior.nc'}: not a readable posterior ({type(err).__name__}: {err})") from None
    post = dt["posterior"]
    same = (post["agent_id"].values.shape == pred.agent_id.shape and (post["agent_id"].values == pred.agent_id).all()
            and (post["frame"].values == pred.frame).all() and (post["scene"].values == pred.scene).all())
    if not same:
        raise DataError(f"{run}: posterior.nc and predictions.npz hold different agents; rerun python -m "
                        f"inference.predict --run {run}")
    ctx = RunDiagnostics(run, dt, pred)
    p1 = run / "predictions_phase1.npz"
    if p1.is_file():
        q = load_predictions(p1)
        if q.agent_id.shape == pred.agent_id.shape and (q.agent_id == pred.agent_id).all() and (q.frame == pred.frame).all():
            ctx.phase1 = q
    if load_data:
        _attach_windows(ctx)
    return ctx


def _attach_windows(ctx: RunDiagnostics) -> None:
    from bnsp_pyro.data import load_split

    meta = ctx.pred.meta
    spec, split = meta.get("data"), meta.get("split", "test")
    if not spec:
        ctx.note = "predictions.npz meta names no data spec"
        return
    try:
        win = load_split(spec, split)
    except DataError as err:
        ctx.note = f"could not re-load {spec} {split}: {err}"
        return
    w_idx, a_idx = win.scored.nonzero(as_tuple=True)
    names = np.asarray(win.scene_names())[w_idx.numpy()]
    ok = (len(w_idx) == len(ctx.pred) and (win.agent_id[w_idx, a_idx].numpy() == ctx.pred.agent_id).all()
          and (win.frame[w_idx].numpy() == ctx.pred.frame).all() and (names == ctx.pred.scene).all())
    if not ok:
        ctx.note = f"{spec} {split} re-loaded but its scored agents differ from predictions.npz"
        return
    ctx.windows, ctx.rows = win, np.stack([w_idx.numpy(), a_idx.numpy()], 1)


def default_run() -> Path:
    """``$BNSP_RUN``, else the newest ``runs/*`` of the repository that holds a ``posterior.nc``.

    Raises:
        DataError: neither exists (says how to make one).
    """
    import os

    from bnsp_pyro.data.paths import REPO_ROOT

    env = os.environ.get("BNSP_RUN")
    if env:
        return Path(env).expanduser()
    found = sorted((REPO_ROOT / "runs").glob("*/posterior.nc"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise DataError("no run found: set BNSP_RUN=<run dir>, or train one (python -m inference.svi) and run "
                        "python -m inference.predict --run runs/<id>")
    return found[-1].parent


def parse_agent(spec: str) -> tuple[str, int, int]:
    """``SCENE:FRAME:ID`` -> (scene, frame, id); the scene name may itself hold ':'."""
    parts = spec.rsplit(":", 2)
    try:
        return parts[0], int(parts[1]), int(parts[2])
    except (IndexError, ValueError):
        raise DataError(f"--agent {spec!r}: expected SCENE:FRAME:ID, e.g. students001:120:7") from None


def find_agent(ctx: RunDiagnostics, spec: str) -> int:
    from inference.posterior import select_agent

    try:
        return select_agent(ctx.dt, *parse_agent(spec))
    except KeyError as err:
        raise DataError(f"--agent {spec}: {err.args[0]} of {ctx.run / 'posterior.nc'}") from None


def collision_strength(ctx: RunDiagnostics) -> np.ndarray:
    """[N] |posterior-mean F_col| averaged over the steps, px/s^2."""
    f = ctx.dt["posterior"]["F_col"].values  # [1, K, N, F, 2]
    return np.linalg.norm(f.mean((0, 1)), axis=-1).mean(-1)


def pick_agents(ctx: RunDiagnostics, num: int = DEFAULT_NUM_AGENTS) -> list[int]:
    """The ``num`` agents with the largest mean collision force (the interesting interactions)."""
    return [int(i) for i in np.argsort(-collision_strength(ctx), kind="stable")[:num]]


def agent_view(ctx: RunDiagnostics, i: int) -> dict:
    """Keyword arguments of :func:`bnsp_pyro.plots.explanation_figure` for agent row ``i``.

    Positions are mapped to the model (pixel) frame of the scene, where the forces were computed and
    the reference image lives; without the re-loaded split they stay in world units and the arrows'
    directions are only approximate (stated in the figure title).
    """
    post = ctx.dt["posterior"]
    sel = {"chain": 0, "agent": i}
    samples = ctx.dt["posterior_predictive"]["pos"].isel(sel).values  # [K, F, 2] world
    hist, truth = ctx.pred.obs[i], ctx.pred.gt[i]
    view = {"forces": {k: post[k].isel(sel).values for k in ("F_goal", "F_col", "F_env")},
            "k_goal": post["k_goal"].isel(sel).values, "k_col": post["k_col"].isel(sel).values,
            "neighbour_id": post["neighbour_id"].isel(sel).values, "k_env": post["k_env"].isel(chain=0).values,
            **_coefficient_laws(ctx), "force_units": "px/s^2"}
    if ctx.windows is None:
        view.update(history=hist, samples=samples, truth=truth, units=ctx.units,
                    title=f"agent {ctx.label(i)} (world frame; force arrows from the model pixel frame)")
        return view
    w, a = ctx.rows[i]
    win = ctx.windows
    info = win.scenes[int(win.scene_idx[w])]
    to_px = info.transform.to_model
    others = [b for b in np.flatnonzero(win.rolled[w].numpy()) if b != a]
    nb = win.pos[w, others, :8].numpy().astype(float)  # [M, H, 2] px
    nb[~win.mask[w, others, :8].numpy()] = np.nan
    here = win.pos[w, a, 7].numpy()
    ppm = info.px_per_m if info.px_per_m is not None else physics.DEFAULT_PX_PER_M
    near = np.linalg.norm(win.pos[w, others, 7].numpy() - here, axis=-1) <= NEIGHBOUR_VIEW * _range_m(ctx) * ppm
    view.update(history=to_px(hist), samples=to_px(samples), truth=to_px(truth),
                neighbours=nb[near] if near.any() else None, units="px (model frame)",
                image=info.image, image_frame=info.image is not None,
                title=f"agent {ctx.label(i)}: why it steers and how sure the model is")
    return view


def _model_config(run):
    """The run's model config (``config.json``; the defaults where a run directory has none)."""
    from inference.config import from_dict
    from models.bnsp import BNSPConfig

    path = Path(run) / "config.json"
    return from_dict(json.loads(path.read_text()), str(path)).model if path.exists() else BNSPConfig()


def _k_env_prior(ctx) -> dict:
    """``k_env_prior`` and ``k_env_unit`` of :func:`bnsp_pyro.plots.explanation_figure` from the run's config."""
    model = _model_config(ctx.run)
    return {"k_env_prior": (model.priors.k_env_mean, model.priors.k_env_sd),
            "k_env_unit": physics.k_env_unit(model.physics)}


def coefficient_laws(run) -> dict:
    """The laws the coefficients of a run are drawn from before any data of a window: ``{"k_goal": (mean, sd),
    "k_col": (mean, sd), "k_col_family", "law"}`` (1/s, m/s^2). ``law`` is ``"population law"`` when the run
    learned them (``BNSPConfig.learn_population``: read from its checkpoint, :meth:`models.bnsp.BNSP.goal_law` and
    ``col_law``), else ``"prior"`` (its config's; the defaults' for a directory without ``config.json``)."""
    from bnsp_pyro.nets import k_col_moments
    from inference.api import Forecaster

    cfg = _model_config(run)
    if not cfg.learn_population or not (Path(run) / "config.json").exists():
        pr = cfg.priors
        return {"k_goal": (pr.k_goal_mean, pr.k_goal_sd), "k_col": (pr.k_col_mean, pr.k_col_sd),
                "k_col_family": pr.k_col_family, "law": "prior"}
    model = Forecaster.load(run).model
    family = cfg.priors.k_col_family
    return {"k_goal": tuple(float(v) for v in model.goal_law()),
            "k_col": k_col_moments(*(float(v) for v in model.col_law()), family), "k_col_family": family,
            "law": "population law"}


def _coefficient_laws(ctx) -> dict:
    """The coefficient laws' keyword arguments of :func:`bnsp_pyro.plots.explanation_figure` (:func:`coefficient_laws`,
    read once per run)."""
    if ctx.laws is None:
        ctx.laws = coefficient_laws(ctx.run)
    laws = ctx.laws
    return {**_k_env_prior(ctx), "k_goal_prior": laws["k_goal"], "k_col_prior": laws["k_col"],
            "k_col_family": laws["k_col_family"], "prior_law": laws["law"]}


def _range_m(ctx) -> float:
    """The run's neighbour range, m."""
    return _model_config(ctx.run).physics.neighbour_radius_m


def explain_agent(ctx: RunDiagnostics, i: int):
    """The force-explanation Figure of agent row ``i``."""
    from bnsp_pyro.plots import explanation_figure

    return explanation_figure(**agent_view(ctx, i))


def force_table(ctx: RunDiagnostics, i: int):
    """Per step: median |F| of each force with its 90% band, k_goal median/band, dominant force (pandas)."""
    import pandas as pd

    post = ctx.dt["posterior"]
    rows = {}
    for name, key in (("goal", "F_goal"), ("collision", "F_col"), ("environment", "F_env")):
        mag = np.linalg.norm(post[key].isel(chain=0, agent=i).values, axis=-1)  # [K, F]
        lo, med, hi = np.quantile(mag, [0.05, 0.5, 0.95], axis=0)
        rows[f"|F_{name}| median"], rows[f"|F_{name}| 5%"], rows[f"|F_{name}| 95%"] = med, lo, hi
    kg = post["k_goal"].isel(chain=0, agent=i).values
    rows["k_goal median"], rows["k_goal 5%"], rows["k_goal 95%"] = np.quantile(kg, [0.5, 0.05, 0.95], axis=0)
    df = pd.DataFrame(rows, index=pd.Index(post["step"].values, name="step"))
    meds = df[["|F_goal| median", "|F_collision| median", "|F_environment| median"]].to_numpy()
    df["dominant"] = np.asarray(["goal", "collision", "environment"])[meds.argmax(1)]
    return df


def compare_agents(ctx: RunDiagnostics, agents: list[int]):
    """:func:`bnsp_pyro.plots.force_comparison_figure` of agent rows ``agents``."""
    from bnsp_pyro.plots import force_comparison_figure

    post = ctx.dt["posterior"]
    draws = {ctx.label(i): {k: post[k].isel(chain=0, agent=i).values for k in ("F_goal", "F_col", "F_env")}
             for i in agents}
    return force_comparison_figure(draws, title="force decomposition of " + " vs ".join(draws))


def calibration_table(cal: dict):
    """``{name: calibration(...)}`` -> pandas table of coverage at :data:`LEVELS` and the KDE NLL."""
    import pandas as pd

    rows = {}
    for name, c in cal.items():
        row = {"K": c["K"]}
        for method in ("gaussian", "rank"):
            for q in LEVELS:
                j = int(np.argmin(np.abs(np.asarray(c["levels"]) - q)))
                row[f"{method} {q:.0%}"] = c[method][j] if method in c else np.nan
        row["KDE NLL"] = c.get("kde_nll", np.nan)
        rows[name] = row
    return pd.DataFrame(rows).T.rename_axis("predictions")


def aleatoric_vs_epistemic(ctx: RunDiagnostics, i: int, num_samples: int | None = None, seed: int = 0) -> dict:
    """Forecast agent row ``i``'s window twice, phase 1 only and phase 1+2, same seed and goals.

    Returns:
        ``{"aleatoric": [K, F, 2], "full": [K, F, 2]}`` world units.
    """
    import torch

    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.api import Forecaster
    from inference.forecast import forecast

    if ctx.windows is None:
        raise DataError(f"{ctx.run}: cannot re-forecast without the data ({ctx.note})")
    fc = Forecaster.load(ctx.run)
    cfg, model = fc.cfg, fc.model
    K = int(num_samples or ctx.pred.num_samples)
    w, a = ctx.rows[i]
    win = ctx.windows.index([int(w)])
    grid = grid_for_scenes(win.scenes, cfg.model.physics)
    out = {}
    chosen = fc.policy.resolve(win)
    for key, residual in (("aleatoric", False), ("full", True)):
        torch.manual_seed(seed)
        goals = _goals(ctx, fc, seed)
        pred = forecast(model, win, grid, K, residual=residual, goals=goals, goal_gain=chosen["goal_gain"],
                        velocity_steps=chosen["velocity_steps"])  # [K, 1, A, F, 2] world
        out[key] = pred[:, 0, int(a)].numpy()
    return out


def _goals(ctx, fc, seed):
    if ctx.pred.meta.get("goals") == "oracle" or not (ctx.run / "goal_sampler.pt").is_file():
        return "oracle"
    from inference.goals import model_goals

    return model_goals(fc.sampler, fc.policy, seed=seed)


def aleatoric_vs_epistemic_figure_for(ctx: RunDiagnostics, i: int, num_samples: int | None = None, seed: int = 0):
    """:func:`bnsp_pyro.plots.aleatoric_vs_epistemic_figure` of agent row ``i`` (world units)."""
    from bnsp_pyro.plots import aleatoric_vs_epistemic_figure

    both = aleatoric_vs_epistemic(ctx, i, num_samples, seed)
    oracle = " (ORACLE goals)" if ctx.pred.meta.get("goals") == "oracle" else ""
    view = agent_view(ctx, i)  # the same neighbours, back in world units
    to_world = ctx.windows.scenes[int(ctx.windows.scene_idx[ctx.rows[i][0]])].transform.to_world
    nb = view.get("neighbours")
    return aleatoric_vs_epistemic_figure(both["aleatoric"], both["full"], ctx.pred.obs[i], ctx.pred.gt[i],
                                         units=ctx.units, neighbours=None if nb is None else to_world(nb),
                                         title=f"agent {ctx.label(i)}: aleatoric vs epistemic{oracle}")


def counterfactual_for(ctx: RunDiagnostics, i: int, remove=None, num_samples: int | None = None, seed: int = 0):
    """Agent row ``i`` forecast again without one neighbour (default: the one with the largest attributed collision
    force on her; an agent id of her window, or ``"environment"``), same goals and random numbers
    (:func:`inference.counterfactual.counterfactual`).

    Returns:
        :class:`inference.counterfactual.Counterfactual` (world units).
    """
    import torch

    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.api import Forecaster
    from inference.counterfactual import ENVIRONMENT, counterfactual
    from inference.forecast import draw_goals, oracle_goals

    if ctx.windows is None:
        raise DataError(f"{ctx.run}: cannot re-forecast without the data ({ctx.note})")
    fc = Forecaster.load(ctx.run)
    K = int(num_samples or ctx.pred.num_samples)
    w, a = (int(x) for x in ctx.rows[i])
    win = ctx.windows.index([w])
    goals = _goals(ctx, fc, seed)
    goals = oracle_goals(win, K) if isinstance(goals, str) else draw_goals(win, goals, K)  # [K, 1, A, 2] px
    slot = remove
    if remove is not None and remove != ENVIRONMENT:
        ids = win.agent_id[0].tolist()
        if int(remove) not in ids:
            raise DataError(f"agent {remove} is not in the window of {ctx.label(i)} (agents {ids})")
        slot = ids.index(int(remove))
    torch.manual_seed(seed)
    return counterfactual(fc.model, win, grid_for_scenes(win.scenes, fc.cfg.model.physics), 0, a, goals,
                          fc.policy.resolve(win), remove=slot, seed=seed)


def counterfactual_figure_for(ctx: RunDiagnostics, i: int, remove=None, num_samples: int | None = None, seed: int = 0):
    """:func:`bnsp_pyro.plots.counterfactual_figure` of :func:`counterfactual_for` (world units)."""
    from bnsp_pyro.plots import counterfactual_figure

    cf = counterfactual_for(ctx, i, remove, num_samples, seed)
    what = "the environment" if cf.removed == "environment" else f"neighbour {cf.removed}"
    oracle = " (ORACLE goals)" if ctx.pred.meta.get("goals") == "oracle" else ""
    attr = "" if cf.attribution is None else (f"; attributed force {cf.attribution:.3g} px/s^2 (90%: "
                                              f"{cf.attribution_band[0]:.3g} to {cf.attribution_band[1]:.3g})")
    return counterfactual_figure(cf.factual.numpy(), cf.counterfactual.numpy(), ctx.pred.obs[i], ctx.pred.gt[i],
                                 removed=what, shift=cf.shift, units=ctx.units,
                                 removed_history=None if cf.removed_history is None else cf.removed_history.numpy(),
                                 force_per_step=None if cf.attribution_per_step is None
                                 else cf.attribution_per_step.numpy(),
                                 title=f"agent {ctx.label(i)} without {what}{oracle}{attr}")


# ------------------------------------------------------------------------------------ ArviZ
def _arviz():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # matplotlib.style.core is deprecated in 3.11; SquareRootScale
        import matplotlib.style.core  # noqa: F401 - arviz_plots 0.8 needs it with matplotlib 3.11 (STACK.md)
        import arviz_plots
        import arviz_stats

    return arviz_plots, arviz_stats


def chosen_posterior(ctx: RunDiagnostics, agents: list[int], var_names=("k_goal", "k_env")):
    """A DataTree of ``posterior`` restricted to ``agents``, the agent coordinate = ``SCENE:FRAME:ID``."""
    import xarray as xr

    ds = ctx.dt["posterior"].to_dataset()[list(var_names)]
    ds = ds.drop_vars([c for c in ("scene", "frame", "agent_id") if c in ds.coords])
    if "agent" in ds.dims:
        ds = ds.isel(agent=agents).assign_coords(agent=[ctx.label(i) for i in agents])
    else:
        ds = ds.drop_vars([c for c in ("agent",) if c in ds.coords])
    return xr.DataTree.from_dict({"posterior": ds})


def summary_table(ctx: RunDiagnostics, agents: list[int]):
    """``arviz_stats.summary`` (kind ``stats``) of ``k_goal`` of ``agents`` and ``k_env`` (pandas).

    Only the statistics: the K draws are independent draws of an amortised guide (one "chain"), so
    R-hat and MCMC ESS have no meaning here.
    """
    _, azs = _arviz()
    return azs.summary(chosen_posterior(ctx, agents), var_names=["k_goal", "k_env"], kind="stats")


def forest_figure(ctx: RunDiagnostics, agents: list[int]):
    azp, _ = _arviz()
    import matplotlib.pyplot as plt

    pc = azp.plot_forest(chosen_posterior(ctx, agents, ("k_goal",)), var_names=["k_goal"],
                         point_estimate="median", ci_probs=(0.5, 0.9), figure_kwargs={"figsize": (8, 2.2 + 0.28 * 12 * len(agents))})
    fig = plt.gcf()
    fig.axes[-1].set_xlabel("k_goal [1/s] (point: median; thick/thin: 50%/90% interval)")
    fig.suptitle("posterior of the goal coefficient per step")
    return fig


def k_env_figure(ctx: RunDiagnostics):
    azp, _ = _arviz()
    import matplotlib.pyplot as plt

    pc = azp.plot_dist(chosen_posterior(ctx, [], ("k_env",)), var_names=["k_env"], figure_kwargs={"figsize": (6, 4)})
    del pc
    fig = plt.gcf()
    fig.axes[0].set_xlabel(f"k_env [{_k_env_prior(ctx)['k_env_unit']}] (global environment coefficient)")
    fig.axes[0].set_title(f"k_env: posterior draws (K={ctx.pred.num_samples}), 89% interval")
    return fig


def speeds(pos, last_obs) -> np.ndarray:
    """Per-step speed |p_t - p_{t-1}| / dt from the last observed position: [..., F, 2] -> [..., F]."""
    from bnsp_pyro.data import DT

    full = np.concatenate([np.broadcast_to(last_obs, pos.shape[:-2] + (1, 2)), pos], -2)
    return np.linalg.norm(np.diff(full, axis=-2), axis=-1) / DT


def ppc_figure(ctx: RunDiagnostics):
    """``arviz_plots.plot_ppc_dist`` of the per-step speed (all agents and steps pooled)."""
    azp, _ = _arviz()
    import arviz_base as azb
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    pos = ctx.dt["posterior_predictive"]["pos"].values  # [1, K, N, F, 2]
    obs = ctx.pred.obs[:, -1:]  # [N, 1, 2]
    sim = speeds(pos, obs[None, None])
    real = speeds(ctx.pred.gt, obs)
    tree = azb.from_dict({"posterior_predictive": {"speed": sim}, "observed_data": {"speed": real}},
                         dims={"speed": ["agent", "step"]})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        azp.plot_ppc_dist(tree, num_samples=min(50, sim.shape[1]), figure_kwargs={"figsize": (7, 4.5)})
    fig = plt.gcf()
    ax = fig.axes[0]
    ax.set_xlabel(f"speed per step [{ctx.units}/s] (all agents and steps)")
    ax.set_ylabel("density")
    ax.set_title("posterior predictive check: per-step speed")
    ax.legend([Line2D([], [], color="C0", alpha=0.5), Line2D([], [], color="k")],
              ["one posterior predictive draw", "observed"], fontsize=8)
    return fig


# ------------------------------------------------------------------------------------ the CLI
def _md_table(df, floatfmt="{:.3g}") -> str:
    cols = [str(df.index.name or "")] + [str(c) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        cells = [floatfmt.format(v) if isinstance(v, (float, np.floating)) else str(v) for v in row.tolist()]
        lines.append("| " + " | ".join([str(idx)] + cells) + " |")
    return "\n".join(lines)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m inference.diagnostics", description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True, help="run directory holding posterior.nc and predictions.npz")
    ap.add_argument("--agent", action="append", default=[], metavar="SCENE:FRAME:ID",
                    help="pedestrian to explain (repeatable; default: the largest collision forces)")
    ap.add_argument("--num-agents", type=int, default=DEFAULT_NUM_AGENTS, help="how many to pick by default")
    ap.add_argument("--no-reforecast", action="store_true", help="skip the re-forecasts (aleatoric vs epistemic, counterfactual)")
    ap.add_argument("--num-samples", type=int, help="K of the re-forecast (default: K of predictions.npz)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="output folder (default DIR/figures)")
    return ap.parse_args(argv)


@cli_errors
def main(argv=None) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bnsp_pyro.plots import coverage_figure

    args = parse_args(argv)
    t0 = time.time()
    ctx = load_run_diagnostics(args.run)
    out = Path(args.out) if args.out else ctx.run / "figures"
    out.mkdir(parents=True, exist_ok=True)
    agents = [find_agent(ctx, a) for a in args.agent] or pick_agents(ctx, max(args.num_agents, 1))
    figures: list[tuple[str, str]] = []  # (caption, file name)

    def save(fig, name, caption):
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figures.append((caption, name))

    notes = [ctx.note] if ctx.note else []
    for i in agents:
        tag = ctx.label(i).replace(":", "_")
        save(explain_agent(ctx, i), f"explain_{tag}.png", f"force explanation, agent {ctx.label(i)}")
        if not args.no_reforecast:
            if ctx.windows is None:
                notes.append(f"aleatoric vs epistemic skipped for {ctx.label(i)}: {ctx.note}")
            else:
                save(aleatoric_vs_epistemic_figure_for(ctx, i, args.num_samples, args.seed),
                     f"aleatoric_vs_epistemic_{tag}.png", f"aleatoric vs epistemic, agent {ctx.label(i)}")
                try:
                    save(counterfactual_figure_for(ctx, i, None, args.num_samples, args.seed),
                         f"counterfactual_{tag}.png",
                         f"counterfactual: agent {ctx.label(i)} without her most-attributed neighbour")
                except ValueError as err:  # no neighbour in her forecast
                    notes.append(f"counterfactual skipped for {ctx.label(i)}: {err}")
    save(forest_figure(ctx, agents), "k_goal_forest.png", "k_goal per step (ArviZ plot_forest)")
    save(k_env_figure(ctx), "k_env_dist.png", "k_env (ArviZ plot_dist)")
    save(ppc_figure(ctx), "ppc_speed.png", "posterior predictive check of the per-step speed (ArviZ plot_ppc_dist)")
    summ = summary_table(ctx, agents)
    summ.to_csv(out / "summary.csv")

    # calibration
    cal = {"phase 1+2": calibration(ctx.pred.pred, ctx.pred.gt)}
    if ctx.phase1 is not None:
        cal["phase 1 only"] = calibration(ctx.phase1.pred, ctx.phase1.gt)
    curves, labels = [], []
    for name, c in cal.items():
        if "gaussian" not in c:
            notes.append(f"{name}: K = {c['K']} < 3 samples, no calibration curve")
            continue
        method = "gaussian"
        curves.append(c[method])
        labels.append(f"{name}, K={c['K']} ({method} regions)")
        if name == "phase 1+2" and method == "gaussian":
            ps = np.asarray(c["gaussian_per_step"])  # [L, F]
            for lo, hi in ((0, 4), (8, 12)):
                curves.append(ps[:, lo:hi].mean(1))
                labels.append(f"{name}, steps {lo + 1}-{hi} only")
    save(coverage_figure(GRID, curves, labels=labels), "coverage.png", "calibration of the predicted positions")
    if ctx.pred.meta.get("selection") != "best-of-k" or ctx.pred.meta.get("goals") == "oracle":
        notes.append("these predictions use an ORACLE (goals or per-step selection): their calibration is not a forecast's")

    index = _write_index(out, ctx, agents, figures, cal, summ, notes)
    written = [str(out / f) for _, f in figures] + [str(out / "summary.csv"), str(index)]
    print(f"wrote {len(figures)} figures, summary.csv and index.md to {out}")
    for n in notes:
        print(f"note: {n}")
    return {"out": str(out), "files": written, "agents": [ctx.label(i) for i in agents],
            "calibration": {k: {kk: (vv.tolist() if isinstance(vv, np.ndarray) else vv) for kk, vv in v.items()}
                            for k, v in cal.items()},
            "wall_time_s": time.time() - t0}


def _write_index(out: Path, ctx, agents, figures, cal, summ, notes) -> Path:
    meta = ctx.pred.meta
    lines = [f"# Diagnostics of run `{ctx.run.name}`", "",
             f"Data `{meta.get('data')}` split `{meta.get('split')}`, {len(ctx.pred)} scored agents, K = "
             f"{ctx.pred.num_samples}, goals `{meta.get('goals')}`, neighbours `{meta.get('neighbours')}`, "
             f"selection `{meta.get('selection')}`, positions in {ctx.units}, forces in px/s^2 (model frame).", "",
             "Explained agents (`SCENE:FRAME:ID`, mean collision-force magnitude px/s^2): "
             + ", ".join(f"`{ctx.label(i)}` ({collision_strength(ctx)[i]:.3g})" for i in agents), ""]
    lines += ["## Calibration", "",
              "Coverage = fraction of true positions (all agents and steps) inside the central predictive region "
              "of the given mass; 'gaussian' = Hotelling ellipse of a Gaussian fit to the K samples, 'rank' = "
              "distribution-free rank of the truth among the pooled samples (definitions: "
              "`inference/diagnostics.py`). KDE NLL: Gaussian KDE of the samples, Scott's rule, log-density "
              f"clipped at {LOG_PDF_FLOOR:g}, nats with densities per {ctx.units}^2.", "",
              "| predictions | K | " + " | ".join(f"gaussian {q:.0%}" for q in LEVELS) + " | "
              + " | ".join(f"rank {q:.0%}" for q in LEVELS) + " | KDE NLL |",
              "|" + "---|" * (3 + 2 * len(LEVELS))]
    for name, c in cal.items():
        def at(method, q):
            if method not in c:
                return "n/a (K < 3)"
            return f"{c[method][int(np.argmin(np.abs(np.asarray(c['levels']) - q)))]:.3f}"
        nll = f"{c['kde_nll']:.3f}" if "kde_nll" in c else "n/a (K < 3)"
        lines.append(f"| {name} | {c['K']} | " + " | ".join(at("gaussian", q) for q in LEVELS) + " | "
                     + " | ".join(at("rank", q) for q in LEVELS) + f" | {nll} |")
    lines += ["", "## Figures", ""]
    for caption, name in figures:
        lines += [f"### {caption}", "", f"![{caption}]({name})", ""]
    lines += ["## Posterior summary (arviz_stats.summary, kind='stats')", "",
              "Draws are independent samples of the amortised guide (one chain): R-hat/ESS do not apply. "
              "Also in `summary.csv`.", "", _md_table(summ), ""]
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path = out / "index.md"
    path.write_text("\n".join(lines))
    return path


if __name__ == "__main__":
    main()
