"""Goal sources for forecasting: the run's goal sampler (``model``) or the true endpoint (``oracle``)."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data.batch import H_OBS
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
    from inference.config import from_dict

    cfg = from_dict(json.loads((Path(run) / "config.json").read_text()))
    return model_goals(load_goal_sampler(run, cfg.goal, device), num_candidates=num_candidates, seed=seed)


# ---------------------------------------------------------------------------------------------------------------
# The goals of a run's test forecast, kept beside it
#
# ``inference.svi`` draws the K test goals of every agent once (:func:`inference.forecast.draw_goals`, the run's seed,
# chunks of ``eval_chunk`` windows) and forecasts BNSP and the goal-line baseline from them. Drawing them is the
# dearest test-time step with a seed ensemble (members x 3000 candidates and k-medians per agent: univ's 24k agents
# took most of an hour), so the run keeps them in TEST_GOALS_FILE, under a key of everything they depend on: the
# windows' observed part, K, seed, chunk, candidates, the goal settings and the sampler files' bytes. Readers
# (``inference.baselines --model goal-line``, ``inference.predict --goals model``) take them only when the whole key
# matches, and otherwise draw them the same way; so the file changes no number, only the time.

TEST_GOALS_FILE = "test_goals.npz"


def windows_fingerprint(windows) -> str:
    """sha256 of what a goal depends on in ``windows``: observed positions, masks, rolled agents, ids, frames."""
    h = hashlib.sha256()
    for t in (windows.pos[:, :, :H_OBS], windows.mask[:, :, :H_OBS], windows.rolled, windows.agent_id,
              windows.frames[:, :H_OBS]):
        a = np.ascontiguousarray(t.detach().cpu().numpy())
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def sampler_fingerprint(sampler) -> list[str]:
    """SHA-256 of each seed-ensemble member's weights and buffers (the head, then :attr:`pool`), by value: equal
    for the same trained sampler however often its file was written again (JSON-serialisable)."""
    out = []
    for m in (sampler, *sampler.pool):
        h = hashlib.sha256()
        for k, v in sorted(m.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        out.append(h.hexdigest())
    return out


def goals_key(run: Path, windows, cfg: GoalSamplerConfig, num_samples: int, seed: int, chunk: int,
              num_candidates: int | None = None) -> dict:
    """Everything the goals drawn by :func:`draw_run_goals` depend on (JSON-serialisable)."""
    goal_cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}
    return {"windows": windows_fingerprint(windows), "K": int(num_samples), "seed": int(seed), "chunk": int(chunk),
            "num_candidates": int(num_candidates or cfg.num_candidates), "goal_config": goal_cfg,
            "samplers": [_file_sha256(Path(run) / member_file(m)) for m in range(max(int(cfg.members), 1))]}


def save_test_goals(run: Path, goals: torch.Tensor, key: dict) -> Path:
    """Write ``goals`` [K, W, A, 2] px under ``key`` (:func:`goals_key`) to ``run/TEST_GOALS_FILE``, atomically."""
    path = Path(run) / TEST_GOALS_FILE
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez_compressed(tmp, goals=goals.detach().cpu().numpy().astype(np.float32), key=np.array(json.dumps(key)))
    os.replace(tmp, path)
    return path


def load_test_goals(run: Path, key: dict) -> torch.Tensor | None:
    """The goals saved by :func:`save_test_goals` if their key equals ``key``, else None (missing, unreadable, or
    drawn for other windows, settings or samplers)."""
    path = Path(run) / TEST_GOALS_FILE
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if json.loads(str(z["key"])) != json.loads(json.dumps(key)):
                return None
            goals = torch.from_numpy(z["goals"])
    except (OSError, ValueError, KeyError):
        return None
    return goals


def draw_run_goals(run: Path, windows, cfg, num_samples: int, device="cpu", num_candidates: int | None = None,
                   log=print, seed: int | None = None) -> tuple[torch.Tensor, str]:
    """The run's model goals for ``windows``: [K, W, A, 2] px and where they came from.

    ``cfg`` is the run's TrainConfig. They are the goals ``inference.svi`` draws for its test forecast (the run's seed,
    ``eval_chunk`` chunks), read from ``run/TEST_GOALS_FILE`` when its key matches and drawn otherwise. ``seed`` (default
    the run's ``cfg.seed``) draws another set from the same trained sampler: how much the goal draw alone moves a
    forecast, without retraining."""
    from inference.forecast import draw_goals

    chunk = int(cfg.eval_chunk)
    seed = int(cfg.seed if seed is None else seed)
    key = goals_key(run, windows, cfg.goal, num_samples, seed, chunk, num_candidates)
    cached = load_test_goals(run, key)
    if cached is not None and tuple(cached.shape) == (num_samples, len(windows), windows.num_agents, 2):
        log(f"goals: the run's test-forecast goals, {Path(run) / TEST_GOALS_FILE}")
        return cached, f"{TEST_GOALS_FILE} (the run's test-forecast goals)"
    source = model_goals(load_goal_sampler(run, cfg.goal, device), num_candidates=num_candidates, seed=seed)
    whose = "its seed" if seed == int(cfg.seed) else f"seed {seed}, not the run's {cfg.seed}"
    log(f"goals: drawing {num_samples} per agent from the run's goal sampler (seed {seed}) ...")
    return draw_goals(windows, source, num_samples, chunk=chunk), f"drawn (the run's goal sampler, {whose})"
