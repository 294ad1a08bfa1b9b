"""A stochastic social-force crowd with known coefficient distributions (the ``synthetic`` dataset).

A square plaza (world units metres; model units px = ``px_per_m`` * metres) with a few rectangular and
round obstacles, given as a walkable mask. Agents enter over time (Poisson, ``spawn_rate`` per second)
at a point of the plaza's edge with a clear line of sight to a destination on another edge, with a
preferred speed ``u ~ U(speed_min, speed_max)`` m/s, and leave on arrival (or when they exit the
plaza). Every ``dt`` = 0.4 s, for every agent ``i`` alive (model units, :mod:`bnsp_pyro.physics`):

    k_goal_i,t   ~ N(TRUE_K_GOAL_MEAN, TRUE_K_GOAL_SD)        per agent and step, 1/s
    k_col_ij,t   ~ LogNormal, mean TRUE_K_COL_MEAN, sd TRUE_K_COL_SD   per neighbour pair (same Omega_i rule),
                                                             m/s^2 (the model's law, ``k_col_family``)
    k_env        = TRUE_K_ENV                                fixed, m^2/s^2
    F_goal = k_goal (u_px * (d - p)/|d - p| - v)    (goal_form "speed": goal_direction, T - t = |d - p| / (u_px dt))
    F_goal = k_goal ((d - p)/((T_i - t) dt) - v)     (goal_form "countdown": T_i = spawn + |d - s| / (u_px dt))
    F_col  = s sum_j k_col_ij exp(-|r_ij| / r_col) r_ij / |r_ij|, s = px_per_m, r_col = r_col_m s  (eq. repulsion)
    F_env  = s^2 k_env (p - c) / |p - c|^2, c = centroid of obstacle points within 1.1 m all around (eq. f_env)
    v' = v + (F + xi) dt ;  p' = p + v' dt + eps,  xi ~ N(0, accel_noise_sd^2 I), eps ~ N(0, noise_sd_px^2 I)

The default crowd (``goal_form="speed"``) steers with the classic social-force *desired velocity*
towards a far destination; the model instead sees the window's last position ``p_T`` and ``T - t``, so
its ``k_goal`` is not the same quantity. :data:`RECOVERY` is the crowd for parameter recovery: the goal
force has the model's own countdown form towards a destination reached at a scheduled step ``T_i``
(recorded per agent, see :func:`destination_goals`), the coefficients' truths differ from the priors,
and it follows the BNSP story itself: all its randomness is in the per-step coefficients, with neither
position nor acceleration noise (the observed velocity is the true one). Positions are recorded every step (frame step 10, as ETH/UCY).
Agents live in a fixed pool of ``max_agents`` slots with an alive mask, so every step is vectorised
over agents; the only Python loop is over time steps.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import torch

from bnsp_pyro.data.batch import DT, SceneInfo, SceneWindows
from bnsp_pyro.data.tracks import Tracks, tracks_from_arrays
from bnsp_pyro.data.transforms import Scale
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.nets import k_col_law
from bnsp_pyro.obstacles import build_obstacle_grid, lookup, obstacle_points
from bnsp_pyro.physics import (PhysicsConfig, collision_directions, environment_direction, goal_direction,
                               neighbours, radius_px, step, total_force)

# Truth of the generator (ours; k_col and k_env equal the prior means, DESIGN section 4; k_col in m/s^2).
TRUE_K_GOAL_MEAN = 1.0      # 1/s (tau = 1 s; prior mean 1.1216)
TRUE_K_GOAL_SD = 0.15       # 1/s
TRUE_K_COL_MEAN = 1.0       # m/s^2 (the prior's mean; the recovery crowd's is off it)
TRUE_K_COL_SD = 0.5         # m/s^2
TRUE_K_ENV = 0.10           # m^2/s^2 (the prior mean of the default obstacle rule, "disc")
TRUE_NOISE_SD_PX = 1.0      # px, isotropic position noise per step
FRAME_STEP = 10             # frame ids per 0.4 s step (ETH/UCY convention)
COLLISION_RADIUS_M = 0.2    # m, disc radius for the collision rate (DESIGN section 6)
SPLIT_INDEX = {"train": 0, "val": 1, "test": 2}
SPLIT_SEED_STRIDE = 1000    # split seed = SPLIT_SEED_STRIDE * seed + split index


@dataclass(frozen=True)
class SyntheticConfig:
    """Settings of the synthetic crowd (world units m, model units px, time s).

    Attributes:
        seed: base seed; each split derives its own (:func:`synthetic_split`).
        duration_s: simulated time, s (used by :func:`simulate`).
        split_duration_s: (train, val, test) durations used by :func:`synthetic_split`, s.
        spawn_rate: mean number of agents entering per second.
        plaza_m: side of the square plaza, m.
        px_per_m: model units per metre (the obstacle disc 1.1 m = 44 px).
        rects: rectangular obstacles ``(x0, y0, x1, y1)``, m.
        circles: round obstacles ``(cx, cy, radius)``, m.
        speed_min, speed_max: preferred speed range, m/s.
        k_goal_mean, k_goal_sd: truth of k_goal, 1/s.
        k_col_mean, k_col_sd: truth of k_col's mean and sd, m/s^2.
        k_col_family: its law, ``"lognormal"`` (the model's default) or ``"normal"`` (:func:`bnsp_pyro.nets.k_col_law`).
        k_env: truth of k_env, m^2/s^2 (``"disc"``; px^2/s^2 under the box rules).
        noise_sd_px: position noise sd per step, px.
        accel_noise_sd: acceleration noise sd per step and axis, px/s^2 (0 = none).
        goal_form: ``"speed"`` (desired velocity ``u`` towards the destination) or ``"countdown"``
            (the model's form, towards the destination at the agent's scheduled arrival step).
        max_agents: size of the agent pool (spawns are skipped while it is full).
        spawn_inset_m: spawn/destination points lie this far inside the plaza edge, m.
        arrival_m: an agent leaves within this distance of its destination, m.
        exit_margin_m: an agent leaves once this far outside the plaza, m.
        spawn_tries: candidate (start, destination) pairs drawn per spawn.
        sight_samples: points tested along a candidate's straight path for obstacles.
        physics: force hyperparameters (neighbour rule, r_col, obstacle rule).
    """

    seed: int = 0
    duration_s: float = 120.0
    split_duration_s: tuple = (120.0, 40.0, 60.0)
    spawn_rate: float = 1.5
    plaza_m: float = 20.0
    px_per_m: float = 40.0
    rects: tuple = ((6.0, 5.0, 9.0, 7.5), (4.0, 13.0, 7.5, 13.6))
    circles: tuple = ((13.5, 12.0, 1.5),)
    speed_min: float = 1.2
    speed_max: float = 1.4
    k_goal_mean: float = TRUE_K_GOAL_MEAN
    k_goal_sd: float = TRUE_K_GOAL_SD
    k_col_mean: float = TRUE_K_COL_MEAN
    k_col_sd: float = TRUE_K_COL_SD
    k_col_family: str = "lognormal"
    k_env: float = TRUE_K_ENV
    noise_sd_px: float = TRUE_NOISE_SD_PX
    accel_noise_sd: float = 0.0
    goal_form: str = "speed"
    max_agents: int = 48
    spawn_inset_m: float = 0.3
    arrival_m: float = 0.5
    exit_margin_m: float = 1.0
    spawn_tries: int = 8
    sight_samples: int = 32
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)


# The crowd for parameter recovery (benchmarks/recovery.py, tests/test_recovery.py): the model's goal form,
# truths away from the priors (k_goal prior N(1.1216, 0.1255); k_col prior lognormal, mean 1, sd 0.5 m/s^2; k_env prior
# N(0.10, 0.016) m^2/s^2), no position or acceleration noise: the BNSP generative story itself, whose only randomness
# is in the per-step coefficients. (An acceleration noise of 4 px/s^2 until 2026-12-23: not part of the story, and under
# it the model's rollout likelihood is centred on half the true k_col; docs/measurements/recovery_likelihood.)
# Nine pillars instead of the default obstacles, so that ~10% of agent-steps feel the environment force.
PILLARS = ((6.0, 6.0, 0.6), (10.0, 10.0, 0.8), (14.0, 14.0, 0.6), (6.0, 14.0, 0.6), (14.0, 6.0, 0.6),
           (10.0, 4.5, 0.5), (10.0, 15.5, 0.5), (4.5, 10.0, 0.5), (15.5, 10.0, 0.5))
RECOVERY = SyntheticConfig(goal_form="countdown", k_goal_mean=0.85, k_goal_sd=0.15, k_col_mean=2.0, k_col_sd=0.8,
                           k_env=0.17, noise_sd_px=0.0,
                           rects=(), circles=PILLARS)


TRUE_PARAMETERS = {
    "k_goal": {"dist": "Normal", "mean": TRUE_K_GOAL_MEAN, "sd": TRUE_K_GOAL_SD, "unit": "1/s",
               "per": "agent and step", "form": "k_goal * (u * unit(dest - p) - v)"},
    "k_col": {"dist": "LogNormal", "mean": TRUE_K_COL_MEAN, "sd": TRUE_K_COL_SD, "unit": "m/s^2",
              "per": "approaching neighbour pair and step",
              "form": "px_per_m * k_col * exp(-|r|/r_col) r/|r|, r_col = 0.3 m"},
    "k_env": {"dist": "fixed", "value": TRUE_K_ENV, "unit": "m^2/s^2",
              "form": "px_per_m^2 * k_env * (p - c)/|p - c|^2, c = centroid of obstacle points within 1.1 m"},
    "noise_sd": {"value": TRUE_NOISE_SD_PX, "unit": "px", "per": "agent, step and axis"},
    "speed": {"dist": "Uniform", "low": SyntheticConfig.speed_min, "high": SyntheticConfig.speed_max,
              "unit": "m/s"},
    "px_per_m": SyntheticConfig.px_per_m,
    "dt": DT,
}


@dataclass(frozen=True, eq=False)
class SimulationRecord:
    """Everything one simulation produced (for tests and recovery checks).

    Attributes:
        frame, agent_id: int64 [R] one row per recorded (step, agent).
        xy_px: float64 [R, 2] positions, px.
        speed_px: float64 [R] speed after the step, px/s.
        k_goal: float32 [n] every sampled k_goal (alive agents), 1/s.
        k_col: float32 [m] every sampled k_col of an active neighbour pair, m/s^2.
        walkable: uint8 [rows, cols] mask, 1 = walkable.
        dest_px: float32 [n_agents, 2] destination of each agent id, px.
        arrive_step: float32 [n_agents] scheduled arrival step ``T_i`` (simulation steps, frame / 10).
    """

    frame: np.ndarray
    agent_id: np.ndarray
    xy_px: np.ndarray
    speed_px: np.ndarray
    k_goal: np.ndarray
    k_col: np.ndarray
    walkable: np.ndarray
    dest_px: np.ndarray
    arrive_step: np.ndarray


def plaza_mask(cfg: SyntheticConfig) -> np.ndarray:
    """uint8 [rows, cols] walkable mask of the plaza (pixel (row, col) at px (x, y) = (col, row))."""
    n = int(round(cfg.plaza_m * cfg.px_per_m))
    y, x = np.mgrid[0:n, 0:n] / cfg.px_per_m  # metres
    walk = np.ones((n, n), bool)
    for x0, y0, x1, y1 in cfg.rects:
        walk &= ~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
    for cx, cy, r in cfg.circles:
        walk &= (x - cx) ** 2 + (y - cy) ** 2 > r * r
    return walk.astype(np.uint8)


def _edge_points(rng: np.random.Generator, side: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Points on the inset square's sides (0 bottom y=lo, 1 right x=hi, 2 top y=hi, 3 left x=lo), [n, 2]."""
    t = rng.uniform(lo, hi, size=side.shape)
    fixed = np.where((side == 0) | (side == 3), lo, hi)
    return np.where((side % 2 == 0)[:, None], np.stack([t, fixed], 1), np.stack([fixed, t], 1))


def _spawn(rng: np.random.Generator, n: int, cfg: SyntheticConfig, walk: np.ndarray):
    """Up to ``n`` (start px [k, 2], destination px [k, 2]) pairs with a clear straight path."""
    ppm = cfg.px_per_m
    lo, hi = cfg.spawn_inset_m * ppm, (cfg.plaza_m - cfg.spawn_inset_m) * ppm
    m = n * cfg.spawn_tries
    side = rng.integers(0, 4, size=m)
    dside = (side + rng.integers(1, 4, size=m)) % 4  # another side
    start, dest = _edge_points(rng, side, lo, hi), _edge_points(rng, dside, lo, hi)
    s = np.linspace(0.0, 1.0, cfg.sight_samples)
    path = start[:, None] + s[None, :, None] * (dest - start)[:, None]  # [m, samples, 2] px
    ij = np.clip(np.round(path).astype(np.int64), 0, walk.shape[0] - 1)
    clear = walk[ij[..., 1], ij[..., 0]].all(1).reshape(n, cfg.spawn_tries)  # [n, tries]
    ok = clear.any(1)
    pick = np.argmax(clear, 1) + np.arange(n) * cfg.spawn_tries
    return start[pick[ok]], dest[pick[ok]]


def simulate_record(cfg: SyntheticConfig = SyntheticConfig()) -> SimulationRecord:
    """Run the crowd simulation (deterministic given ``cfg.seed``).

    The pool's tensors are tiny, so intra-op threading only adds overhead (10x on a busy machine):
    the simulation runs with one torch thread and restores the previous setting afterwards.

    Returns:
        :class:`SimulationRecord` of ``cfg.duration_s`` seconds.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _simulate(cfg)
    finally:
        torch.set_num_threads(threads)


def _simulate(cfg: SyntheticConfig) -> SimulationRecord:
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0]))
    gen = torch.Generator().manual_seed(int(np.random.SeedSequence([cfg.seed, 1]).generate_state(1)[0]))
    pc = cfg.physics
    k_col_loc, k_col_scale = k_col_law(cfg.k_col_mean, cfg.k_col_sd, cfg.k_col_family)  # checks the family

    def k_col_draw(noise):
        k = k_col_loc + k_col_scale * noise
        return k.exp() if cfg.k_col_family == "lognormal" else k
    ppm = cfg.px_per_m
    walk = plaza_mask(cfg)
    grid = build_obstacle_grid([obstacle_points(walk)], pc, px_per_m=[ppm])
    scene0 = torch.zeros(1, dtype=torch.long)
    P = cfg.max_agents
    pos = torch.zeros(P, 2)
    vel = torch.zeros(P, 2)
    dest = torch.zeros(P, 2)
    speed = torch.ones(P)  # px/s
    alive = torch.zeros(P, dtype=torch.bool)
    ident = torch.full((P,), -1, dtype=torch.long)
    next_id = 0
    if cfg.goal_form not in ("speed", "countdown"):
        raise ValueError(f"goal_form must be 'speed' or 'countdown', not {cfg.goal_form!r}")
    arrive = torch.zeros(P)  # scheduled arrival step of each slot
    rows_f, rows_a, rows_xy, rows_v, kg, kc, dests, arrivals = [], [], [], [], [], [], [], []
    n_steps = int(round(cfg.duration_s / pc.dt))
    plaza_px = cfg.plaza_m * ppm
    for t in range(n_steps):  # loop over time steps only
        free = torch.nonzero(~alive).flatten().numpy()
        n_new = min(int(rng.poisson(cfg.spawn_rate * pc.dt)), free.size)
        if n_new:
            s, d = _spawn(rng, n_new, cfg, walk)
            slots = torch.as_tensor(free[: s.shape[0]], dtype=torch.long)
            u = torch.as_tensor(rng.uniform(cfg.speed_min, cfg.speed_max, size=s.shape[0]) * ppm,
                                dtype=torch.float32)
            s_t, d_t = torch.as_tensor(s, dtype=torch.float32), torch.as_tensor(d, dtype=torch.float32)
            pos[slots], dest[slots], speed[slots] = s_t, d_t, u
            vel[slots] = u[:, None] * (d_t - s_t) / (d_t - s_t).norm(dim=-1, keepdim=True)
            arrive[slots] = t + (d_t - s_t).norm(dim=-1) / (u * pc.dt)
            dests.append(d_t.numpy().copy())
            arrivals.append(arrive[slots].numpy().copy())
            alive[slots] = True
            ident[slots] = torch.arange(next_id, next_id + slots.numel())
            next_id += slots.numel()
        # forces on every pool slot (dead slots are masked out of neighbours and discarded)
        idx, nmask = neighbours(pos, vel, alive, pc, px_per_m=ppm)  # [P, N]
        k_col = k_col_draw(torch.randn(idx.shape, generator=gen))  # [P, N]
        k_goal = cfg.k_goal_mean + cfg.k_goal_sd * torch.randn(P, generator=gen)  # [P]
        if cfg.goal_form == "speed":
            steps_left = ((dest - pos).norm(dim=-1) / (speed * pc.dt)).clamp_min(1.0)  # [P]
        else:
            steps_left = (arrive - t).clamp_min(1.0)
        g_dir = goal_direction(pos, vel, dest, steps_left, pc.dt)
        c_dir = collision_directions(pos, idx, nmask, radius_px(pc.r_col_m, ppm), pc.eps, vel=vel,
                                     anticipation=pc.anticipation_s)
        o_pts, o_mask = lookup(grid, scene0, pos[None])  # [1, P, K, 2]
        e_dir = environment_direction(pos, vel, o_pts[0], o_mask[0], pc, px_per_m=ppm)
        force = total_force(k_goal, g_dir, k_col, c_dir, cfg.k_env, e_dir, px_per_m=ppm)
        if cfg.accel_noise_sd > 0:
            force = force + cfg.accel_noise_sd * torch.randn(P, 2, generator=gen)
        noise = cfg.noise_sd_px * torch.randn(P, 2, generator=gen)
        rec = alive.clone()
        rows_f.append(np.full(int(rec.sum()), t * FRAME_STEP, np.int64))
        rows_a.append(ident[rec].numpy())
        rows_xy.append(pos[rec].numpy().astype(np.float64))
        kg.append(k_goal[rec].numpy())
        kc.append(k_col[nmask & rec[:, None]].numpy())
        pos, vel, _ = step(pos, vel, force, pc.dt, noise)
        rows_v.append(vel[rec].norm(dim=-1).numpy().astype(np.float64))
        arrived = (dest - pos).norm(dim=-1) < cfg.arrival_m * ppm
        outside = ((pos < -cfg.exit_margin_m * ppm) | (pos > plaza_px + cfg.exit_margin_m * ppm)).any(-1)
        alive &= ~(arrived | outside)
        pos = torch.where(alive[:, None], pos, torch.zeros_like(pos))
        vel = torch.where(alive[:, None], vel, torch.zeros_like(vel))
    cat = np.concatenate
    return SimulationRecord(frame=cat(rows_f), agent_id=cat(rows_a), xy_px=cat(rows_xy).reshape(-1, 2),
                            speed_px=cat(rows_v), k_goal=cat(kg).astype(np.float32),
                            k_col=cat(kc).astype(np.float32), walkable=walk,
                            dest_px=cat(dests).reshape(-1, 2).astype(np.float32) if dests else np.zeros((0, 2), np.float32),
                            arrive_step=cat(arrivals).astype(np.float32) if arrivals else np.zeros(0, np.float32))


def scene_info(cfg: SyntheticConfig, split: str = "train", walkable: np.ndarray | None = None) -> SceneInfo:
    """The :class:`SceneInfo` of a synthetic split (model frame = plaza pixels)."""
    walk = plaza_mask(cfg) if walkable is None else walkable
    return SceneInfo(name=f"synthetic_{split}", transform=Scale(cfg.px_per_m), unit="m",
                     obstacles=obstacle_points(walk), walkable=walk, collision_radius=COLLISION_RADIUS_M,
                     px_per_m=cfg.px_per_m)


def simulate(cfg: SyntheticConfig = SyntheticConfig(), split: str = "train") -> tuple[Tracks, SceneInfo]:
    """Simulate and package as validated tracks (world units m) and the scene description.

    Returns:
        ``(tracks, info)``: :class:`Tracks` (frame step 10) named ``synthetic_{split}``, and its
        :class:`SceneInfo` (``Scale(px_per_m)``, obstacle points and walkable mask in px).
    """
    rec = simulate_record(cfg)
    name = f"synthetic_{split}"
    tracks = tracks_from_arrays(name, rec.frame, rec.agent_id, rec.xy_px / cfg.px_per_m,
                                frame_step=FRAME_STEP, unit="m", path=f"<{name}>")
    return tracks, scene_info(cfg, split, rec.walkable)


def split_config(split: str, cfg: SyntheticConfig | None = None) -> SyntheticConfig:
    """The config of one split: seed ``SPLIT_SEED_STRIDE * seed + index`` and the split's duration."""
    cfg = cfg or SyntheticConfig()
    if split not in SPLIT_INDEX:
        raise ValueError(f"unknown split {split!r} (choose from train, val, test)")
    i = SPLIT_INDEX[split]
    return replace(cfg, seed=SPLIT_SEED_STRIDE * cfg.seed + i, duration_s=cfg.split_duration_s[i])


def synthetic_split(split: str, cfg: SyntheticConfig | None = None) -> SceneWindows:
    """Windows of one split of the synthetic crowd (different derived seeds per split).

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        cfg: base config (default :class:`SyntheticConfig`).

    Returns:
        :class:`SceneWindows` cut with :func:`~bnsp_pyro.data.windows.make_windows`.
    """
    tracks, info = simulate(split_config(split, cfg), split)
    return make_windows(tracks, info)


def destination_goals(win: SceneWindows, rec: SimulationRecord) -> tuple[torch.Tensor, torch.Tensor]:
    """The simulator's own goal of every agent of ``win`` (a window set cut from ``rec``'s tracks).

    Returns:
        ``(goal float32 [W, A, 2] px, goal_steps float32 [W, A])``: the agent's destination and the
        steps from the window's last observed frame to its scheduled arrival (>= 1), the inputs for which
        the model's goal force equals the ``"countdown"`` simulator's (padding gets 0 and 1).
    """
    from bnsp_pyro.data.batch import H_OBS
    ids = win.agent_id.clamp(min=0).cpu().numpy()
    real = (win.agent_id >= 0).cpu().numpy()
    if real.any() and ids[real].max() >= rec.dest_px.shape[0]:
        raise ValueError("destination_goals: the windows hold agent ids the simulation record does not have")
    dest = np.where(real[..., None], rec.dest_px[ids], 0.0).astype(np.float32)
    t_obs = (win.frames[:, H_OBS - 1].cpu().numpy() / FRAME_STEP)[:, None]
    steps = np.where(real, np.maximum(rec.arrive_step[ids] - t_obs, 1.0), 1.0).astype(np.float32)
    return torch.as_tensor(dest, device=win.device), torch.as_tensor(steps, device=win.device)
