"""Training configuration: frozen dataclasses with every default, named budgets, JSON round trip, CLI overrides."""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from bnsp_pyro.errors import DataError
from bnsp_pyro.nets import K_COL_FAMILIES
from bnsp_pyro.physics import ENV_MIN_DIST_M, ENV_RANGE_M, ENV_REDUCES, PhysicsConfig
from inference.policy import PolicySearch
from models.bnsp import BNSPConfig, PriorConfig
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
    threads: int = 1                # torch CPU threads (0 = torch's default). One, because small LSTM steps run
                                    # many times slower with two threads on a loaded 2-core machine
    phase0_steps: int = 9000        # goal sampler (phase 0) SVI steps, every ensemble member in each; 0 = no goal
                                    # sampler (forecasts then need --goals oracle)
    phase0_batch_size: int = 256    # scored agents per member per phase-0 SVI step (512 until 2026-12-22: 256 trains
                                    # 1.4x faster, validation endpoint FDE as good, docs/goal_sampler.md)
    lr_phase0: float = 1e-3         # constant: 3000 steps at 2e-3 decaying to 1e-4 cost 0.014/0.035 m on zara2
                                    # (docs/goal_sampler.md)
    phase0_evals: int = 6           # validations of phase 0 (the best is kept; early stopping after `patience`)
    batch_size: int = 16            # windows per SVI step
    phase1_steps: int = 200
    phase2_steps: int = 600         # cheap (one-step residuals); the zero-initialised CVAE needs a few hundred
    lr_phase1: float = 2e-3
    lr_phase2: float = 1e-3
    lr_env: float = 0.05            # q(k_env)'s two scalars (mu_env in prior sds, log sigma_env): at lr_phase1 they
                                    # would move 0.2 prior sd in 200 steps, i.e. never leave the prior
    lr_goal_offset: float | None = None  # own rate for the Goal Network's output bias (a global shift of every
                                    # k_goal mean, in prior sds); None = lr_phase1
    alternate_every: int = 1        # Algorithm 1: alternate goal net <-> collision net + env every N steps
    eval_every: int = 25
    checkpoint_every: int = 25
    patience: int = 6               # evaluations without validation improvement before stopping
    val_windows: int = 64           # seeded subset of the validation split used for model selection
    val_samples: int = 5            # K for validation best-of-K ADE of phase 1's model selection
    phase1_schedule: str = "alternate"  # "alternate": the Goal Network and the Collision Network + q(k_env) alternate
                                    # every step on the true endpoints. "algorithm1" (paper Algorithm 1's order): the
                                    # Goal Network on the true endpoints, then the Collision Network + q(k_env) with it
                                    # frozen, on one goal-sampler draw per agent, selected on validation best-of-K with
                                    # the sampler's goals. On zara1 validation neither beat the other beyond noise and
                                    # "alternate" calibrates better (docs/tried.md, 2026-12-22 fourth session)
    collision_steps: int | None = None  # SVI steps of the collision stage ("algorithm1"); None = phase1_steps
    phase1_likelihood: str = "one_step"  # "rollout" (paper eq. 373): each window's 12 steps rolled out from its last
                                    # observed state and scored against the observed future. "one_step": every step
                                    # restarts from the observed state before it (the transition likelihood of the
                                    # SDE; models.bnsp.RolloutBatch.forced). "one_step_collision": one-step on the
                                    # Collision Network + q(k_env) steps only. Forecasts always roll out.
    test_samples: int = 20          # K for the final test evaluation (best-of-20)
    eval_chunk: int = 32            # windows per forward pass when evaluating
    test_windows: int | None = None  # test windows forecast at the end: None = the whole split (every benchmark
                                    # table); a number = a seeded subset of that many, said so in the output
    test_extras: bool = True        # also forecast the test split with phase 1 only and with ORACLE goals
    policy_search: PolicySearch = field(default_factory=PolicySearch)  # forecast-time choices tried on validation
    model: BNSPConfig = field(default_factory=BNSPConfig)
    goal: GoalSamplerConfig = field(default_factory=GoalSamplerConfig)


# Named budgets: overrides of TrainConfig's defaults that scale every phase and the policy search together.
# ``default`` is the configuration of the benchmark tables; ``quick`` checks a change end to end in about a minute;
# ``demo`` shows what the model learns in a few minutes. Explicit step flags override a budget's steps.
BUDGETS: dict[str, dict] = {
    "default": {},
    "quick": {"phase0_steps": 200, "phase1_steps": 30, "phase2_steps": 30, "eval_every": 15, "checkpoint_every": 15,
              "val_windows": 16, "test_windows": 24, "test_extras": False, "goal": {"members": 1},
              "policy_search": {"goal_gains": [1.0], "velocity_steps": [1, 2, 4], "latent_scales": [1.0],
                                "val_windows": 16, "num_candidates": 200}},
    "demo": {"phase0_steps": 600, "phase1_steps": 60, "phase2_steps": 60, "eval_every": 20, "checkpoint_every": 20,
             "val_windows": 24, "test_windows": 48, "test_extras": False, "goal": {"members": 1},
             "policy_search": {"goal_gains": [1.0], "velocity_steps": [1, 2, 4], "latent_scales": [1.0],
                               "val_windows": 24, "num_candidates": 500}},
}


def budget_for_steps(phase1_steps: int | None) -> str:
    """The budget a run with only explicit step flags gets: the smallest whose phase 1 is at least as long (so a
    tiny run gets a tiny policy search and one goal sampler), ``default`` without a phase-1 flag."""
    if phase1_steps is None:
        return "default"
    fits = [(budget_config(n).phase1_steps, n) for n in BUDGETS if budget_config(n).phase1_steps >= phase1_steps]
    return min(fits)[1] if fits else "default"


def to_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)


# Sections that define what a trained model computes: a saved config must state every field, so that a run made
# before a field existed fails to load instead of running under today's default (configs given by users are merged
# onto the defaults first, and are complete).
COMPLETE = (PhysicsConfig, PriorConfig)
# Fields whose value before they existed is known (any section): a saved config without one was made with it.
BEFORE = {(PriorConfig, "k_col_family"): "normal", (BNSPConfig, "learn_population"): False,
          (TrainConfig, "phase1_likelihood"): "rollout",
          # the disc's radius and floor: unused by the box rule ("mean") that every run saved before them has
          (PhysicsConfig, "env_range_m"): ENV_RANGE_M, (PhysicsConfig, "env_min_dist_m"): ENV_MIN_DIST_M}


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise DataError(f"{where}: expected a JSON object for {cls.__name__}")
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(names)
    if unknown:
        raise DataError(f"{where}: unknown {cls.__name__} keys {sorted(unknown)}")
    missing = set(names) - set(d)
    d = {**{k: BEFORE[cls, k] for k in missing if (cls, k) in BEFORE}, **d}
    missing = set(names) - set(d)
    if missing and cls in COMPLETE:
        raise DataError(f"{where}: missing {cls.__name__} keys {sorted(missing)}")
    kw = {}
    for k, v in d.items():
        default = getattr(cls(), k)  # every field has a default
        if dataclasses.is_dataclass(default):
            kw[k] = _build(type(default), v, where)
        elif isinstance(default, tuple):
            if not isinstance(v, (list, tuple)):
                raise DataError(f"{where}: {cls.__name__}.{k}: expected a list, got {v!r}")
            kw[k] = tuple(v)
        else:
            kw[k] = v
    return cls(**kw)


def merge(base: dict, over: dict) -> dict:
    """``base`` with ``over`` applied, nested dicts merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def from_dict(d: dict, where: str = "config") -> TrainConfig:
    cfg = _build(TrainConfig, d, where)
    if cfg.model.priors.k_col_family not in K_COL_FAMILIES:
        raise DataError(f"{where}: model.priors.k_col_family must be one of {list(K_COL_FAMILIES)}, "
                        f"got {cfg.model.priors.k_col_family!r}")
    if cfg.model.physics.env_reduce not in ENV_REDUCES:
        raise DataError(f"{where}: model.physics.env_reduce must be one of {list(ENV_REDUCES)}, "
                        f"got {cfg.model.physics.env_reduce!r}")
    return cfg


def budget_config(name: str) -> TrainConfig:
    """TrainConfig at a named budget (:data:`BUDGETS`)."""
    if name not in BUDGETS:
        raise DataError(f"--budget: unknown budget {name!r} (choose from {', '.join(BUDGETS)})")
    return from_dict(merge(to_dict(TrainConfig()), BUDGETS[name]), f"budget {name}")


def load_config(path: str | None, budget: str = "default") -> TrainConfig:
    """The budget's config, with a JSON file's fields (any subset, nested sections too) on top."""
    base = budget_config(budget)
    if path is None:
        return base
    p = Path(path)
    if not p.exists():
        raise DataError(f"{path}: no such config file")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: not valid JSON ({err.msg} at line {err.lineno})") from None
    if not isinstance(d, dict):
        raise DataError(f"{path}: expected a JSON object of TrainConfig fields")
    return from_dict(merge(to_dict(base), d), str(path))
