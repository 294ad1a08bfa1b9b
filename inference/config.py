"""Training configuration: frozen dataclasses with every default, JSON round trip, CLI overrides."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from bnsp_pyro.errors import DataError
from models.bnsp import BNSPConfig
from models.goal_sampler import GoalSamplerConfig


@dataclass(frozen=True)
class TrainConfig:
    """``python -m inference.svi`` settings (steps are SVI steps; a batch is ``batch_size`` windows).

    Learning rates: the paper uses Adam with 3e-6..3e-5 (forces) and 1e-7..1e-6 (CVAE) for days of
    GPU training; these defaults (2e-3, 1e-3, Adam with gradient-norm clipping) converge in minutes on a CPU.
    """

    data: str = "synthetic"
    seed: int = 0
    device: str = "cpu"
    threads: int = 1                # torch CPU threads (0 = torch's default). One is the safe default: on a
                                    # loaded 2-core machine two threads made small LSTM steps 50-100x slower
    phase0_steps: int = 9000        # goal sampler (phase 0); 0 = none (forecasts then need --goals oracle). 9000
                                    # against 3000 (same seed): validation lower on eth, hotel, zara1, zara2
                                    # (benchmarks/results/goal_steps/)
    phase0_batch_size: int = 512    # scored agents per phase-0 SVI step
    lr_phase0: float = 1e-3
    batch_size: int = 16            # windows per SVI step
    phase1_steps: int = 200
    phase2_steps: int = 600        # cheap (one-step residuals); the zero-initialised CVAE needs a few hundred
    lr_phase1: float = 2e-3
    lr_phase2: float = 1e-3
    lr_env: float = 0.05            # q(k_env)'s two scalars (mu_env in prior sds, log sigma_env): at lr_phase1 they
                                    # could move 0.2 prior sd in 200 steps, i.e. never leave the prior
    lr_goal_offset: float | None = None  # own rate for the Goal Network's output bias, i.e. a global shift of every
                                    # k_goal mean (in prior sds); None = lr_phase1. At lr_phase1 that shift moves
                                    # ~0.03 in 200 steps; benchmarks/recovery.py uses 0.01 (recovers k_goal)
    alternate_every: int = 1        # Algorithm 1: alternate goal net <-> collision net + env every N steps
    eval_every: int = 25
    checkpoint_every: int = 25
    patience: int = 6               # evaluations without validation improvement before stopping
    val_windows: int = 64           # seeded subset of the validation split used for model selection
    val_samples: int = 5            # K for validation best-of-K ADE (model goals, or oracle goals without phase 0)
    test_samples: int = 20          # K for the final test evaluation (best-of-20)
    eval_chunk: int = 32            # windows per forward pass when evaluating
    goal_gains: tuple[float, ...] = (1.0, 1.25, 1.5, 2.0)  # forecast-time gains c on q(k_goal) (every k_goal draw
                                    # times c; phase 1 learns it with TRUE endpoints as goals), the one with the lowest
                                    # best-of-K ADE on validation (model goals) kept after phase 2; (1.0,) = as trained.
                                    # Chosen so on the fe56df3 table's runs: eth 1.5, hotel 1.25, SDD 1.5, others 1
                                    # (benchmarks/results/goal_gain/)
    velocity_steps: tuple[int, ...] = (1, 2, 4)  # forecast-time windows n of the rollout's initial velocity (the
                                    # mean of the last n observed steps; trained with n = 1), scored with the gains on
                                    # the same validation subset; the forecast's n among them by ``velocity_rule``;
                                    # (1,) = as trained
    velocity_rule: str = "history"  # how the forecast picks n (and c) for a split: "history" = the window whose
                                    # extrapolation inside that split's own observed histories errs least
                                    # (inference.forecast.history_backtest; no future read), then the gain with the
                                    # lowest validation ADE at that n; "validation" = the (c, n) pair chosen on
                                    # validation (runs saved before this field existed load as "validation")
    phase1_velocity_steps: int = 1  # window n of the initial velocity phase 1 trains and validates with (the
                                    # rollout's first velocity = mean of the last n observed steps); 1 = the paper's
                                    # last step. The forecast-time n is then chosen among ``velocity_steps``
    gain_val_windows: int = 192     # seeded subset of the validation split for that choice (K = test_samples)
    test_extras: bool = True        # also forecast the test split with phase 1 only and with ORACLE goals (two
                                    # more passes; benchmarks/accuracy.py turns them off on large scenes)
    model: BNSPConfig = field(default_factory=BNSPConfig)
    goal: GoalSamplerConfig = field(default_factory=GoalSamplerConfig)


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise DataError(f"{where}: expected a JSON object for {cls.__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise DataError(f"{where}: unknown {cls.__name__} keys {sorted(unknown)}")
    kw = {}
    for k, v in d.items():
        default = getattr(cls(), k)  # every field has a default
        if dataclasses.is_dataclass(default):
            kw[k] = _build(type(default), v, where)
        elif isinstance(default, tuple):
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


# Goal-sampler fields that every saved run config holds (``to_dict`` writes them all, and they predate the neighbour
# code): a goal section with all of them is a saved run's, not a user's partial override.
_SAVED_GOAL_KEYS = ("hist_hidden", "feat_dim", "enc_hidden", "dec_hidden", "z_dim", "length_scale_px", "rotate",
                    "sigma_goal_px", "latent_scale", "num_candidates", "kmeans_iters")


def from_dict(d: dict, where: str = "config") -> TrainConfig:
    goal = d.get("goal") if isinstance(d, dict) else None
    if isinstance(goal, dict) and "social_neighbours" not in goal and all(k in goal for k in _SAVED_GOAL_KEYS):
        # a run saved before the goal sampler's neighbour code existed: its sampler reads the history only.
        # A user's config that names only a few goal fields keeps the default neighbour code.
        d = {**d, "goal": {**goal, "social_neighbours": 0}}
        goal = d["goal"]
    if isinstance(goal, dict) and "members" not in goal and all(k in goal for k in _SAVED_GOAL_KEYS):
        d = {**d, "goal": {**goal, "members": 1}}  # saved before seed ensembles existed: one goal sampler
        goal = d["goal"]
    if isinstance(goal, dict) and "scale_augment" not in goal and all(k in goal for k in _SAVED_GOAL_KEYS):
        d = {**d, "goal": {**goal, "scale_augment": 0.0}}  # saved before scale augmentation existed: trained without
    if isinstance(d, dict) and "velocity_rule" not in d and isinstance(goal, dict) \
            and all(k in goal for k in _SAVED_GOAL_KEYS):
        d = {**d, "velocity_rule": "validation"}  # saved before the history rule existed: forecast as it was
    return _build(TrainConfig, d, where)


def load_config(path: str | None) -> TrainConfig:
    if path is None:
        return TrainConfig()
    p = Path(path)
    if not p.exists():
        raise DataError(f"{path}: no such config file")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    return from_dict(d, str(path))
