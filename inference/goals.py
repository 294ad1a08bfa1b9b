"""Goal sources for forecasting: the run's goal sampler (``model``) or the true endpoint (``oracle``)."""
from __future__ import annotations

from pathlib import Path

import torch

from bnsp_pyro.errors import DataError
from models.goal_sampler import GoalSampler, GoalSamplerConfig, observed_history

GOAL_SAMPLER_FILE = "goal_sampler.pt"


def member_file(m: int) -> str:
    """The checkpoint of member ``m`` of a seed ensemble (``GoalSamplerConfig.members``); member 0 is
    :data:`GOAL_SAMPLER_FILE`."""
    return GOAL_SAMPLER_FILE if m == 0 else f"goal_sampler_m{m}.pt"


def model_goals(sampler: GoalSampler, num_candidates: int | None = None, seed: int = 0):
    """``goals(win, K) -> [K, w, a, 2]`` px drawn by the goal sampler from the observed history alone."""
    gen = torch.Generator().manual_seed(seed)

    def fn(win, k):
        hist, rolled = observed_history(win)
        dev = sampler.latent_scale.device
        return sampler.sample(hist.to(dev), rolled.to(dev), k, num_candidates=num_candidates, generator=gen)

    return fn


def load_goal_sampler(run: Path, cfg: GoalSamplerConfig, device="cpu") -> GoalSampler:
    """The run's trained goal sampler; with ``cfg.members`` > 1 the other members of its seed ensemble in
    its :attr:`~models.goal_sampler.GoalSampler.pool`."""
    path = Path(run) / GOAL_SAMPLER_FILE
    if not path.exists():
        raise DataError(f"{path}: this run has no goal sampler (trained with phase0_steps = 0?); "
                        "use --goals oracle (labelled as an oracle)")
    members = []
    for m in range(max(int(cfg.members), 1)):
        p = Path(run) / member_file(m)
        if not p.exists():
            raise DataError(f"{p}: missing: the run's config asks for a seed ensemble of {cfg.members} goal "
                            f"samplers; finish phase 0 with python -m inference.svi --resume --out {run}")
        state = torch.load(p, map_location="cpu", weights_only=False)
        gs = GoalSampler(cfg)
        gs.load_state_dict(state["model"])
        gs.train_only()
        members.append(gs.eval())
    members[0].pool = members[1:]
    return members[0].to(device)


def goal_source(run: Path, device="cpu", seed: int = 0, num_candidates: int | None = None):
    """The ``model`` goal source of a run directory (``num_candidates``: candidates per agent before the
    reducer; default the run's ``GoalSamplerConfig.num_candidates``)."""
    import json

    from inference.config import from_dict

    cfg = from_dict(json.loads((Path(run) / "config.json").read_text()))
    return model_goals(load_goal_sampler(run, cfg.goal, device), num_candidates=num_candidates, seed=seed)
