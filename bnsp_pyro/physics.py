"""Stochastic social-force physics of BNSP-SFM (paper Sec. 3.2-3.3), as pure tensor functions.

All functions run in *model units* (pixels, seconds) and are vectorised over arbitrary leading batch
dims ``...`` (samples ``S``, windows ``W``), agents ``A``, neighbours ``N`` and obstacle points ``K``.
The coefficients ``k_goal``, ``k_col``, ``k_env`` are *arguments*: priors and networks live elsewhere.

The collision physics is stated in metres (ours, docs/departures.md, "collision physics in metres"): the
potential's radius ``r_col_m`` and the neighbour range ``neighbour_radius_m`` are converted per window
through its scene's pixels per metre (``px_per_m``, from the homography or the SDD scale), and ``k_col``
is in m/s^2, so that a pedestrian on eth (~22 px/m) and one on zara (~43 px/m) feel the same force at
the same distance in metres. The callers pass the radii in px (:func:`radius_px`) and multiply
``k_col`` by ``px_per_m``.
Each ``*_direction`` function returns the force per unit coefficient, so that

* eq. (f_att):     ``F_goal = k_goal * [(p_T - p) / ((T - t) dt) - v]``            -> :func:`goal_direction`
* eq. (repulsion): ``F_col = s sum_j k_col_ij * (-grad_r r_col exp(-|r_ij| / r_col))``
                   ``      = s sum_j k_col_ij * exp(-|r_ij| / r_col) r_ij / |r_ij|``,
                   ``s`` = px per metre (``k_col`` in m/s^2), ``r_col`` = ``r_col_m`` s px,
                   ``r_ij = p_i - p_j``, ``j in Omega_i(t)``                          -> :func:`collision_directions`
* eq. (f_env):     ``F_env = k_env * sum_obj (p - p_obj) / |p - p_obj|^2``            -> :func:`environment_direction`
* eq. (bnsde), semi-implicit Euler as in the reference code:
                   ``v' = v + (F_goal + F_col + F_env) dt``,  ``p_bar = p + v' dt``,  ``p' = p_bar + eps``
                                                                                      -> :func:`step`

The gradient in eq. (repulsion) is taken analytically (the reference code uses a finite difference
with delta = 1e-3 px, ``model_repulsion.py::f_ab_fun``); norms are clamped at ``eps`` so masked slots
(which point at the agent itself, ``r = 0``) have finite, zero gradients, and so do pairs of agents on the
same spot (``|r_ij| <= eps``), which exert no force.

What the authors' reference code does (read with the search tools, realcrane/
Human-Trajectory-Forecasting-with-Explainable-Behavioral-Uncertainty, ``model_repulsion.py``; the same
rules are in realcrane/Human-Trajectory-Prediction-via-Neural-Social-Physics):

* Neighbours (``BNSP_repulsion.forward_coefficient_people``): for agent ``i`` every other pedestrian
  in the scene's "supplement" (all annotated people at that frame, including those not present for the
  whole window) with ``|p_j - p_i| < r_pixel = 100`` px and ``cos(angle(p_j - p_i, v_i)) > cos(pi/3)``
  (a 120 degree field of view centred on the velocity), at most ``max_peds = 25`` slots, taken in
  supplement order. With ``v_i = 0`` their cosine is NaN, so such an agent has *no* neighbours; we
  instead use all directions (the brief's rule), and we keep the 25 *nearest*. Padding agents (not
  ``valid``) have no neighbours and are nobody's neighbour.
* Obstacles (``environment`` / ``calculate_F2``, ``k_scope = 50``): the semantic map is cropped to the
  axis-aligned box between ``p`` and ``p + sign(v) * 50`` px (per axis, so the box lies in the
  velocity's quadrant, "ahead" of the agent; a 1-px line if one velocity component is 0, nothing if
  both are). For each obstacle label (SDD labels 5 and 3 with weight 1, label 4 with weight
  ``k_label_4 = 0.2``) the *mean* pixel coordinate ``c`` of that label inside the box is taken, and
  the force is ``k_env * (p - c) / |p - c|^2`` (one term per label, skipped if the box has none). The
  position is detached there (no gradient through F_env). We have one obstacle class (non-walkable
  pixels of a walkable mask), and implement the box continuously: an obstacle point ``q`` is in the box
  iff for each axis ``d`` with ``v_d != 0``: ``0 <= sign(v_d) (q_d - p_d) <= env_reach``, and for an
  axis with ``v_d = 0``: ``|q_d - p_d| <= 1/2`` px. ``env_reduce = "mean"`` reproduces the
  reference (one term at the centroid of the points in the box, which is independent of how densely
  the obstacle pixels are subsampled and is what the ``k_env ~ N(65, 10)`` prior was fitted with);
  ``env_reduce = "sum"`` is eq. (f_env) read literally (one term per point; scales with point density).
  Membership in the box is piecewise constant in ``p``; the gradient flows through ``p - c`` only.

The obstacle force we use by default, ``env_reduce = "disc"`` (ours, docs/departures.md, "an obstacle force
that looks all around"): the reference's box lies in the velocity's quadrant, so a wall that a neighbour pushes
her towards from the side, or one she backs into, does not push back (the 200-person simulation put 49 of 600
agents off the walkable area that way, and a 20x ``k_env`` still left 41). Instead ``c`` is the centroid of the
obstacle points within ``env_range_m`` metres of her in *every* direction, and the force is stated in metres like
the collision force: ``F_env = k_env (p - c)_m / max(|p - c|_m, env_min_dist_m)^2`` m/s^2 with ``k_env`` in m^2/s^2, i.e. ``s^2 k_env (p - c) / max(|p - c|, env_min_dist_m s)^2`` px/s^2 with ``s``
the scene's px per metre. Near a straight wall the centroid lies inside the wall, so she is pushed away from it;
just inside an obstacle's edge the centroid lies deeper inside, so she is pushed out; in the middle of a
symmetric corridor the two walls cancel. Like the collision force, which acts on pairs closing in, it acts only
while she moves towards the centroid (``(c - p) . v > 0``): a person walking along a wall, or away from it, or
standing, feels nothing. The radius, floor and prior are the reference's pixels at SDD's median
scale (25.2 px/m): a disc of the 50 px box's area (1.1 m), 5 px (0.2 m), ``N(65, 10)`` px^2/s^2
(``N(0.10, 0.016)`` m^2/s^2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor


R_COL_M = 0.3               # m, potential radius (derivation: docs/departures.md)
NEIGHBOUR_RADIUS_M = 2.0    # m, neighbour range (derivation: docs/departures.md)
ANTICIPATION_S = 1.0        # s, horizon of the predicted closest approach (derivation: docs/departures.md)
CONTACT_RADIUS_M = 0.5      # m, personal space: closer neighbours count in any direction (docs/departures.md)
DEFAULT_PX_PER_M = 40.0     # px per metre where a scene states none (the synthetic crowd's and users' default)
ENV_RANGE_M = 1.1           # m, radius of the obstacle disc around a person (derivation: module docstring)
ENV_MIN_DIST_M = 0.2        # m, floor of |p - c| in the disc rule (the reference's 5 px at 25.2 px/m)
ENV_REDUCES = ("disc", "mean", "sum")


@dataclass(frozen=True)
class PhysicsConfig:
    """Hyperparameters of the force model (model units: px, s).

    Attributes:
        dt: time step, s (paper Sec. 4.1: 0.4 s).
        r_col_m: radius of the repulsive potential ``r_col exp(-|r| / r_col)``, metres (ours; the
            reference code's ``sigma = r_pixel = 100`` px is 2.2-4.5 m; docs/departures.md).
        neighbour_radius_m: neighbours are closer than this, metres (ours; reference ``r_pixel = 100`` px).
        approaching_only: a neighbour must also be closing in (``(v_i - v_j) . (p_j - p_i) > 0``): the
            repulsion acts on pairs that are getting closer, not on someone walking away ahead (ours;
            docs/departures.md). False = the reference rule (range and field of view only).
        anticipation_s: the potential is evaluated at the pair's predicted closest approach within this
            horizon, s, at their current relative velocity (ours; docs/departures.md): ``r_ij + v_ij tau`` with
            ``tau = clamp(-(r_ij . v_ij) / |v_ij|^2, 0, anticipation_s)``, ``v_ij = v_i - v_j``. 0 = the paper's
            current distance ``r_ij``.
        contact_radius_m: neighbours closer than this, metres, count whatever their direction and whether or
            not they are closing in (ours; docs/departures.md): without it a push from one neighbour sends an
            agent into someone beside or behind her, who is outside her field of view. 0 = off.
        fov_deg: full field of view centred on the velocity, degrees (reference ``cos(pi/3)`` = 120 deg).
        max_neighbours: neighbour slots per agent (reference ``max_peds = 25``).
        env_reach: side of the obstacle box ahead of the agent, px (reference ``k_scope = 50``; the box rules).
        env_reduce: ``"disc"`` (ours, default: one term at the centroid of the obstacle points within
            ``env_range_m`` all around, ``k_env`` in m^2/s^2), ``"mean"`` (reference code: one term at the centroid
            of the obstacle points in the box ahead, ``k_env`` in px^2/s^2) or ``"sum"`` (eq. f_env literally:
            one term per point in the box).
        env_range_m: radius of the obstacle disc, metres (``"disc"`` only).
        env_min_dist_m: floor of ``|p - c|``, metres (``"disc"`` only; ``env_min_dist`` px for the box rules).
        eps: clamp for norms, px (and px/s for speeds).
    """

    dt: float = 0.4
    r_col_m: float = R_COL_M
    neighbour_radius_m: float = NEIGHBOUR_RADIUS_M
    approaching_only: bool = True
    anticipation_s: float = ANTICIPATION_S
    contact_radius_m: float = CONTACT_RADIUS_M
    fov_deg: float = 120.0
    max_neighbours: int = 25
    env_reach: float = 50.0
    env_reduce: str = "disc"
    env_range_m: float = ENV_RANGE_M
    env_min_dist_m: float = ENV_MIN_DIST_M
    eps: float = 1e-6
    # Numerical safeguards (ours), far outside what pedestrians do (40 px ~ 1 m in ETH/UCY pixels):
    env_min_dist: float = 5.0       # px (box rules); |p - c| is clamped here, so F_env <= k_env / 5 px
    max_force: float = 1000.0       # px/s^2; the total force's magnitude is clamped to this


# Below this anticipated distance (px) a pair is pushed along its current displacement (its direction is undefined).
ANTICIPATED_MIN_PX = 1e-3

# Half a pixel: the reference crops a 1-px line of the map when one velocity component is 0.
ZERO_AXIS_HALF_WIDTH_PX = 0.5


def _safe_norm(x: Tensor, eps: float) -> Tensor:
    """|x| over the last dim, clamped below at ``eps`` (finite gradient at 0)."""
    return x.square().sum(-1).clamp_min(eps * eps).sqrt()


def radius_px(radius_m: float, px_per_m) -> Tensor | float:
    """A radius in metres as px of each window: ``radius_m * px_per_m`` (``px_per_m`` a number or a tensor)."""
    return radius_m * px_per_m


def num_neighbour_slots(num_agents: int, cfg: PhysicsConfig) -> int:
    """``N = min(cfg.max_neighbours, max(A - 1, 1))``."""
    return min(cfg.max_neighbours, max(num_agents - 1, 1))


def neighbours(pos: Tensor, vel: Tensor, valid: Tensor, cfg: PhysicsConfig,
               others: Tensor | None = None, px_per_m=DEFAULT_PX_PER_M,
               others_vel: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Neighbourhood ``Omega_i(t)`` of every agent, nearest first.

    ``j`` is a neighbour of ``i`` if ``valid[i]``, ``valid[j]``, ``j != i``,
    ``|p_j - p_i| < cfg.neighbour_radius_m * px_per_m`` and ``p_j`` lies strictly inside the field of view
    (``cfg.fov_deg``, centred on ``v_i``); if ``|v_i| < cfg.eps`` every direction counts. With
    ``cfg.approaching_only`` the pair must also be closing in: ``(v_i - v_j) . (p_j - p_i) > 0``. Whoever is
    closer than ``cfg.contact_radius_m * px_per_m`` is a neighbour whatever the direction and closing speed.

    Args:
        pos: float [..., A, 2] positions, px.
        vel: float [..., A, 2] velocities, px/s.
        valid: bool [..., A] real (not padding) agents.
        cfg: physics hyperparameters.
        others: optional float [..., A, 2] positions at which the *other* agents are seen (default
            ``pos``); the ground-truth-neighbours oracle passes their true positions here.
        px_per_m: pixels per metre, a number or a tensor broadcastable to [..., A, A] (e.g. [W, 1, 1]).
        others_vel: optional [..., A, 2] velocities of the other agents where ``others`` is given (default ``vel``).

    Returns:
        ``(idx, mask)``: long [..., A, N] neighbour indices into the agent dim and bool [..., A, N]
        slot in use, ``N = min(cfg.max_neighbours, max(A - 1, 1))``. Unused slots hold ``i`` itself
        with ``mask`` False.
    """
    A = pos.shape[-2]
    n = num_neighbour_slots(A, cfg)
    with torch.no_grad():
        o = pos if others is None else others
        d = o.unsqueeze(-3) - pos.unsqueeze(-2)  # [..., A(i), A(j), 2] = p_j - p_i
        dist = _safe_norm(d, cfg.eps)  # [..., A, A]
        speed = _safe_norm(vel, cfg.eps)  # [..., A]
        cos = (d * vel.unsqueeze(-2)).sum(-1) / (dist * speed.unsqueeze(-1))  # [..., A, A]
        standing = vel.square().sum(-1) < cfg.eps * cfg.eps  # [..., A]
        in_fov = (cos > math.cos(math.radians(cfg.fov_deg) / 2)) | standing.unsqueeze(-1)
        eye = torch.eye(A, dtype=torch.bool, device=pos.device)
        near = dist < radius_px(cfg.neighbour_radius_m, px_per_m)
        cand = valid.unsqueeze(-1) & valid.unsqueeze(-2) & ~eye & near & in_fov
        if cfg.approaching_only:
            ov = vel if others_vel is None else others_vel
            closing = ((vel.unsqueeze(-2) - ov.unsqueeze(-3)) * d).sum(-1) > 0  # [..., A(i), A(j)]
            cand = cand & closing
        if cfg.contact_radius_m > 0:
            touching = dist < radius_px(cfg.contact_radius_m, px_per_m)
            cand = cand | (valid.unsqueeze(-1) & valid.unsqueeze(-2) & ~eye & touching)
        key = torch.where(cand, dist, torch.full_like(dist, math.inf))
        top, idx = torch.topk(key, n, dim=-1, largest=False, sorted=True)  # [..., A, N]
        mask = torch.isfinite(top)
        self_idx = torch.arange(A, device=pos.device).unsqueeze(-1).expand(A, n)  # [A, N]
        idx = torch.where(mask, idx, self_idx)
    return idx, mask


def gather_neighbours(x: Tensor, idx: Tensor) -> Tensor:
    """Per-agent quantities of each neighbour slot.

    Args:
        x: [..., A, D] per-agent features (e.g. positions px, velocities px/s).
        idx: long [..., A, N] neighbour indices (leading dims broadcast against ``x``'s).

    Returns:
        [..., A, N, D] with ``out[..., i, k, :] = x[..., idx[..., i, k], :]``.
    """
    batch = torch.broadcast_shapes(x.shape[:-2], idx.shape[:-2])
    A, D = x.shape[-2:]
    n = idx.shape[-1]
    src = x.expand(*batch, A, D).unsqueeze(-3).expand(*batch, A, A, D)  # [..., A(i), A(j), D] view
    index = idx.expand(*batch, A, n).unsqueeze(-1).expand(*batch, A, n, D)  # [..., A, N, D]
    return torch.gather(src, -2, index)


def goal_direction(pos: Tensor, vel: Tensor, goal: Tensor, steps_left, dt: float) -> Tensor:
    """Expected velocity correction towards the destination (eq. f_att without ``k_goal``).

    Args:
        pos: float [..., A, 2] positions ``p^t``, px.
        vel: float [..., A, 2] velocities, px/s.
        goal: float [..., A, 2] destinations ``p^T``, px.
        steps_left: ``T - t`` (>= 1), a number or a tensor broadcastable to ``pos.shape[:-1]``.
        dt: time step, s.

    Returns:
        float [..., A, 2] ``(p^T - p^t) / ((T - t) dt) - v^t``, px/s; ``F_goal = k_goal[..., None] * out``
        (px/s^2 with ``k_goal`` in 1/s).
    """
    steps = torch.as_tensor(steps_left, dtype=pos.dtype, device=pos.device)
    if steps.dim() > 0:
        steps = steps.unsqueeze(-1)
    return (goal - pos) / (steps * dt) - vel


def collision_directions(pos: Tensor, idx: Tensor, mask: Tensor, r_col,
                         eps: float = PhysicsConfig.eps, others: Tensor | None = None, vel: Tensor | None = None,
                         others_vel: Tensor | None = None, anticipation: float = 0.0) -> Tensor:
    """Repulsion of each neighbour per unit ``k_col`` (eq. repulsion), at the current or the anticipated distance.

    Args:
        pos: float [..., A, 2] positions, px.
        idx: long [..., A, N] neighbour indices (from :func:`neighbours`).
        mask: bool [..., A, N] slot in use.
        r_col: potential radius, px: a number or a tensor broadcastable to [..., A, N, 1] (e.g. [W, 1, 1, 1],
            :func:`radius_px` of ``cfg.r_col_m``).
        eps: norm clamp, px.
        others: optional [..., A, 2] positions of the other agents (default ``pos``; see :func:`neighbours`).
        vel, others_vel: [..., A, 2] velocities, px/s (``others_vel`` defaults to ``vel``); needed when
            ``anticipation`` > 0.
        anticipation: horizon, s (:attr:`PhysicsConfig.anticipation_s`): ``r`` is then the predicted
            displacement at the pair's closest approach within it, ``r_ij + (v_i - v_j) tau``; 0 = ``r_ij``.

    Returns:
        float [..., A, N, 2] ``-grad_r [r_col exp(-|r| / r_col)] = exp(-|r| / r_col) r / |r|`` with
        ``r = p_i - p_j`` (or its anticipated value; unitless direction times a decay), zero where ``~mask``.
        A pair on course for the same spot (anticipated ``|r|`` <= 1e-3 px) is pushed along ``p_i - p_j``.
        ``F_col = px_per_m * (k_col[..., None] * out).sum(-2)`` in px/s^2 with ``k_col`` in m/s^2.
    """
    r = pos.unsqueeze(-2) - gather_neighbours(pos if others is None else others, idx)  # [..., A, N, 2]
    if anticipation > 0:
        if vel is None:
            raise ValueError("collision_directions: anticipation > 0 needs the velocities (vel)")
        vr = vel.unsqueeze(-2) - gather_neighbours(vel if others_vel is None else others_vel, idx)  # v_i - v_j
        tau = (-(r * vr).sum(-1, keepdim=True) / vr.square().sum(-1, keepdim=True).clamp_min(eps * eps))
        ahead = r + vr * tau.clamp(0.0, anticipation)  # [..., A, N, 2] displacement at the closest approach
        # a pair on course for the very same spot keeps the direction of its current displacement
        r = torch.where(ahead.square().sum(-1, keepdim=True) > ANTICIPATED_MIN_PX ** 2, ahead, r)
    dist = _safe_norm(r, eps).unsqueeze(-1)  # [..., A, N, 1]
    out = torch.exp(-dist / r_col) * r / dist
    # Two agents on the same spot (|r| <= eps: a track annotated twice, standing) push in no direction: zero
    # force and, through ``where``, zero gradient (1 / eps otherwise, which overflowed SVI's rollout to NaN).
    apart = r.square().sum(-1, keepdim=True) > eps * eps  # [..., A, N, 1]; not ``dist > eps`` (float rounding)
    return torch.where(mask.unsqueeze(-1) & apart, out, torch.zeros_like(out))


def in_obstacle_box(pos: Tensor, vel: Tensor, obs_pts: Tensor, obs_mask: Tensor, cfg: PhysicsConfig) -> Tensor:
    """Which candidate obstacle points lie in the box ahead of each agent (reference code rule).

    Args:
        pos: float [..., A, 2] positions, px.
        vel: float [..., A, 2] velocities, px/s.
        obs_pts: float [..., A, K, 2] candidate obstacle points, px.
        obs_mask: bool [..., A, K] candidate in use.
        cfg: physics hyperparameters (``env_reach``, ``eps``).

    Returns:
        bool [..., A, K]: for every axis ``d``, ``0 <= sign(v_d) (q_d - p_d) <= env_reach`` if
        ``v_d != 0``, else ``|q_d - p_d| <= 1/2``; all False for agents with ``|v| < eps``.
    """
    rel = obs_pts - pos.unsqueeze(-2)  # [..., A, K, 2] q - p
    sgn = torch.sign(vel).unsqueeze(-2)  # [..., A, 1, 2]
    ahead = sgn * rel
    per_axis = torch.where(sgn != 0, (ahead >= 0) & (ahead <= cfg.env_reach),
                           rel.abs() <= ZERO_AXIS_HALF_WIDTH_PX)
    moving = (vel.square().sum(-1) >= cfg.eps * cfg.eps).unsqueeze(-1)  # [..., A, 1]
    return per_axis.all(-1) & obs_mask & moving


def _per_agent(x, like: Tensor) -> Tensor:
    """A number or a tensor broadcastable to [..., A] as a tensor [..., A, 1] (or a 0-d one) of ``like``'s dtype."""
    t = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return t.unsqueeze(-1) if t.dim() > 0 else t


def k_env_unit(cfg: PhysicsConfig) -> str:
    """The unit of ``k_env`` under ``cfg``'s obstacle rule: ``"m^2/s^2"`` (the disc) or ``"px^2/s^2"`` (the box rules)."""
    return "m^2/s^2" if cfg.env_reduce == "disc" else "px^2/s^2"


def env_reach_px(cfg: PhysicsConfig, px_per_m=DEFAULT_PX_PER_M):
    """How far from an agent, px per axis, an obstacle point can count: ``env_range_m * px_per_m`` for the disc,
    ``env_reach`` for the box rules (what :func:`bnsp_pyro.obstacles.build_obstacle_grid` must cover)."""
    return cfg.env_range_m * px_per_m if cfg.env_reduce == "disc" else cfg.env_reach


def in_obstacle_region(pos: Tensor, vel: Tensor, obs_pts: Tensor, obs_mask: Tensor, cfg: PhysicsConfig,
                       px_per_m=DEFAULT_PX_PER_M) -> Tensor:
    """Which candidate obstacle points act on each agent: within ``env_range_m`` all around (``"disc"``), or in
    the box ahead (:func:`in_obstacle_box`, the reference's rules).

    Args:
        pos, vel: float [..., A, 2] px, px/s; obs_pts: float [..., A, K, 2] px; obs_mask: bool [..., A, K].
        px_per_m: a number or a tensor broadcastable to [..., A] (the disc only).

    Returns:
        bool [..., A, K].
    """
    if cfg.env_reduce != "disc":
        return in_obstacle_box(pos, vel, obs_pts, obs_mask, cfg)
    reach = _per_agent(radius_px(cfg.env_range_m, px_per_m), pos)  # [..., A, 1]
    return ((obs_pts - pos.unsqueeze(-2)).square().sum(-1) <= reach * reach) & obs_mask


def environment_direction(pos: Tensor, vel: Tensor, obs_pts: Tensor, obs_mask: Tensor,
                          cfg: PhysicsConfig, px_per_m=DEFAULT_PX_PER_M) -> Tensor:
    """Obstacle repulsion per unit ``k_env`` (eq. f_env), with the obstacle points of ``cfg.env_reduce``.

    Args:
        pos: float [..., A, 2] positions, px.
        vel: float [..., A, 2] velocities, px/s.
        obs_pts: float [..., A, K, 2] candidate obstacle points per agent, px (e.g. from
            :func:`bnsp_pyro.obstacles.lookup`; must include every point that acts, :func:`in_obstacle_region`).
        obs_mask: bool [..., A, K] candidate in use.
        cfg: physics hyperparameters.
        px_per_m: pixels per metre, a number or a tensor broadcastable to [..., A] (``"disc"`` only).

    Returns:
        float [..., A, 2]. With ``B`` the points that act (:func:`in_obstacle_region`) and ``c`` their mean:
        ``"disc"``: ``s^2 (p - c) / max(|p - c|, env_min_dist_m s)^2`` in px/m^2, ``s`` = ``px_per_m``
        (``F_env = k_env * out`` px/s^2 with ``k_env`` in m^2/s^2), and 0 unless ``(c - p) . v > 0``;
        ``"mean"``: ``(p - c) / |p - c|^2`` in 1/px (``k_env`` in px^2/s^2);
        ``"sum"``: ``sum_{q in B} (p - q) / |p - q|^2`` in 1/px. 0 where ``B`` is empty.
    """
    if cfg.env_reduce in ("mean", "disc"):
        # Which points act, and their centroid, are piecewise constant in (p, v): no gradient flows through
        # them (the obstacle points are data), so they are computed outside autograd.
        with torch.no_grad():
            inside = in_obstacle_region(pos, vel, obs_pts, obs_mask, cfg, px_per_m)  # [..., A, K]
            w = inside.to(pos.dtype)
            pts = torch.where(inside.unsqueeze(-1), obs_pts, torch.zeros_like(obs_pts))  # keeps padding finite
            count = w.sum(-1, keepdim=True)  # [..., A, 1]
            centroid = torch.einsum("...k,...kd->...d", w, pts) / count.clamp_min(1)
        return centroid_repulsion(pos, vel, centroid, count > 0, cfg, px_per_m)
    if cfg.env_reduce == "sum":
        inside = in_obstacle_box(pos, vel, obs_pts, obs_mask, cfg)  # [..., A, K]
        w = inside.to(pos.dtype).unsqueeze(-1)  # [..., A, K, 1]
        pts = torch.where(inside.unsqueeze(-1), obs_pts, torch.zeros_like(obs_pts))  # keeps padding finite
        diff = pos.unsqueeze(-2) - pts  # [..., A, K, 2]
        return (w * diff / diff.square().sum(-1, keepdim=True).clamp_min(max(cfg.env_min_dist ** 2, cfg.eps))).sum(-2)
    raise ValueError(f"env_reduce must be one of {ENV_REDUCES}, got {cfg.env_reduce!r}")


def centroid_repulsion(pos: Tensor, vel: Tensor, centroid: Tensor, acts: Tensor, cfg: PhysicsConfig,
                       px_per_m=DEFAULT_PX_PER_M) -> Tensor:
    """The one term of eq. (f_env) at the obstacle points' centroid, per unit ``k_env`` (``"disc"`` and ``"mean"``).

    Args:
        pos, vel, centroid: float [..., A, 2] px, px/s, px (the centroid outside autograd).
        acts: bool [..., A, 1] some point acts (the disc also needs ``(c - p) . v > 0``).
        px_per_m: a number or a tensor broadcastable to [..., A] (``"disc"`` only).

    Returns:
        float [..., A, 2], see :func:`environment_direction`.
    """
    diff = pos - centroid  # [..., A, 2]
    if cfg.env_reduce == "disc":
        # A wall pushes only while she is moving towards it (the centroid ahead, ``(c - p) . v > 0``), as the collision
        # force acts only on pairs closing in: walking along or away from a wall, or standing beside it, is what people
        # do there, and a push then is only a bias the goal force has to undo (phase 1 on univ, validation ADE with
        # true goals at step 50: 0.121 m ungated, 0.108 gated, 0.106 with the reference's box; docs/history.md).
        acts = acts & ((centroid - pos).detach() * vel.detach()).sum(-1, keepdim=True).gt(0)
        s = _per_agent(px_per_m, pos)  # [..., A, 1]
        floor = (cfg.env_min_dist_m * s).square().clamp_min(cfg.eps)
        out = s * s * diff / torch.maximum(diff.square().sum(-1, keepdim=True), floor)
    else:
        out = diff / diff.square().sum(-1, keepdim=True).clamp_min(max(cfg.env_min_dist ** 2, cfg.eps))
    return torch.where(acts, out, torch.zeros_like(out))


def clamp_force(force: Tensor, max_force: float) -> Tensor:
    """Scale force vectors [..., 2] down to at most ``max_force`` in magnitude (numerical safeguard)."""
    norm = force.norm(dim=-1, keepdim=True)
    return force * (max_force / norm.clamp_min(max_force))


def total_force(k_goal: Tensor, goal_dir: Tensor, k_col: Tensor, col_dirs: Tensor, k_env,
                env_dir: Tensor, px_per_m=DEFAULT_PX_PER_M) -> Tensor:
    """``F = k_goal * goal_dir + px_per_m sum_j k_col_j * col_dir_j + k_env * env_dir`` (eq. forces).

    Args:
        k_goal: [..., A] 1/s.
        goal_dir: [..., A, 2] px/s (:func:`goal_direction`).
        k_col: [..., A, N] m/s^2 (any value where the neighbour slot is masked: its direction is 0).
        col_dirs: [..., A, N, 2] (:func:`collision_directions`).
        k_env: number or tensor broadcastable to [..., A], m^2/s^2 (``"disc"``) or px^2/s^2 (box rules).
        env_dir: [..., A, 2] per unit ``k_env`` (:func:`environment_direction`).
        px_per_m: pixels per metre, a number or a tensor broadcastable to [..., A, 1].

    Returns:
        float [..., A, 2] total force (acceleration), px/s^2.
    """
    return (k_goal.unsqueeze(-1) * goal_dir + px_per_m * (k_col.unsqueeze(-1) * col_dirs).sum(-2)
            + _per_agent(k_env, goal_dir) * env_dir)


def step(pos: Tensor, vel: Tensor, force: Tensor, dt: float,
         residual: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """One semi-implicit Euler step of eq. (bnsde) (reference ``forward_next_step``).

    Args:
        pos: float [..., A, 2] positions, px.
        vel: float [..., A, 2] velocities, px/s.
        force: float [..., A, 2] total force, px/s^2.
        dt: time step, s.
        residual: optional float [..., A, 2] epistemic residual ``eps``, px (0 if None).

    Returns:
        ``(p', v', p_bar)``, each [..., A, 2]: ``v' = v + F dt`` (px/s), ``p_bar = p + v' dt`` (px),
        ``p' = p_bar + residual`` (px).
    """
    v_next = vel + force * dt
    p_bar = pos + v_next * dt
    p_next = p_bar if residual is None else p_bar + residual
    return p_next, v_next, p_bar
