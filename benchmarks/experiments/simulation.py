"""High-density simulation (paper Sec. 4.3, Figs. col_rate, collision_coupa0, col_number).

``python -m benchmarks.experiments.simulation [--budget quick] [--scene coupa_0] [--hnp 50,100,150,200]``
(``make exp-simulation``).

The SDD model of the budget (trained once, shared with the other experiments) drives a crowd on the SDD
scene ``coupa_0`` and its semantic map (walkable = classes 1, 2, as in :mod:`bnsp_pyro.data.sdd`), in
the scene's pixels (dt = 0.4 s, 75 steps = 30 s). The time loop is ours (the model's rollout is fixed
at 12 steps); each step does what the model's guide does when forecasting (DESIGN section 4):

    k_env ~ q(k_env) once per simulation
    k_goal_t ~ Normal(GN(p, v, g)),   k_col_t[j] ~ LogNormal(CN(state_i, state_j)),  j in Omega_i(t)  (the run's law)
    F = k_goal ((g - p)/(n_t dt) - v) + sum_j k_col exp(-|r_ij|/r_col) r_ij/|r_ij| + k_env F_env(map)
    v <- v + F dt ;  p_bar <- p + v dt ;  p <- p_bar + D6(z, E4(p^{t-M:t}, p_bar)),  z ~ N(0, 1.3^2 I)

``n_t = |g - p| / (u dt)`` is the number of steps left to the goal at the agent's preferred speed ``u``
(a simulator has no fixed arrival time, so the goal force relaxes towards ``u`` along the goal
direction); ``u`` is drawn per agent from the speeds of the real pedestrians of that scene (the SDD test
windows of ``coupa_0``). Vectorised over agents and neighbour pairs; a Python loop runs over time
steps only.

Spawning (paper: "we initiate agents batch by batch from the boundaries so that they start with no
collisions and walk into the scene"). Entrances are walkable pixels within ``border_band_px`` of the
image edge that have no obstacle pixel within ``clearance_px``; every agent gets a goal on the far side
(at least ``min_goal_fraction`` of the image diagonal away) whose straight path keeps the same clearance.
Agents arrive in ``spawn_batches`` batches, one per step; a candidate closer than ``spawn_gap`` disc
diameters to anyone already there (or to an earlier candidate of its batch) waits for the next step.
Each agent enters with a straight-line history at its preferred speed (what an observer would have
seen of someone walking in), which warms up the networks' LSTMs and the residual's history, and leaves
once within ``arrival_px`` of its goal. The highest number of people (HNP) present at once is the number
spawned.

Collisions (paper Sec. 4.3): discs of radius 7.5 px; over an interval (0-8, 4-12, 8-16 s) a pair of
agents collides if both are present at some step with their centres closer than 2 r; the collision rate
is collisions / (N (N - 1) / 2) with N the agents present during the interval; the figures plot the
mean over the three intervals against HNP. Baseline: constant velocity (every agent keeps its entry
velocity), with the identical agents, goals and spawn schedule.

The scene is closed: a band of obstacle points just outside the image (:func:`border_points`) makes its edge a
wall for the environment force, as every other obstacle of the map. Without it nothing pushes back a person
pushed across the edge (there are no obstacle points there): in the default model's 200-person runs most of the
agents off the walkable area were just outside the image (``docs/history.md``, seventh session).

Stability checks (reported, and asserted by the test): no NaN/inf, and no agent more than one disc
radius outside the walkable area for more than one consecutive step.
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro import physics
from bnsp_pyro.data.batch import DT, H_OBS
from bnsp_pyro.errors import DataError, cli_errors
from bnsp_pyro.io import progress_bar
from bnsp_pyro.obstacles import build_obstacle_grid, lookup
from benchmarks.experiments import common
from models.bnsp import PriorConfig

# Paper Sec. 4.3: HNP 50..200, 30-second simulations, intervals 0-8, 4-12, 8-16 s, disc 7.5 px.
PAPER_HNP = (50, 100, 150, 200)
EDGE_BAND_M = 2.0   # m, width of the wall of obstacle points just outside the image (wider than the obstacle disc)
PAPER_INTERVALS_S = ((0.0, 8.0), (4.0, 12.0), (8.0, 16.0))
# Paper Sec. 4.3 text on Fig. collision_coupa0 (HNP = 200; the figure itself is not in the source): the
# highest interval rate is 0.5% for BNSP-SFM and 0.8% for NSP-SFM; averaged over the intervals, Y-net,
# S-CSR and NSP-SFM are 1400%, 300% and 66.67% worse than BNSP-SFM.
PAPER_MAX_INTERVAL_RATE_200 = {"BNSP-SFM": 0.005, "NSP-SFM": 0.008}
PAPER_WORSE_THAN_BNSP = {"Y-net": 14.0, "S-CSR": 3.0, "NSP-SFM": 0.6667}


@dataclass(frozen=True)
class SimConfig:
    """One crowd simulation (model units px of the scene image, s)."""

    scene: str = "coupa_0"
    hnp: int = 200                  # highest number of people = agents spawned
    duration_s: float = 30.0        # paper: 30-second simulations
    spawn_batches: int = 10         # agents arrive over the first 10 steps (4 s), one batch per step
    border_band_px: float = 40.0    # entrances: walkable pixels this close to the image edge
    clearance_px: float = 10.0      # entrances, goals and straight paths keep this far from obstacles and
                                    # from the image edge (more than a disc radius)
    min_goal_fraction: float = 0.4  # goal at least this fraction of the image diagonal from the entrance
    spawn_gap: float = 1.2          # entering agents keep this many disc diameters from everyone
    spawn_tries: int = 16           # entrances drawn per entering agent, the first with room is used
    arrival_px: float = 20.0        # an agent leaves the scene this close to its goal
    path_samples: int = 96          # points checked along each entrance-goal path
    candidates: int = 100000        # entrance-goal pairs drawn before filtering
    residual: bool = True           # the epistemic residual (CVAE) on; False = phase-1 physics only
    k_col_source: str = "guide"     # "guide": k_col ~ the trained Collision Network (the model); "prior": k_col ~
                                    # the configured prior (the paper's, mean 1 m/s^2; not a learned population
                                    # law): a diagnostic curve, labelled as such
    seed: int = 0


# ---------------------------------------------------------------------------------------------- the map
@dataclass(frozen=True, eq=False)
class SceneMap:
    """Walkable map of one scene and what the simulator derives from it (pixel frame, x = column)."""

    name: str
    walkable: torch.Tensor       # bool [rows, cols]
    clear: torch.Tensor          # bool [rows, cols] walkable with no obstacle pixel within clearance
    near_walkable: torch.Tensor  # bool [rows, cols] within one disc radius of a walkable pixel
    obstacles: np.ndarray        # float32 [O, 2] obstacle points (for F_env)
    image: str | None
    radius: float                # collision disc radius, px
    speeds: np.ndarray           # float [n] observed pedestrian speeds of the scene, px/s
    px_per_m: float = physics.DEFAULT_PX_PER_M  # the scene's scale (the collision physics is in metres)


def _disc(r: float) -> torch.Tensor:
    k = int(math.ceil(r))
    y, x = torch.meshgrid(torch.arange(-k, k + 1.0), torch.arange(-k, k + 1.0), indexing="ij")
    return ((x * x + y * y) <= r * r).float()[None, None]  # [1, 1, 2k+1, 2k+1]


def _dilate(mask: torch.Tensor, r: float) -> torch.Tensor:
    """Pixels within ``r`` px of a True pixel of ``mask`` (bool [rows, cols])."""
    if r <= 0:
        return mask.clone()
    d = _disc(r)
    out = torch.nn.functional.conv2d(mask.float()[None, None], d, padding=d.shape[-1] // 2)
    return out[0, 0] > 0.5


def clear_of_obstacles(walk: torch.Tensor, clearance: float) -> torch.Tensor:
    """Walkable pixels with no obstacle pixel, and no pixel outside the image, within ``clearance`` px."""
    k = int(math.ceil(clearance))
    blocked = torch.nn.functional.pad(~walk, (k, k, k, k), value=True)  # outside the image is not walkable
    return walk & ~_dilate(blocked, clearance)[k:-k, k:-k]


def observed_speeds(scene: str) -> np.ndarray:
    """Speeds (px/s) of the moving pedestrians of ``scene`` in the SDD TrajNet test windows."""
    from bnsp_pyro.data.sdd import load_trajnet_test

    win = load_trajnet_test(maps=False)
    names = [s.name for s in win.scenes]
    if scene not in names:
        raise DataError(f"{scene}: not an SDD test scene (known: {', '.join(names)})")
    sel = win.scene_idx == names.index(scene)
    pos, mask = win.pos[sel], win.mask[sel] & win.scored[sel][..., None]  # [w, A, T, 2], [w, A, T]
    step = (pos[:, :, 1:] - pos[:, :, :-1]).norm(dim=-1) / DT  # [w, A, T-1] px/s
    both = mask[:, :, 1:] & mask[:, :, :-1]
    per_agent = (step * both).sum(-1) / both.sum(-1).clamp(min=1)  # [w, A] mean speed
    has = both.any(-1)
    v = per_agent[has].numpy()
    # Standing people have no destination to walk to: keep those moving at least a tenth of the median.
    return v[v > 0.1 * np.median(v)]


def people_off_walkable(m: SceneMap) -> dict:
    """The stability criterion of :func:`stability` applied to the scene's real people (its SDD TrajNet test windows,
    20 positions of 0.4 s each): how far the map itself is from where people walk.

    Returns:
        ``positions`` (fraction of annotated positions more than a disc radius off the walkable area),
        ``agent_windows_off_2_steps`` (fraction of the agents of a window off it at two consecutive annotated steps)
        and ``agent_windows`` (how many; overlapping windows count a person once per window).
    """
    from bnsp_pyro.data.sdd import load_trajnet_test

    win = load_trajnet_test(maps=False)
    names = [s.name for s in win.scenes]
    if m.name not in names:
        raise DataError(f"{m.name}: not an SDD test scene (known: {', '.join(names)})")
    sel = win.scene_idx == names.index(m.name)
    return walkable_fractions(m, win.pos[sel], win.mask[sel])


def walkable_fractions(m: SceneMap, pos: torch.Tensor, mask: torch.Tensor) -> dict:
    """:func:`people_off_walkable`'s fractions of tracks ``pos`` [w, A, T, 2] px, annotated where ``mask`` [w, A, T]."""
    off = ~_at(m.near_walkable, pos) & mask
    present = mask.any(-1)
    run2 = (off[..., 1:] & off[..., :-1]).any(-1)[present]
    return {"positions": float(off.sum() / mask.sum()), "agent_windows_off_2_steps": float(run2.float().mean()),
            "agent_windows": int(present.sum())}


def scene_map(scene: str, clearance: float) -> SceneMap:
    from bnsp_pyro.data.sdd import scene_info
    from bnsp_pyro.metrics import COLLISION_RADIUS_PX

    info = scene_info(scene)
    if info.walkable is None:
        raise DataError(f"{scene}: no semantic map found for this SDD scene")
    walk = torch.as_tensor(np.asarray(info.walkable) != 0)
    obstacles = np.concatenate([info.obstacles, border_points(walk.numpy(), EDGE_BAND_M * info.px_per_m)])
    return SceneMap(name=scene, walkable=walk, clear=clear_of_obstacles(walk, clearance),
                    near_walkable=_dilate(walk, COLLISION_RADIUS_PX), obstacles=obstacles, image=info.image,
                    radius=COLLISION_RADIUS_PX, speeds=observed_speeds(scene), px_per_m=info.px_per_m)


def border_points(walkable: np.ndarray, band_px: float) -> np.ndarray:
    """Obstacle points of a band ``band_px`` wide just outside the image: the simulated scene is closed (its
    people leave at their goals, inside the image), so its edge is a wall like any obstacle. float32 [O, 2] px."""
    from bnsp_pyro.obstacles import obstacle_points

    pad = int(np.ceil(band_px))
    pts = obstacle_points(np.pad(np.ones(walkable.shape, bool), pad, constant_values=False)) - pad
    rows, cols = walkable.shape
    outside = (pts[:, 0] < 0) | (pts[:, 0] >= cols) | (pts[:, 1] < 0) | (pts[:, 1] >= rows)
    return pts[outside].astype(np.float32)


def _at(mask: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """``mask`` at positions p [..., 2] (x, y) px; False outside the image."""
    rows, cols = mask.shape
    c = torch.floor(p).long()
    inside = (c[..., 0] >= 0) & (c[..., 0] < cols) & (c[..., 1] >= 0) & (c[..., 1] < rows)
    cx, cy = c[..., 0].clamp(0, cols - 1), c[..., 1].clamp(0, rows - 1)
    return mask[cy, cx] & inside


def entrance_goal_pairs(m: SceneMap, cfg: SimConfig, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Entrance/goal pairs ([P, 2] px each) whose straight path stays ``clearance`` from obstacles."""
    rows, cols = m.clear.shape
    yy, xx = torch.nonzero(m.clear, as_tuple=True)
    band = (xx < cfg.border_band_px) | (xx >= cols - cfg.border_band_px) | (yy < cfg.border_band_px) | \
        (yy >= rows - cfg.border_band_px)
    border = torch.stack([xx[band], yy[band]], -1).float() + 0.5  # [B, 2] pixel centres
    if border.shape[0] < 2:
        raise DataError(f"{m.name}: no walkable entrance within {cfg.border_band_px} px of the image edge")
    i = torch.randint(border.shape[0], (cfg.candidates,), generator=gen)
    j = torch.randint(border.shape[0], (cfg.candidates,), generator=gen)
    a, b = border[i], border[j]
    far = (b - a).norm(dim=-1) >= cfg.min_goal_fraction * math.hypot(rows, cols)
    s = torch.linspace(0, 1, cfg.path_samples)[:, None, None]  # [S, 1, 1]
    ok = _at(m.clear, a + s * (b - a)).all(0) & far  # [P]
    if int(ok.sum()) < cfg.hnp:
        raise DataError(f"{m.name}: only {int(ok.sum())} clear entrance-goal paths among {cfg.candidates} draws "
                        f"(need {cfg.hnp}); lower clearance_px or min_goal_fraction")
    return a[ok], b[ok]


# ---------------------------------------------------------------------------------------------- agents
@dataclass
class Crowd:
    """State of every agent slot (A = HNP slots; an agent occupies its slot from spawn to arrival)."""

    p: torch.Tensor          # [A, 2] px
    v: torch.Tensor          # [A, 2] px/s
    goal: torch.Tensor       # [A, 2] px
    speed: torch.Tensor      # [A] preferred speed, px/s
    alive: torch.Tensor      # bool [A] in the scene now
    spawned: torch.Tensor    # bool [A] has entered (alive or arrived)
    recent: torch.Tensor     # [A, M+1, 2] last positions (the residual's history)


def _spawnable(p_new: torch.Tensor, crowd: Crowd, min_gap: float) -> torch.Tensor:
    """bool [n]: candidates at least ``min_gap`` from every alive agent and every earlier candidate."""
    d_old = (p_new[:, None] - crowd.p[None]).norm(dim=-1)  # [n, A]
    clear_old = ((d_old >= min_gap) | ~crowd.alive[None]).all(-1)
    d_new = (p_new[:, None] - p_new[None]).norm(dim=-1)  # [n, n]
    earlier = torch.ones_like(d_new, dtype=torch.bool).tril(-1)
    return clear_old & ~((d_new < min_gap) & earlier).any(-1)


class Simulator:
    """Runs one crowd simulation with a trained BNSP (``model``) or the constant-velocity baseline (None)."""

    def __init__(self, m: SceneMap, cfg: SimConfig, model=None):
        self.m, self.cfg, self.model = m, cfg, model
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.steps = int(round(cfg.duration_s / DT))
        self.pairs = entrance_goal_pairs(m, cfg, self.gen)
        self.pc = model.cfg.physics if model is not None else physics.PhysicsConfig()
        self.grid = build_obstacle_grid([m.obstacles], self.pc, px_per_m=[m.px_per_m])
        self.hist_len = model.cfg.residual_history + 1 if model is not None else H_OBS
        self.k_col_used = []  # per step: mean k_col location over the neighbour pairs in use (m/s^2)

    def _draw_agents(self, n: int):
        k = torch.randint(self.pairs[0].shape[0], (n,), generator=self.gen)
        speeds = torch.as_tensor(self.m.speeds, dtype=torch.float32)
        u = speeds[torch.randint(speeds.numel(), (n,), generator=self.gen)]
        return self.pairs[0][k], self.pairs[1][k], u

    def _spawn_candidates(self, n: int, crowd: Crowd):
        """``n`` entering agents: per agent the first of ``spawn_tries`` drawn entrances with room."""
        tries = self.cfg.spawn_tries
        p0, g0, u0 = self._draw_agents(n * tries)
        gap = self.cfg.spawn_gap * 2 * self.m.radius
        d_old = (p0[:, None] - crowd.p[None]).norm(dim=-1)  # [n * tries, A]
        room = ((d_old >= gap) | ~crowd.alive[None]).all(-1).reshape(n, tries)
        pick = room.float().argmax(-1) + torch.arange(n) * tries  # first try with room (else try 0)
        return p0[pick], g0[pick], u0[pick]

    @torch.no_grad()
    def run(self, progress: bool = False) -> dict:
        """Simulate.

        Returns:
            dict of ``pos`` [T+1, A, 2] px and ``present`` bool [T+1, A] (index = step; index 0 is before
            anyone entered), ``entry`` [A, 2] px entrance positions and ``entry_step`` int64 [A] (the step
            at whose start the agent entered, -1 = never).
        """
        cfg, A, M1 = self.cfg, self.cfg.hnp, self.hist_len
        z2 = torch.zeros(A, 2)
        crowd = Crowd(p=z2.clone(), v=z2.clone(), goal=z2.clone(), speed=torch.zeros(A),
                      alive=torch.zeros(A, dtype=torch.bool), spawned=torch.zeros(A, dtype=torch.bool),
                      recent=torch.zeros(A, M1, 2))
        per_batch = -(-A // cfg.spawn_batches)
        bn = self.model
        if bn is not None:
            hg = bn.goal_net.init_hidden((A,))
            hc = bn.col_net.init_hidden((A,))
            torch.manual_seed(cfg.seed)  # k_env and the k and z draws below
            k_env = torch.distributions.Normal(bn.mu_env, bn.sigma_env).sample()
        traj, present = [crowd.p.clone()], [crowd.alive.clone()]
        entry, entry_step = torch.zeros(A, 2), torch.full((A,), -1, dtype=torch.long)
        for t in progress_bar(range(self.steps), progress, desc=f"sim HNP {A}", leave=False):
            # ---- spawn the next batch where there is room (vectorised over the batch)
            waiting = (~crowd.spawned).nonzero().squeeze(-1)
            if waiting.numel():
                slots = waiting[:per_batch]
                p0, g0, u0 = self._spawn_candidates(slots.numel(), crowd)
                ok = _spawnable(p0, crowd, cfg.spawn_gap * 2 * self.m.radius)
                slots, p0, g0, u0 = slots[ok], p0[ok], g0[ok], u0[ok]
                e = (g0 - p0) / (g0 - p0).norm(dim=-1, keepdim=True)
                v0 = e * u0[:, None]
                back = torch.arange(M1 - 1, -1, -1.0)[:, None, None]  # [M1, 1, 1] steps before entry
                hist = p0[None] - back * (v0 * DT)[None]  # [M1, n, 2] straight walk-in
                crowd.p[slots], crowd.v[slots], crowd.goal[slots], crowd.speed[slots] = p0, v0, g0, u0
                crowd.alive[slots], crowd.spawned[slots] = True, True
                entry[slots], entry_step[slots] = p0, t
                crowd.recent[slots] = hist.transpose(0, 1)
                if bn is not None and slots.numel():
                    h1 = bn.goal_net.init_hidden((slots.numel(),))
                    h2 = bn.col_net.init_hidden((slots.numel(),))
                    for k in range(1, M1 - 1):  # warm-up over the walk-in history (as the guide does)
                        vk = (hist[k] - hist[k - 1]) / DT
                        h1 = bn.goal_net.advance(hist[k], vk, g0, h1)
                        h2 = bn.col_net.advance(vk, h2)
                    hg[0][slots], hg[1][slots] = h1
                    hc[0][slots], hc[1][slots] = h2
            alive = crowd.alive
            if bn is None:
                p_next, v_next = crowd.p + crowd.v * DT, crowd.v
            else:
                p_next, v_next, hg, hc = self._bnsp_step(crowd, k_env, hg, hc)
            crowd.p = torch.where(alive[:, None], p_next, crowd.p)
            crowd.v = torch.where(alive[:, None], v_next, crowd.v)
            crowd.recent = torch.where(alive[:, None, None], torch.cat([crowd.recent[:, 1:], crowd.p[:, None]], 1),
                                       crowd.recent)
            traj.append(crowd.p.clone())
            present.append(alive.clone())
            crowd.alive = alive & ((crowd.goal - crowd.p).norm(dim=-1) >= cfg.arrival_px)
        return {"pos": torch.stack(traj), "present": torch.stack(present), "entry": entry, "entry_step": entry_step}

    def _bnsp_step(self, crowd: Crowd, k_env, hg, hc):
        bn, pc, p, v, valid = self.model, self.pc, crowd.p, crowd.v, crowd.alive
        ppm = self.m.px_per_m
        idx, nmask = physics.neighbours(p, v, valid, pc, px_per_m=ppm)  # [A, N]
        steps_left = ((crowd.goal - p).norm(dim=-1) / (crowd.speed * DT).clamp(min=pc.eps)).clamp(min=1.0)
        gdir = physics.goal_direction(p, v, crowd.goal, steps_left, DT)
        cdir = physics.collision_directions(p, idx, nmask, physics.radius_px(pc.r_col_m, ppm), vel=v,
                                            anticipation=pc.anticipation_s)  # [A, N, 2]
        pts, pmask = lookup(self.grid, torch.zeros(1, dtype=torch.long), p[None])  # [1, A, K, 2]
        edir = physics.environment_direction(p, v, pts[0], pmask[0], pc, px_per_m=ppm)
        mg, sg, hg = bn.goal_net(p, v, crowd.goal, hg)
        mc, sc, hc = bn.col_net(p, v, idx, nmask, hc)
        if self.cfg.k_col_source == "prior":
            mc, sc = torch.full_like(mc, bn.col_net.prior_loc), torch.full_like(sc, bn.col_net.prior_scale)
        k_goal = torch.normal(mg, sg)
        law = bn.col_net.law(mc, sc)
        k_col = law.sample()
        if bool(nmask.any()):
            self.k_col_used.append(float(law.mean[nmask].mean()))
        force = k_goal[:, None] * gdir + ppm * (k_col[..., None] * cdir * nmask[..., None]).sum(-2) + k_env * edir
        force = physics.clamp_force(force, pc.max_force)
        p_next, v_next, p_bar = physics.step(p, v, force, DT)
        if self.cfg.residual:
            z = torch.randn(p.shape[0], bn.cfg.cvae.z_dim) * bn.cfg.sigma_latent
            p_next = p_bar + bn.cvae.decode_masked(z, crowd.recent, p_bar, valid)
        return p_next, v_next, hg, hc


# ---------------------------------------------------------------------------------------------- metrics
def interval_collisions(pos: torch.Tensor, present: torch.Tensor, radius: float, t0: float, t1: float) -> dict:
    """Collisions over steps ``t0/dt .. t1/dt`` (inclusive): pairs present together closer than 2 r.

    Args:
        pos: [T+1, A, 2] px; present: bool [T+1, A].
    """
    s0, s1 = int(round(t0 / DT)), int(round(t1 / DT))
    p, m = pos[s0:s1 + 1], present[s0:s1 + 1]
    d = (p[:, :, None] - p[:, None]).norm(dim=-1)  # [S, A, A]
    both = m[:, :, None] & m[:, None]
    hit = ((d < 2 * radius) & both).any(0).triu(1)  # [A, A]
    n = int(m.any(0).sum())
    pairs = n * (n - 1) // 2
    c = int(hit.sum())
    return {"interval_s": [t0, t1], "agents": n, "collisions": c, "rate": c / pairs if pairs else float("nan")}


def stability(pos: torch.Tensor, present: torch.Tensor, m: SceneMap) -> dict:
    """NaN/inf count and agents outside the walkable area by more than a disc radius for > 1 step."""
    finite = torch.isfinite(pos).all(-1)
    off = ~_at(m.near_walkable, torch.nan_to_num(pos)) & present  # [T+1, A]
    run2 = off[1:] & off[:-1]  # off at two consecutive steps
    return {"non_finite": int((~finite & present).sum()), "off_walkable_steps": int(off.sum()),
            "agents_off_walkable_2_steps": int(run2.any(0).sum()),
            "max_present": int(present.sum(-1).max())}


def _nanmean(xs) -> float:
    """Mean over the finite values (NaN if none: an interval beyond the simulated time has no pairs)."""
    xs = np.asarray(xs, float)
    return float(xs[np.isfinite(xs)].mean()) if np.isfinite(xs).any() else float("nan")


def simulate(m: SceneMap, cfg: SimConfig, model, intervals=PAPER_INTERVALS_S, progress: bool = False) -> dict:
    t0 = time.time()
    simulator = Simulator(m, cfg, model)
    out = simulator.run(progress)
    if cfg.k_col_source not in ("guide", "prior"):
        raise DataError(f"k_col_source must be 'guide' or 'prior', got {cfg.k_col_source!r}")
    name = "cv" if model is None else "bnsp" if cfg.k_col_source == "guide" else "bnsp_prior_k_col"
    res = {"hnp": cfg.hnp, "seed": cfg.seed, "model": name,
           "intervals": [interval_collisions(out["pos"], out["present"], m.radius, a, b) for a, b in intervals],
           **stability(out["pos"], out["present"], m), "seconds": time.time() - t0,
           "mean_k_col_loc": float(np.mean(simulator.k_col_used)) if simulator.k_col_used else None}
    res["mean_rate"] = _nanmean([r["rate"] for r in res["intervals"]])
    res["mean_collisions"] = float(np.mean([r["collisions"] for r in res["intervals"]]))
    return res, out


# ---------------------------------------------------------------------------------------------- outputs
def animate(m: SceneMap, out: dict, path: Path, radius: float, every: int = 1, width_px: int = 400) -> Path:
    """GIF of one run on the scene's reference image (discs to scale; red = in a collision now)."""
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from PIL import Image

    pos, present = out["pos"].numpy(), out["present"].numpy()
    rows, cols = m.walkable.shape
    fig = plt.figure(figsize=(width_px / 80, width_px / 80 * rows / cols), dpi=80)
    ax = fig.add_axes([0, 0, 1, 1])
    if m.image:
        ax.imshow(np.asarray(Image.open(m.image).convert("L").resize((cols // 4, rows // 4))), cmap="gray",
                  extent=(0, cols, rows, 0))
    else:
        ax.imshow(m.walkable.numpy(), cmap="gray", extent=(0, cols, rows, 0))
    ax.set_xlim(0, cols)
    ax.set_ylim(rows, 0)
    ax.axis("off")
    sc = ax.scatter([], [], s=(2 * radius * width_px / cols * 72 / 80) ** 2, c=[], cmap="bwr", vmin=0, vmax=1)
    txt = ax.text(0.01, 0.97, "", color="yellow", fontsize=9, transform=ax.transAxes, va="top",
                  bbox={"facecolor": "black", "alpha": 0.6, "pad": 2})

    def draw(t):
        p, a = pos[t][present[t]], present[t].sum()
        d = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
        sc.set_offsets(p if len(p) else np.zeros((0, 2)))
        sc.set_array((d.min(1) < 2 * radius).astype(float) if len(p) else np.zeros(0))
        txt.set_text(f"t = {t * DT:4.1f} s, {a} agents")
        return sc, txt

    anim = FuncAnimation(fig, draw, frames=range(0, pos.shape[0], every), blit=True)
    anim.save(path, writer=PillowWriter(fps=int(round(1 / DT / every * 2))))
    plt.close(fig)
    return path


def markdown(res: dict) -> str:
    lines = ["# High-density simulation (paper Sec. 4.3, Figs. col_rate and col_number)", "",
             *common.provenance_lines(res),
             f"- model: {res['model_run']} ("
             + (f"the `{res['budget']}` SDD model, trained on SDD train" if res.get("runs_wall_s") is not None
                else "the run given by --run")
             + ", goals given by the simulator)",
             f"- scene `{res['scene']}` ({res['map']}); {res['steps']} steps of {DT} s; "
             f"{res['seeds']} seed(s) per HNP; disc radius {res['radius']} px; mean over intervals "
             + ", ".join(f"{a:g}-{b:g} s" for a, b in PAPER_INTERVALS_S), "",
             "| HNP | BNSP rate | CV rate | BNSP, prior k_col (diagnostic) rate | BNSP collisions | CV collisions | "
             "prior k_col collisions | BNSP rate per interval | max present | NaN | agents off walkable > 1 step (BNSP/CV/prior k_col) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["table"]:
        b, c, q = row["bnsp"], row["cv"], row["bnsp_prior_k_col"]
        per = " / ".join(f"{100 * r:.2f}%" for r in b["rate_per_interval"])
        lines.append(f"| {row['hnp']} | {100 * b['mean_rate']:.2f}% | {100 * c['mean_rate']:.2f}% | {100 * q['mean_rate']:.2f}% | "
                     f"{b['mean_collisions']:.1f} | {c['mean_collisions']:.1f} | {q['mean_collisions']:.1f} | {per} | "
                     f"{b['max_present']} | {b['non_finite'] + q['non_finite']} | "
                     f"{b['agents_off_walkable_2_steps']}/{c['agents_off_walkable_2_steps']}/{q['agents_off_walkable_2_steps']} |")
    lines += ["", "BNSP = the trained model as it is (k_col from its Collision Network). The *prior k_col* curve replaces "
              "only the Collision Network's k_col with draws from the configured prior (the paper's, mean 1 m/s^2, not the "
              "run's learned population law; everything else trained): "
              "a diagnostic of what the repulsion term does when it is switched on, not a trained model."]
    lines += ["", "Paper (Sec. 4.3 on Fig. collision_coupa0, HNP 200): highest interval rate 0.5% (BNSP-SFM), 0.8% "
              "(NSP-SFM); on average Y-net, S-CSR and NSP-SFM are 1400%, 300% and 66.67% worse than BNSP-SFM.", "",
              "## Against the paper", ""]
    lines += [f"- {c}" for c in res["claims"]]
    lines += ["", f"Animation: `{res['animation']}` (HNP {res['animation_hnp']}, seed 0; red = overlapping discs)."]
    return "\n".join(lines) + "\n"


def _series(table, model, key, scale=1.0, fmt="{:.2f}"):
    return ", ".join(f"{r['hnp']}: " + fmt.format(scale * r[model][key]) for r in table)


def claims(table: list[dict], people: dict | None = None) -> list[str]:
    """What the table says against the paper and the issue; ``people``: :func:`people_off_walkable` of the scene."""
    top = table[-1]
    b = top["bnsp"]
    lower = all(r["bnsp"]["mean_rate"] <= r["cv"]["mean_rate"] for r in table)
    fewer = all(r["bnsp"]["mean_collisions"] <= r["cv"]["mean_collisions"] for r in table)
    stable = all(r["bnsp"]["non_finite"] == 0 and r["bnsp"]["agents_off_walkable_2_steps"] == 0 for r in table)
    worst = max(b["rate_per_interval"])
    paper_worst = PAPER_MAX_INTERVAL_RATE_200["BNSP-SFM"]
    kc = b.get("mean_k_col_loc")
    q = top.get("bnsp_prior_k_col")
    extra = []
    if kc is None and q is not None:
        extra.append(f"Why: no approaching neighbour pair came within the neighbour range in the trained model's run, so "
                     f"its Collision Network never acted; with k_col drawn from the prior instead (diagnostic) the rate at "
                     f"HNP {top['hnp']} is {100 * q['mean_rate']:.2f}% against {100 * b['mean_rate']:.2f}%.")
    elif kc is not None and q is not None:
        extra.append(f"Why: the trained Collision Network's mean k_col over the neighbour pairs is {kc:.2f} m/s^2 "
                     f"(prior mean {PriorConfig().k_col_mean:g}); with k_col drawn from the "
                     f"prior instead (diagnostic) the rate at HNP {top['hnp']} is {100 * q['mean_rate']:.2f}% "
                     f"({q['mean_collisions']:.1f} collisions) against {100 * b['mean_rate']:.2f}% for the trained model.")
    return extra + [
        "Paper: BNSP-SFM has the lowest collision rate at every HNP (against NSP-SFM, S-CSR, Y-net). Ours against "
        f"constant velocity (the only baseline run here): {'lower at every HNP' if lower else 'NOT lower at every HNP'} "
        f"(BNSP % by HNP {_series(table, 'bnsp', 'mean_rate', 100)}; CV {_series(table, 'cv', 'mean_rate', 100)}).",
        f"Paper: the highest interval rate of BNSP-SFM at HNP 200 is {100 * paper_worst:.1f}%. Ours at HNP {top['hnp']}: "
        f"{100 * worst:.2f}% (mean {100 * b['mean_rate']:.2f}%): "
        + ("holds." if worst <= paper_worst else "does NOT hold (ours is higher)."),
        "Paper: BNSP-SFM has the fewest collisions at every HNP and the slowest growth with density. Ours: "
        f"{'fewer than CV at every HNP' if fewer else 'NOT fewer than CV at every HNP'} (BNSP "
        f"{_series(table, 'bnsp', 'mean_collisions', fmt='{:.1f}')}; CV {_series(table, 'cv', 'mean_collisions', fmt='{:.1f}')}).",
        "Issue requirement: numerically stable for the whole simulation at the top HNP (no NaN, nobody more than a "
        f"disc radius off the walkable area for more than a step): {'holds' if stable else 'does NOT hold'} "
        f"(BNSP at HNP {top['hnp']}: {b['non_finite']} non-finite positions, {b['agents_off_walkable_2_steps']} agents off)."
        + ("" if people is None else
           f" The map's walkable area is not where people walk: under the same criterion "
           f"{100 * people['agent_windows_off_2_steps']:.0f}% of the scene's real people (of {people['agent_windows']} "
           f"in its 8 s test windows) are off it for more than a step, and {100 * people['positions']:.0f}% of their "
           f"positions are."),
    ]


def parse_args(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.experiments.simulation", description=__doc__.split("\n")[0])
    common.parse_common(ap)
    ap.add_argument("--scene", default=SimConfig.scene, help="SDD scene with a semantic map (default %(default)s)")
    ap.add_argument("--hnp", default=",".join(map(str, PAPER_HNP)), help="comma list of HNP (default %(default)s)")
    ap.add_argument("--seeds", type=int, help="simulations per HNP and model (default: 3, smoke budget 1)")
    ap.add_argument("--duration", type=float, default=SimConfig.duration_s, help="seconds (default %(default)s)")
    ap.add_argument("--no-residual", action="store_true", help="phase-1 physics only in the simulator")
    ap.add_argument("--run", help="use this inference.svi run directory instead of the budget's SDD model")
    args = ap.parse_args(argv)
    try:
        args.hnp = [int(x) for x in args.hnp.split(",") if x.strip()]
    except ValueError:
        raise DataError(f"--hnp: expected a comma list of integers, got {args.hnp!r}") from None
    if not args.hnp or min(args.hnp) < 2:
        raise DataError("--hnp: every HNP must be >= 2")
    if args.seeds is None:
        args.seeds = 1 if args.budget == "smoke" else 3
    if args.seeds < 1 or args.duration <= 0:
        raise DataError("--seeds must be >= 1 and --duration > 0")
    return args


def sdd_model_run(budget: str, seed: int, runs: Path, progress: bool) -> tuple[Path, float]:
    """The budget's SDD model (trained once and shared with cross_scene, ablations and data_efficiency) and
    its training + test wall seconds."""
    spec = common.exp_spec("sdd", "sdd", test_windows=common.BUDGETS[budget]["test_windows"], seed=seed)
    run, _, wall = common.train_or_reuse(spec, budget, seed, runs, progress=progress)
    return run, wall


@cli_errors
def main(argv=None) -> dict:
    args = parse_args(argv)
    t0 = time.time()
    torch.set_num_threads(1)
    run, wall = ((Path(args.run), None) if args.run else
                 sdd_model_run(args.budget, args.seed, Path(args.runs), not args.no_progress))
    _, model, _ = common.load_trained(run)
    base = SimConfig(scene=args.scene, duration_s=args.duration, residual=not args.no_residual)
    with common.stage(f"map of {args.scene}"):
        m = scene_map(args.scene, base.clearance_px)
        people = people_off_walkable(m)
    table, runs_out, keep = [], [], None
    for hnp in args.hnp:
        row = {"hnp": hnp}
        for name, mdl, src in (("bnsp", model, "guide"), ("cv", None, "guide"), ("bnsp_prior_k_col", model, "prior")):
            reps = []
            for s in range(args.seeds):
                r, out = simulate(m, replace(base, hnp=hnp, seed=args.seed * 1000 + s, k_col_source=src), mdl,
                                  progress=not args.no_progress)
                reps.append(r)
                if name == "bnsp" and hnp == max(args.hnp) and s == 0:
                    keep = out
            row[name] = {"mean_rate": _nanmean([r["mean_rate"] for r in reps]),
                         "mean_collisions": float(np.mean([r["mean_collisions"] for r in reps])),
                         "rate_per_interval": [_nanmean([r["intervals"][i]["rate"] for r in reps])
                                               for i in range(len(PAPER_INTERVALS_S))],
                         "collisions_per_interval": [float(np.mean([r["intervals"][i]["collisions"] for r in reps]))
                                                     for i in range(len(PAPER_INTERVALS_S))],
                         "non_finite": sum(r["non_finite"] for r in reps),
                         "agents_off_walkable_2_steps": sum(r["agents_off_walkable_2_steps"] for r in reps),
                         "max_present": max(r["max_present"] for r in reps),
                         "mean_k_col_loc": (float(np.mean([r["mean_k_col_loc"] for r in reps]))
                                            if reps[0]["mean_k_col_loc"] is not None else None)}
            runs_out += reps
            print(f"[HNP {hnp}] {name}: collision rate {100 * row[name]['mean_rate']:.2f}%, "
                  f"{row[name]['mean_collisions']:.1f} collisions (mean of 3 intervals, {args.seeds} seeds); "
                  f"non-finite {row[name]['non_finite']}, agents off walkable {row[name]['agents_off_walkable_2_steps']}",
                  flush=True)
        table.append(row)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    gif = out_dir / "simulation.gif"
    with common.stage(f"animation of HNP {max(args.hnp)}"):
        animate(m, keep, gif, m.radius, every=2 if args.budget != "smoke" else 5)
    fig, (ax1, ax2) = common.figure(2)
    x = [r["hnp"] for r in table]
    common.curves(ax1, x, {"BNSP (ours)": [100 * r["bnsp"]["mean_rate"] for r in table],
                           "constant velocity": [100 * r["cv"]["mean_rate"] for r in table],
                           "BNSP, k_col from the prior (diagnostic)": [100 * r["bnsp_prior_k_col"]["mean_rate"] for r in table]},
                  "number of agents (HNP)", "collision rate (%)", f"collision rate, {args.scene}")
    ax1.scatter([200], [100 * PAPER_MAX_INTERVAL_RATE_200["BNSP-SFM"]], marker="*", s=120, c="k",
                label="paper BNSP-SFM, worst interval (HNP 200)")
    ax1.legend(fontsize=8)
    common.curves(ax2, x, {"BNSP (ours)": [r["bnsp"]["mean_collisions"] for r in table],
                           "constant velocity": [r["cv"]["mean_collisions"] for r in table],
                           "BNSP, k_col from the prior (diagnostic)": [r["bnsp_prior_k_col"]["mean_collisions"] for r in table]},
                  "number of agents (HNP)", "collisions (mean of 3 intervals)", f"number of collisions, {args.scene}")
    res = {**common.provenance("simulation", args.budget, argv, t0), "model_run": common.repo_relative(run), "runs_wall_s": wall,
           "scene": args.scene,
           "map": "SDD semantic mask, walkable = classes 1, 2", "steps": int(round(args.duration / DT)),
           "seeds": args.seeds, "radius": m.radius, "config": asdict(base), "table": table, "runs": runs_out,
           "animation": str(gif.relative_to(common.REPO_ROOT) if gif.is_relative_to(common.REPO_ROOT) else gif),
           "animation_hnp": max(args.hnp), "paper_max_interval_rate_hnp200": PAPER_MAX_INTERVAL_RATE_200,
           "paper_worse_than_bnsp": PAPER_WORSE_THAN_BNSP, "people_off_walkable": people}
    res["claims"] = claims(table, people)
    common.write_outputs("simulation", res, markdown(res), fig, out_dir)
    common.write_summary(out_dir)
    print(f"wrote {gif}")
    return res


if __name__ == "__main__":
    main()
