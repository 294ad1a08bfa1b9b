"""The forecast policy: every forecast-time choice of a trained run, as data (``policy.json`` in the run directory).

A trained BNSP and its goal sampler hold learned parameters only. How a forecast uses them is decided here:

* ``goal_gains`` ``{n: c}``: the gain c on every ``k_goal`` draw (``q(k_goal_t) = Normal(c mu, c sigma)``) to use
  with initial-velocity window n. Phase 1 learns ``q(k_goal)`` with every agent's true endpoint as its goal; with
  K sampled goals a stronger or weaker pull could fit better; c = 1 unless the config asks for a validation search.
* ``velocity_steps``: the rollout's initial velocity is the mean of the last n observed steps. ``None`` = the
  history rule: for each split, n is the window (among the keys of ``goal_gains``) that best extrapolates inside
  that split's own observed histories (:func:`history_backtest`; no future read).
* ``latent_scale``: the goal sampler's prior scale at sampling time (1 = as trained; searchable on validation).
* ``num_candidates``, ``reducer``, ``order_by_bearing``, ``decollide``: how K goals are drawn from the sampler
  (candidates per agent and member, reduced to K by k-means or k-medians, sorted by bearing, permuted to lower the
  conflicts of the joint samples).

:func:`choose_policy` picks the searched fields on validation data only, with a search sized by the budget
(:class:`PolicySearch`; one candidate per field means no search). ``inference.predict`` and the benchmarks read
the policy with :func:`load_policy`; their flags override single fields with :func:`dataclasses.replace`.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from bnsp_pyro.data.batch import H_OBS, SceneWindows
from bnsp_pyro.errors import DataError
from bnsp_pyro.goal_reduction import REDUCERS

POLICY_FILE = "policy.json"

BACKTEST_HORIZONS = (1, 2)  # steps ahead each observed position is predicted from, inside the history
BACKTEST_LONGEST = H_OBS - 1 - max(BACKTEST_HORIZONS) - 1  # p^{j-h-n} must exist for j = H-2: n <= H - 4
BACKTEST_TIE = 1e-6  # relative and absolute (world units): closer backtest errors are a tie


@dataclass(frozen=True)
class ForecastPolicy:
    """How a trained run forecasts (module docstring). The defaults are the model as trained."""

    goal_gains: dict = field(default_factory=lambda: {1: 1.0})
    velocity_steps: int | None = None
    latent_scale: float = 1.0
    num_candidates: int = 3000
    reducer: str = "kmedians"
    order_by_bearing: bool = True
    decollide: bool = True

    def __post_init__(self):
        check_policy(self, "policy")

    def resolve(self, windows: SceneWindows) -> dict:
        """The concrete ``{"goal_gain", "velocity_steps"}`` for forecasting ``windows`` (plus ``"backtest"``, the
        history rule's errors by n, when the rule picked n). Reads only the windows' observed histories."""
        if self.velocity_steps is not None:
            n = int(self.velocity_steps)
            return {"goal_gain": float(self.goal_gains.get(n, 1.0)), "velocity_steps": n}
        choices = tuple(sorted(self.goal_gains))
        if len(choices) == 1:
            return {"goal_gain": float(self.goal_gains[choices[0]]), "velocity_steps": choices[0]}
        n, scores = history_velocity_window(windows, choices)
        return {"goal_gain": float(self.goal_gains[n]), "velocity_steps": n,
                "backtest": {str(k): v for k, v in scores.items()}}

    def override(self, goal_gain: float | None = None, velocity_steps: int | None = None,
                 num_candidates: int | None = None) -> "ForecastPolicy":
        """This policy with the given fields fixed (the CLI flags): a gain applies at every window."""
        p = self
        if velocity_steps is not None:
            check_velocity_steps(velocity_steps, "--velocity-steps")
            c = p.goal_gains.get(int(velocity_steps), 1.0)
            p = dataclasses.replace(p, goal_gains={int(velocity_steps): c}, velocity_steps=int(velocity_steps))
        if goal_gain is not None:
            p = dataclasses.replace(p, goal_gains={n: float(goal_gain) for n in p.goal_gains})
        if num_candidates is not None:
            p = dataclasses.replace(p, num_candidates=int(num_candidates))
        return p

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["goal_gains"] = {str(k): float(v) for k, v in sorted(self.goal_gains.items())}
        return d


@dataclass(frozen=True)
class PolicySearch:
    """What :func:`choose_policy` tries on validation (one value per field: nothing to choose)."""

    # Not searched by default (docs/policy.md): on the six runs of the 2026-12-22 table validation chose the
    # latent scale 1.0 everywhere, and the best gain beat c = 1 by at most 0.0012 m (hotel, univ). A user's config
    # can still list several values to search, e.g. goal_gains [1.0, 1.25, 1.5, 2.0], latent_scales [0.6, 0.8, 1.0].
    goal_gains: tuple[float, ...] = (1.0,)
    velocity_steps: tuple[int, ...] = (1, 2, 4)
    latent_scales: tuple[float, ...] = (1.0,)
    val_windows: int = 192       # seeded validation subset of the goal-gain search (K = the test K)
    num_candidates: int = 3000   # candidates per agent, pooled over the goal sampler's members (not searched)

    def __post_init__(self):
        for name in ("goal_gains", "latent_scales"):
            v = getattr(self, name)
            if not v or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in v):
                raise DataError(f"config: policy_search.{name}: expected a non-empty list of numbers > 0, got {list(v)!r}")
        for n in self.velocity_steps:
            check_velocity_steps(n, "config: policy_search.velocity_steps")
        if not self.velocity_steps:
            raise DataError("config: policy_search.velocity_steps: expected a non-empty list")
        if max(self.velocity_steps) > BACKTEST_LONGEST and len(self.velocity_steps) > 1:
            raise DataError(f"config: policy_search.velocity_steps: the history rule backtests windows up to "
                            f"{BACKTEST_LONGEST} steps inside the {H_OBS} observed positions, got "
                            f"{list(self.velocity_steps)}")
        if self.val_windows < 1 or self.num_candidates < 1:
            raise DataError("config: policy_search.val_windows and num_candidates must be >= 1")

    @property
    def size(self) -> int:
        return len(self.goal_gains)  # forecasts of the gain search (one n is scored)


# ----------------------------------------------------------------------------------------------------- checks, I/O
def check_velocity_steps(n, where: str) -> int:
    """``n`` as an int if the initial velocity can average the last n observed steps, else a one-line DataError."""
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= H_OBS - 1:
        raise DataError(f"{where}: expected an integer between 1 and {H_OBS - 1} ({H_OBS} observed positions), "
                        f"got {n!r}")
    return int(n)


def check_policy(p: ForecastPolicy, where: str) -> None:
    if not isinstance(p.goal_gains, dict) or not p.goal_gains:
        raise DataError(f"{where}: goal_gains must be a non-empty mapping of window n to gain c")
    for n, c in p.goal_gains.items():
        check_velocity_steps(n, f"{where}: goal_gains key")
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not c > 0 or c != c or c == float("inf"):
            raise DataError(f"{where}: goal_gains[{n}] must be a finite number > 0, got {c!r}")
    if p.velocity_steps is not None:
        check_velocity_steps(p.velocity_steps, f"{where}: velocity_steps")
    elif len(p.goal_gains) > 1 and max(p.goal_gains) > BACKTEST_LONGEST:
        raise DataError(f"{where}: the history rule backtests windows up to {BACKTEST_LONGEST} steps, got "
                        f"{sorted(p.goal_gains)}")
    if not isinstance(p.latent_scale, (int, float)) or not p.latent_scale > 0:
        raise DataError(f"{where}: latent_scale must be a number > 0, got {p.latent_scale!r}")
    if isinstance(p.num_candidates, bool) or not isinstance(p.num_candidates, int) or p.num_candidates < 1:
        raise DataError(f"{where}: num_candidates must be an integer >= 1, got {p.num_candidates!r}")
    if p.reducer not in REDUCERS:
        raise DataError(f"{where}: reducer must be one of {', '.join(REDUCERS)}, got {p.reducer!r}")


def policy_from_json(d: dict, where: str) -> ForecastPolicy:
    if not isinstance(d, dict):
        raise DataError(f"{where}: expected a JSON object")
    names = {f.name for f in dataclasses.fields(ForecastPolicy)}
    unknown = sorted(set(d) - names - {"selection"})
    if unknown:
        raise DataError(f"{where}: unknown policy keys {unknown}")
    kw = {k: v for k, v in d.items() if k in names}
    if "goal_gains" in kw:
        g = kw["goal_gains"]
        if not isinstance(g, dict):
            raise DataError(f"{where}: goal_gains must be an object of window n to gain c")
        try:
            kw["goal_gains"] = {int(k): v for k, v in g.items()}
        except ValueError:
            raise DataError(f"{where}: goal_gains keys must be integers, got {sorted(g)}") from None
    try:
        return ForecastPolicy(**kw)
    except DataError as err:
        raise DataError(f"{where}: {str(err).removeprefix('policy: ')}") from None


def save_policy(run: Path, policy: ForecastPolicy, selection: dict | None = None) -> Path:
    """Write ``run/policy.json`` (the policy and, under ``selection``, the validation scores it was chosen by)."""
    path = Path(run) / POLICY_FILE
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({**policy.to_json(), "selection": selection or {}}, indent=2))
    tmp.replace(path)
    return path


def load_policy(run: Path) -> ForecastPolicy:
    """The run's ``policy.json``; a one-line error when it is missing or malformed."""
    path = Path(run) / POLICY_FILE
    if not path.exists():
        raise DataError(f"{path}: missing: the run has not finished training (python -m inference.svi --resume "
                        f"--out {run}), or it was made by a version of bnsp-pyro before the forecast policy")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    return policy_from_json(d, str(path))


def load_selection(run: Path) -> dict:
    """The validation record ``policy.json`` keeps beside the policy (``{}`` when none)."""
    path = Path(run) / POLICY_FILE
    return json.loads(path.read_text()).get("selection", {}) if path.exists() else {}


# ----------------------------------------------------------------------------------------------- the history rule
def history_backtest(windows: SceneWindows, choices: tuple[int, ...]) -> dict[int, float]:
    """How well each initial-velocity window n extrapolates **inside the observed histories** (no future read).

    Every agent observed at all H history frames predicts its own observed positions ``p^j``, j = H-2 and H-1,
    from ``p^{j-h} + h v_n``, h in :data:`BACKTEST_HORIZONS`, ``v_n`` = the mean displacement of the n steps up
    to ``p^{j-h}``. Returns ``{n: mean error}`` (world units) pooled over those agents, windows and (j, h). On
    smoothly annotated tracks (UCY's interpolated splines) the one-step velocity extrapolates best; on jittery
    annotations a longer window averages the noise out.

    Raises:
        ValueError: a window too long for the backtest (n > H - 4), or no agent with a whole history.
    """
    H = H_OBS
    bad = [n for n in choices if not 1 <= int(n) <= BACKTEST_LONGEST]
    if bad:
        raise ValueError(f"history backtest: initial-velocity windows {bad} do not fit in {H} observed positions "
                         f"(at most {BACKTEST_LONGEST})")
    full = windows.mask[:, :, :H].all(-1)  # [W, A] observed at every history frame (what is known at prediction)
    if not bool(full.any()):
        raise ValueError("history backtest: no agent is observed at every history frame")
    x = windows.world[:, :, :H][full].double()  # [N, H, 2] world units, those of every reported error
    out = {}
    for n in choices:
        errs = []
        for j in (H - 2, H - 1):
            for h in BACKTEST_HORIZONS:
                a = j - h
                v = (x[:, a] - x[:, a - n]) / n
                errs.append((x[:, j] - (x[:, a] + h * v)).norm(dim=-1).mean())
        out[int(n)] = float(torch.stack(errs).mean())
    return out


def history_velocity_window(windows: SceneWindows, choices: tuple[int, ...]) -> tuple[int, dict[int, float]]:
    """The window n of :func:`history_backtest` with the smallest error; the first of ``choices`` within
    :data:`BACKTEST_TIE` of the smallest wins (exact tracks tie up to float32 rounding)."""
    scores = history_backtest(windows, choices)
    low = min(scores.values())
    best = next(n for n in choices if scores[int(n)] <= low * (1 + BACKTEST_TIE) + BACKTEST_TIE)
    return int(best), scores


def gains_by_window(rows: list[dict]) -> dict[int, float]:
    """``{n: c}``: at each window n the gain with the lowest validation best-of-K ADE among ``rows``
    (:func:`inference.forecast.goal_gain_scores`; the first such row wins ties, so list c = 1 first)."""
    out: dict[int, float] = {}
    best: dict[int, float] = {}
    for r in rows:
        n = int(r["velocity_steps"])
        if n not in best or r["ade"] < best[n]:
            best[n], out[n] = r["ade"], float(r["gain"])
    return out


# ---------------------------------------------------------------------------------------------- the choice itself
def choose_policy(model, sampler, val: SceneWindows, grid, search: PolicySearch, num_samples: int, seed: int,
                  chunk: int = 32, device="cpu", progress: bool = False, log=print) -> tuple[ForecastPolicy, dict]:
    """The forecast policy of a trained run, chosen on validation data only.

    The goal sampler's ``latent_scale`` first (best-of-20 endpoint error of a fixed validation subset, the whole
    ensemble drawing ``search.num_candidates`` and reducing them as the forecast does,
    :func:`inference.phase0.latent_scale_scores`), then, with goals drawn at that scale, the goal gain c
    (:func:`inference.forecast.goal_gain_scores` on ``search.val_windows`` seeded validation windows, best-of-K ADE
    with model goals and predicted neighbours) at the initial-velocity window n that the history rule picks on those
    validation histories; the chosen c serves every n of ``search.velocity_steps``. Without a goal sampler (oracle
    goals) nothing is chosen. The RNG state is put back, so that what follows does not depend on the search.

    Returns:
        (the policy, the selection record written beside it in ``policy.json``).
    """
    import pyro

    from inference.forecast import draw_goals, goal_gain_scores, seeded_windows
    from inference.goals import model_goals
    from inference.phase0 import latent_scale_scores

    t0 = time.time()
    base = ForecastPolicy(goal_gains={1: 1.0}, velocity_steps=None, num_candidates=search.num_candidates)
    if sampler is None:
        return dataclasses.replace(base, velocity_steps=1), {"note": "no goal sampler: oracle goals, nothing chosen"}
    rng = pyro.util.get_rng_state()
    record: dict = {}
    try:
        scale = float(search.latent_scales[0])
        if len(search.latent_scales) > 1:
            scores = latent_scale_scores(sampler, val, search.latent_scales, seed=seed,
                                         val_candidates=base.num_candidates, reducer=base.reducer)
            scale = float(min(scores, key=scores.get))
            record["latent_scale"] = {str(k): v for k, v in scores.items()}
            log("[policy] latent scale " + ", ".join(f"{k:g}: {v:.4f}" for k, v in scores.items())
                + f" (validation best-of-20 endpoint FDE) -> {scale:g}")
        policy = dataclasses.replace(base, latent_scale=scale)
        steps = tuple(int(n) for n in search.velocity_steps)
        if len(search.goal_gains) == 1:  # nothing to score: the history rule alone picks n at forecast time
            gains = {n: float(search.goal_gains[0]) for n in steps}
        else:
            sub = seeded_windows(val, search.val_windows, seed)
            # c is scored at the one window n the history rule picks on these validation histories, and that c
            # serves every n (a forecast's own split may pick another n): one forecast per gain, not per pair
            n_val = history_velocity_window(sub, steps)[0] if len(steps) > 1 else steps[0]
            log(f"[policy] goal gain c in {', '.join(f'{c:g}' for c in search.goal_gains)} at the initial-velocity "
                f"window n = {n_val} (the history rule on these validation histories) on {len(sub)} validation "
                f"windows ({int(sub.num_scored)} scored agents), best-of-{num_samples} ADE with model goals ...")
            goals = draw_goals(sub, model_goals(sampler, policy, seed=seed), num_samples, chunk=chunk)
            rows = goal_gain_scores(model, sub, grid, goals, search.goal_gains, num_samples, seed=seed, chunk=chunk,
                                    device=device, progress=progress, velocity_steps=(n_val,))
            c = gains_by_window(rows)[n_val]
            gains = {n: c for n in steps}
            record.update(goal_gain=rows, val_windows=len(sub), num_scored=int(sub.num_scored), scored_at_n=n_val)
            log("[policy] " + " | ".join(f"c={r['gain']:g}: {r['ade']:.4f}" for r in rows) + f" -> c = {c:g}")
    finally:
        pyro.util.set_rng_state(rng)
    policy = dataclasses.replace(policy, goal_gains=gains, velocity_steps=None if len(gains) > 1 else steps[0])
    record["elapsed_s"] = time.time() - t0
    return policy, record
