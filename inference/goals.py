"""Goals for forecasting: the run's goal sampler drawn under the forecast policy (``model``), or the true endpoint
(``oracle``).

:func:`sample_goals` turns a trained goal sampler (:class:`models.goal_sampler.GoalSampler`, with the other members
of its seed ensemble in its ``pool``) into the K goals per agent of a forecast, with the goal fields of a
:class:`inference.policy.ForecastPolicy`: how many candidates each member draws and at which prior scale, how they
are reduced to K (:mod:`bnsp_pyro.goal_reduction`), and in which joint order.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from bnsp_pyro.data.batch import H_OBS, SceneWindows
from bnsp_pyro.errors import DataError
from bnsp_pyro.goal_features import neighbour_offsets
from bnsp_pyro.goal_reduction import REDUCERS, decollide as decollide_goals, order_by_bearing, reduce_candidates
from bnsp_pyro.io import load_checkpoint
from models.goal_sampler import GoalSampler, GoalSamplerConfig

GOAL_SAMPLER_FILE = "goal_sampler.pt"
POLICY_GOAL_FIELDS = ("latent_scale", "num_candidates", "reducer", "order_by_bearing", "decollide")  # what goals read
SAMPLE_CHUNK_ELEMS = 1 << 23  # candidates x agents per decoder / reducer block (bounds memory)


def observed_history(windows: SceneWindows) -> tuple[Tensor, Tensor]:
    """Prediction input: (hist [W, A, H, 2] px with gaps filled, rolled bool [W, A]); reads no future."""
    from models.bnsp import fill_history

    return fill_history(windows.pos[:, :, :H_OBS], windows.mask[:, :, :H_OBS]), windows.rolled


# ------------------------------------------------------------------------------------------------- drawing goals
@torch.no_grad()
def sample_goals(sampler: GoalSampler, hist: Tensor, valid: Tensor, num_samples: int, policy,
                 generator: torch.Generator | None = None, present: Tensor | None = None,
                 decollide: bool | None = None) -> Tensor:
    """K goals per agent from the history alone (its own, and with ``social_neighbours`` its neighbours' last two
    observed positions), drawn as ``policy`` says.

    The S members of the seed ensemble (``sampler.num_members``, drawn in one batched pass) draw
    ``policy.num_candidates`` decoder means per agent between them (``ceil(num_candidates / S)`` each) at
    ``policy.latent_scale``; the pooled candidates are reduced to K centres by ``policy.reducer``
    (:func:`bnsp_pyro.goal_reduction.reduce_candidates`). With ``num_candidates <= K`` there is no reduction: each
    member draws K and the k-th goal is member k mod S's k-th draw. Then each agent's K goals are sorted by bearing in its heading frame (``policy.order_by_bearing``) and
    permuted to lower the conflicts of the joint samples (``policy.decollide``); neither changes any agent's own
    best-of-K or sample-mean metric. Only ``valid`` agents are computed; the others get their last observed
    position (finite padding). Agents are drawn in blocks that bound memory, each block vectorised.

    Args:
        sampler: the trained goal sampler (on the device of ``hist``).
        hist: float32 [W, A, H, 2] px, gaps filled (:func:`observed_history`).
        valid: bool [W, A] agents to sample for (``rolled`` at prediction time).
        num_samples: K.
        policy: a :class:`inference.policy.ForecastPolicy` (any object with its goal fields,
            :data:`POLICY_GOAL_FIELDS`).
        generator: torch.Generator for z and the k-means++ draws (same generator state -> same output).
        present: bool [W, A] agents that count as neighbours (default ``valid``; complete in ``hist``).
        decollide: override ``policy.decollide`` (False where only per-agent metrics are read: it cannot change
            them).

    Returns:
        float32 [K, W, A, 2] px.
    """
    cfg = sampler.cfg
    K = int(num_samples)
    S = sampler.num_members
    cluster = int(policy.num_candidates) > K
    N = -(-int(policy.num_candidates) // S) if cluster else K  # per member: the pooled count split among them
    if policy.reducer not in REDUCERS:
        raise ValueError(f"reducer must be one of {REDUCERS}, got {policy.reducer!r}")
    scale = float(policy.latent_scale)
    W, A = valid.shape
    out = hist[:, :, -1].unsqueeze(0).expand(K, W, A, 2).clone()  # [K, W, A, 2]
    vw, va = valid.nonzero(as_tuple=True)  # [B] each
    B = vw.numel()
    if B == 0:
        return out
    nbr = nbr_mask = None
    if cfg.social_neighbours > 0:
        nbr, nbr_mask = neighbour_offsets(hist, valid if present is None else present, cfg.social_neighbours)
    width = max(cfg.dec_hidden)
    chunk = max(1, SAMPLE_CHUNK_ELEMS // (S * N * max(width, 2 * K)))
    res = []
    for s in range(0, B, chunk):
        bw, ba = vw[s:s + chunk], va[s:s + chunk]
        g, origin, R = sampler.candidates(hist[bw, ba], None if nbr is None else nbr[bw, ba],
                                          None if nbr is None else nbr_mask[bw, ba], N, generator, scale)  # [b, S, N, 2]
        if cluster:  # the members' candidates pooled, then reduced to K
            g = reduce_candidates(g.flatten(1, 2), K, policy.reducer, generator)  # [b, K, 2]
        else:  # K raw draws, the k-th from member k mod S
            k = torch.arange(K, device=g.device)
            g = g[:, k % S, k]
        if policy.order_by_bearing:
            g = order_by_bearing(g, origin, R)
        res.append(g)
    out[:, vw, va] = torch.cat(res).transpose(0, 1).to(out.dtype)  # [K, B, 2]
    if policy.decollide if decollide is None else decollide:
        out, _ = decollide_goals(out, hist[:, :, -1], valid)
    return out


def model_goals(sampler: GoalSampler, policy, seed: int = 0):
    """``goals(win, K) -> [K, w, a, 2]`` px drawn by the goal sampler from the observed history alone, as ``policy``
    says (:func:`sample_goals`); one generator seeded with ``seed`` runs through the successive calls."""
    gen = torch.Generator().manual_seed(seed)

    def fn(win, k):
        hist, rolled = observed_history(win)
        dev = sampler.device
        return sample_goals(sampler, hist.to(dev), rolled.to(dev), k, policy, generator=gen)

    return fn


# --------------------------------------------------------------------------------------------------- run files
def load_goal_sampler(run: Path, cfg: GoalSamplerConfig, device="cpu") -> GoalSampler:
    """The run's trained goal sampler: its seed ensemble of ``cfg.members`` members, frozen, in eval mode."""
    path = Path(run) / GOAL_SAMPLER_FILE
    if not path.exists():
        raise DataError(f"{path}: this run has no goal sampler (trained with phase0_steps = 0?); "
                        "use --goals oracle (labelled as an oracle)")
    state = load_checkpoint(path)  # weights_only=True; a one-line DataError naming the file
    if not isinstance(state.get("model"), dict):
        raise DataError(f"{path}: not a goal-sampler checkpoint (it has no 'model' entry)")
    gs = GoalSampler(cfg, members=max(int(cfg.members), 1))
    try:
        gs.load_state_dict(state["model"])
    except RuntimeError as err:
        first = next((ln.strip() for ln in str(err).splitlines()[1:] if ln.strip()), str(err).strip())
        raise DataError(f"{path}: its parameters do not fit the run's goal-sampler config of {gs.num_members} "
                        f"member(s) ({first}); a run from an older bnsp-pyro version must be trained again") from None
    gs.train_only()
    return gs.eval().to(device)


def goal_source(run: Path, policy=None, device="cpu", seed: int = 0):
    """The ``model`` goal source of a run directory, drawn as ``policy`` says (default the run's ``policy.json``)."""
    from inference.config import from_dict
    from inference.policy import load_policy

    cfg = from_dict(json.loads((Path(run) / "config.json").read_text()))
    policy = load_policy(run) if policy is None else policy
    return model_goals(load_goal_sampler(run, cfg.goal, device), policy, seed=seed)


# ---------------------------------------------------------------------------------------------------------------
# The goals of a run's test forecast, kept beside it
#
# ``inference.svi`` draws the K test goals of every agent once (:func:`inference.forecast.draw_goals`, the run's seed,
# chunks of ``eval_chunk`` windows) and forecasts BNSP and the goal-line baseline from them. Drawing them is the
# dearest test-time step with a seed ensemble (members x thousands of candidates and k-medians per agent), so the run
# keeps them in TEST_GOALS_FILE, under a key of everything they depend on: the windows' observed part, K, seed, chunk,
# the sampler's config, the policy's goal fields and the sampler files' bytes. Readers (``inference.baselines --model
# goal-line``, ``inference.predict --goals model``) take them only when the whole key matches, and otherwise draw them
# the same way; so the file changes no number, only the time.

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
    """SHA-256 of each seed-ensemble member's weights and buffers (:meth:`GoalSampler.member_states`), by value:
    equal for the same trained sampler however often its file was written again (JSON-serialisable)."""
    out = []
    for st in sampler.member_states():
        h = hashlib.sha256()
        for k, v in sorted(st.items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        out.append(h.hexdigest())
    return out


def policy_goal_fields(policy) -> dict:
    """The fields of a forecast policy that the goals depend on (:data:`POLICY_GOAL_FIELDS`), JSON-serialisable."""
    return {k: getattr(policy, k) for k in POLICY_GOAL_FIELDS}


def goals_key(run: Path, windows, cfg: GoalSamplerConfig, policy, num_samples: int, seed: int, chunk: int) -> dict:
    """Everything the goals drawn by :func:`draw_run_goals` depend on (JSON-serialisable)."""
    goal_cfg = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}
    return {"windows": windows_fingerprint(windows), "K": int(num_samples), "seed": int(seed), "chunk": int(chunk),
            "policy": policy_goal_fields(policy), "goal_config": goal_cfg,
            "samplers": [_file_sha256(Path(run) / GOAL_SAMPLER_FILE)]}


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


def draw_run_goals(run: Path, windows, cfg, policy, num_samples: int, device="cpu", log=print,
                   seed: int | None = None) -> tuple[torch.Tensor, str]:
    """The run's model goals for ``windows``: [K, W, A, 2] px and where they came from.

    ``cfg`` is the run's TrainConfig and ``policy`` the forecast policy to draw them with (usually the run's
    ``policy.json``). They are the goals ``inference.svi`` draws for its test forecast (the run's seed,
    ``eval_chunk`` chunks), read from ``run/TEST_GOALS_FILE`` when its key matches and drawn otherwise. ``seed``
    (default the run's ``cfg.seed``) draws another set from the same trained sampler: how much the goal draw alone
    moves a forecast, without retraining."""
    from inference.forecast import draw_goals

    chunk = int(cfg.eval_chunk)
    seed = int(cfg.seed if seed is None else seed)
    key = goals_key(run, windows, cfg.goal, policy, num_samples, seed, chunk)
    cached = load_test_goals(run, key)
    if cached is not None and tuple(cached.shape) == (num_samples, len(windows), windows.num_agents, 2):
        log(f"goals: the run's test-forecast goals, {Path(run) / TEST_GOALS_FILE}")
        return cached, f"{TEST_GOALS_FILE} (the run's test-forecast goals)"
    source = model_goals(load_goal_sampler(run, cfg.goal, device), policy, seed=seed)
    whose = "its seed" if seed == int(cfg.seed) else f"seed {seed}, not the run's {cfg.seed}"
    log(f"goals: drawing {num_samples} per agent from the run's goal sampler (seed {seed}) ...")
    return draw_goals(windows, source, num_samples, chunk=chunk), f"drawn (the run's goal sampler, {whose})"
