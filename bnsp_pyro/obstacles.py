"""Obstacle points from walkable masks, and a per-scene cell grid for fast, exact lookup.

The environment force (eq. f_env, :func:`bnsp_pyro.physics.environment_direction`) only involves
obstacle points within ``reach`` of an agent along both axes (:func:`bnsp_pyro.physics.env_reach_px`: the
disc of ``env_range_m`` metres all around, at each scene's px per metre, or the reference's box
``[p, p + sign(v) env_reach]`` ahead, ``k_scope = 50`` px). Testing every obstacle point of a scene for every
agent and step would cost ``O(W A O)`` per step; instead each scene is cut into square cells of side ``cell``
px and each cell lists the obstacle points within ``reach + margin`` of it along both axes. Any point that
acts on an agent in cell ``c`` satisfies ``|q_d - p_d| <= reach`` on both axes, so it is in ``c``'s list:
with ``K`` = the longest list (the default) the lookup returns a superset of the box and the force
equals the brute-force sum over all points exactly. Agents outside the grid are clamped to the nearest
edge cell; the grid extends ``reach + margin`` beyond the points, so such agents have no points in
their box and the superset property still holds.

Obstacle points (reference code): the force uses *every* obstacle pixel of the semantic map inside
the box (SDD labels 3, 4, 5; the mean of their pixel coordinates, see :mod:`bnsp_pyro.physics`). Here
an obstacle pixel is a non-walkable pixel of a walkable mask (uint8 [rows, cols], 1 = walkable; pixel
frame: x = column, y = row), subsampled on a regular grid of ``spacing`` px; the centroid of the points
in a box barely depends on ``spacing``. ``boundary_only=True`` keeps only non-walkable pixels with a
walkable 4-neighbour (fewer points, but shifts the centroid towards the obstacle's edge).
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import torch
from torch import Tensor

from bnsp_pyro.physics import (DEFAULT_PX_PER_M, PhysicsConfig, centroid_repulsion, env_reach_px,
                               environment_direction, in_obstacle_region)

OBSTACLE_SPACING_PX = 8     # px, block side for subsampling obstacle pixels (ours; the reference uses every pixel)
GRID_CELL_PX = 10.0         # px, side of a lookup cell (ours; K grows like (cell + 2 reach)^2 / spacing^2)
GRID_MARGIN_PX = 1.0        # px, slack around the reach for float rounding and the 1/2-px zero-axis line


def obstacle_points(walkable: np.ndarray, spacing: float = OBSTACLE_SPACING_PX,
                    boundary_only: bool = False) -> np.ndarray:
    """Obstacle points of a walkable mask, one per ``spacing`` x ``spacing`` block.

    The mask is cut into square blocks of ``spacing`` pixels; every block holding at least one
    obstacle pixel gives one point, the mean pixel coordinate of its obstacle pixels. Unlike a strided
    subsample, no obstacle thinner than ``spacing`` disappears, and the centroid of the points in a box
    stays close to the centroid of the pixels (the reference rule).

    Args:
        walkable: uint8/bool [rows, cols], 1 = walkable, in the model (pixel) frame.
        spacing: block side, px (rounded to an integer >= 1; 1 = every obstacle pixel).
        boundary_only: use only non-walkable pixels with a walkable 4-neighbour.

    Returns:
        float32 [O, 2] (x = column, y = row) pixel coordinates, ordered by block (row-major).
    """
    walk = np.asarray(walkable) != 0
    if walk.ndim != 2:
        raise ValueError(f"walkable mask must be 2-D [rows, cols], got shape {walk.shape}")
    obst = ~walk
    if boundary_only:
        pad = np.pad(walk, 1, constant_values=False)
        near_walk = pad[:-2, 1:-1] | pad[2:, 1:-1] | pad[1:-1, :-2] | pad[1:-1, 2:]
        obst &= near_walk
    s = max(int(round(spacing)), 1)
    rows, cols = np.nonzero(obst)
    if rows.size == 0:
        return np.zeros((0, 2), np.float32)
    bx = -(-walk.shape[1] // s)  # blocks per row
    block = (rows // s) * bx + cols // s
    uniq, inv, count = np.unique(block, return_inverse=True, return_counts=True)
    x = np.bincount(inv, weights=cols, minlength=uniq.size) / count
    y = np.bincount(inv, weights=rows, minlength=uniq.size) / count
    return np.stack([x, y], axis=1).astype(np.float32)


@dataclass(frozen=True, eq=False)
class ObstacleGrid:
    """Per-scene cell grids listing the obstacle points near each cell.

    Attributes:
        points: float32 [S, Gy, Gx, K, 2] candidate obstacle points of each cell, px (0 where masked).
        mask: bool [S, Gy, Gx, K] candidate in use.
        origin: float32 [S, 2] (x, y) px of the corner of cell (0, 0) of each scene.
        dims: int64 [S, 2] (Gy, Gx) cells actually used by each scene (the rest is padding).
        cell: cell side, px.
        exact: True if no cell list was truncated to ``K`` (lookup is then exact).
        px_per_m: float32 [S] model units per metre of each scene (the collision physics' scale), or
            None = ``physics.DEFAULT_PX_PER_M`` everywhere.
    """

    points: Tensor
    mask: Tensor
    origin: Tensor
    dims: Tensor
    cell: float
    exact: bool = True
    px_per_m: Tensor | None = None

    def scale(self, scene_idx: Tensor) -> Tensor:
        """float [W] px per metre of each window's scene."""
        if self.px_per_m is None:
            return torch.full(scene_idx.shape, DEFAULT_PX_PER_M, dtype=self.points.dtype, device=scene_idx.device)
        return self.px_per_m.to(scene_idx.device)[scene_idx]

    @property
    def K(self) -> int:
        return int(self.points.shape[-2])

    @cached_property
    def counts(self) -> Tensor:
        """int64 [S * Gy * Gx] real candidates of each cell (they come first in its ``K`` slots)."""
        return self.mask.sum(-1).reshape(-1)

    def to(self, device) -> "ObstacleGrid":
        device = torch.device(device)
        return replace(self, points=self.points.to(device), mask=self.mask.to(device),
                       origin=self.origin.to(device), dims=self.dims.to(device),
                       px_per_m=None if self.px_per_m is None else self.px_per_m.to(device))


def _scene_cells(pts: np.ndarray, cell: float, reach: float):
    """Cell memberships of one scene: (origin [2], (gy, gx), cell id [n], point index [n], dist [n])."""
    lo, hi = pts.min(0) - reach, pts.max(0) + reach
    origin = lo.astype(np.float64)
    g = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)  # (gx, gy)
    rel = (pts - origin) / cell  # [O, 2]
    # cell c (per axis) lists q iff origin + c*cell - reach <= q <= origin + (c+1)*cell + reach
    c_lo = np.clip(np.ceil(rel - reach / cell - 1).astype(np.int64), 0, g - 1)  # [O, 2]
    c_hi = np.clip(np.floor(rel + reach / cell).astype(np.int64), 0, g - 1)
    n = c_hi - c_lo + 1  # [O, 2]
    per_point = n[:, 0] * n[:, 1]
    p_idx = np.repeat(np.arange(pts.shape[0]), per_point)
    k = np.arange(p_idx.size) - np.repeat(np.cumsum(per_point) - per_point, per_point)  # rank within point
    cx = c_lo[p_idx, 0] + k % n[p_idx, 0]
    cy = c_lo[p_idx, 1] + k // n[p_idx, 0]
    centre = origin + (np.stack([cx, cy], 1) + 0.5) * cell
    dist = np.linalg.norm(pts[p_idx] - centre, axis=1)
    return origin, (int(g[1]), int(g[0])), cy * g[0] + cx, p_idx, dist


def build_obstacle_grid(points_per_scene: list, cfg: PhysicsConfig | None = None,
                        cell: float = GRID_CELL_PX, K: int | None = None,
                        margin: float = GRID_MARGIN_PX, px_per_m: list | None = None) -> ObstacleGrid:
    """Build the lookup grids of a list of scenes.

    Args:
        points_per_scene: per scene an array float [O_s, 2] of obstacle points, px (may be empty).
        cfg: physics config (its reach, :func:`bnsp_pyro.physics.env_reach_px`); default :class:`PhysicsConfig`.
        cell: cell side, px.
        K: candidates kept per cell (the nearest to the cell centre); None = the longest list (exact).
        margin: slack added to the reach, px.
        px_per_m: per scene its px per metre (the disc's reach, and the grid's ``px_per_m``); None =
            ``physics.DEFAULT_PX_PER_M`` for every scene.

    Returns:
        :class:`ObstacleGrid` on the CPU (move it with ``.to(device)``).
    """
    cfg = cfg or PhysicsConfig()
    ppm = [DEFAULT_PX_PER_M] * len(points_per_scene) if px_per_m is None else [float(x) for x in px_per_m]
    if len(ppm) != len(points_per_scene):
        raise ValueError(f"build_obstacle_grid: {len(ppm)} scales for {len(points_per_scene)} scenes")
    scenes = []
    for pts, s_ppm in zip(points_per_scene, ppm):  # loop over scenes (files), not agents or points
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        if pts.shape[0] == 0:
            scenes.append((np.zeros(2), (1, 1), None, None, None, pts))
            continue
        origin, shape, cid, p_idx, dist = _scene_cells(pts, cell, env_reach_px(cfg, s_ppm) + margin)
        order = np.lexsort((dist, cid))
        cid, p_idx = cid[order], p_idx[order]
        counts = np.bincount(cid, minlength=shape[0] * shape[1])
        rank = np.arange(cid.size) - np.repeat(np.cumsum(counts) - counts, counts)
        scenes.append((origin, shape, cid, p_idx, rank, pts))
    longest = max([int(r.max()) + 1 for *_, r, _ in scenes if r is not None and r.size] + [1])
    k = longest if K is None else max(int(K), 1)
    gy = max(s[1][0] for s in scenes)
    gx = max(s[1][1] for s in scenes)
    S = len(scenes)
    points = np.zeros((S, gy, gx, k, 2), np.float32)
    mask = np.zeros((S, gy, gx, k), bool)
    origin = np.zeros((S, 2), np.float32)
    dims = np.ones((S, 2), np.int64)
    for s, (org, shape, cid, p_idx, rank, pts) in enumerate(scenes):
        origin[s], dims[s] = org, shape
        if cid is None:
            continue
        keep = rank < k
        cy, cx = np.divmod(cid[keep], shape[1])
        points[s, cy, cx, rank[keep]] = pts[p_idx[keep]]
        mask[s, cy, cx, rank[keep]] = True
    return ObstacleGrid(points=torch.from_numpy(points), mask=torch.from_numpy(mask),
                        origin=torch.from_numpy(origin), dims=torch.from_numpy(dims), cell=float(cell),
                        exact=k >= longest, px_per_m=None if px_per_m is None else torch.tensor(ppm, dtype=torch.float32))


def grid_for_scenes(scenes, cfg: PhysicsConfig | None = None, **kwargs) -> ObstacleGrid:
    """:func:`build_obstacle_grid` of ``SceneInfo.obstacles`` of each scene (index = ``scene_idx``), with
    each scene's ``px_per_m`` (``physics.DEFAULT_PX_PER_M`` where it states none)."""
    ppm = [DEFAULT_PX_PER_M if s.px_per_m is None else float(s.px_per_m) for s in scenes]
    return build_obstacle_grid([s.obstacles for s in scenes], cfg, px_per_m=ppm, **kwargs)


def _cell_ids(grid: ObstacleGrid, scene_idx: Tensor, pos: Tensor) -> Tensor:
    """Flat cell id [..., W, A] of each position (out-of-grid positions: the nearest edge cell)."""
    org = grid.origin[scene_idx].unsqueeze(-2)  # [W, 1, 2]
    last = (grid.dims[scene_idx].flip(-1) - 1).unsqueeze(-2)  # [W, 1, 2] (gx-1, gy-1)
    c = torch.floor((pos.detach() - org) / grid.cell).to(torch.long)  # [..., W, A, 2]
    c = torch.minimum(torch.maximum(c, torch.zeros_like(c)), last)
    S, gy, gx, k = grid.mask.shape
    return (scene_idx.unsqueeze(-1) * gy + c[..., 1]) * gx + c[..., 0]


def environment_direction_at(grid: ObstacleGrid, scene_idx: Tensor, pos: Tensor, vel: Tensor,
                             cfg: PhysicsConfig, valid: Tensor | None = None) -> Tensor:
    """``environment_direction(pos, vel, *lookup(grid, scene_idx, pos), cfg, px_per_m)``, computed on each
    agent's real candidate points only, at the px per metre of each window's scene (``grid.scale``).

    A cell lists up to ``K`` candidates (225 on zara1) but an agent has ~11 real ones on average; the
    dense form spends ~20x its work on padding. Here the (agent, candidate) pairs are enumerated, tested
    against the region that acts (:func:`bnsp_pyro.physics.in_obstacle_region`) and summed into per-agent
    centroids (``index_add``). Same result (the
    centroid is outside autograd in both: the obstacle points are data). Falls back to the dense form
    for ``env_reduce="sum"`` and on the shape-only meta device.

    Args:
        pos, vel: float [..., W, A, 2] px, px/s; scene_idx: long [W].
        valid: optional bool [..., W, A] (broadcast): the real agents. Padding agents then get 0 and cost
            nothing. They sit at the origin, an edge cell that on zara1 lists ~29 candidate points: in a
            training batch of 16 windows, 14,896 of the 16,391 (agent, candidate) pairs were padding's.

    Returns:
        float [..., W, A, 2] per unit ``k_env`` (``F_env = k_env * out``, :func:`bnsp_pyro.physics.environment_direction`).
    """
    ppm = grid.scale(scene_idx).to(pos.dtype).unsqueeze(-1)  # [W, 1]
    if cfg.env_reduce == "sum" or pos.device.type == "meta":
        pts, m = lookup(grid, scene_idx, pos)
        if valid is not None:
            m = m & valid[..., None]
        return environment_direction(pos, vel, pts, m, cfg, ppm)
    shape = pos.shape
    with torch.no_grad():
        flat = _cell_ids(grid, scene_idx, pos).expand(shape[:-1]).reshape(-1)  # [R]
        n = grid.counts[flat]  # [R]
        if valid is not None:
            n = n * valid.expand(shape[:-1]).reshape(-1)
        row = torch.repeat_interleave(torch.arange(flat.numel(), device=pos.device), n)  # [P]
        start = torch.cumsum(n, 0) - n
        k = torch.arange(row.numel(), device=pos.device) - start[row]
        q = grid.points.reshape(-1, grid.K, 2)[flat[row], k]  # [P, 2]
        p_r, v_r = pos.detach().reshape(-1, 2)[row], vel.detach().expand(shape).reshape(-1, 2)[row]
        ppm_r = ppm.expand(shape[:-1]).reshape(-1)[row]  # [P]
        inside = in_obstacle_region(p_r, v_r, q.unsqueeze(-2), torch.ones_like(row, dtype=torch.bool).unsqueeze(-1),
                                    cfg, ppm_r)[:, 0]
        w = inside.to(pos.dtype)
        R = flat.numel()
        sums = torch.zeros(R, 2, dtype=pos.dtype, device=pos.device).index_add_(0, row, q * w[:, None])
        count = torch.zeros(R, dtype=pos.dtype, device=pos.device).index_add_(0, row, w)
        centroid = (sums / count.clamp_min(1)[:, None]).reshape(shape)
        count = count.reshape(*shape[:-1], 1)
    return centroid_repulsion(pos, vel, centroid, count > 0, cfg, ppm)


def lookup(grid: ObstacleGrid, scene_idx: Tensor, pos: Tensor) -> tuple[Tensor, Tensor]:
    """Candidate obstacle points of each agent's cell.

    Args:
        grid: :class:`ObstacleGrid` on the same device as ``pos``.
        scene_idx: long [W] scene of each window.
        pos: float [..., W, A, 2] positions, px.

    Returns:
        ``(pts float32 [..., W, A, K, 2] px, mask bool [..., W, A, K])``; out-of-grid positions use the
        nearest edge cell; scenes without obstacles give an all-False mask.
    """
    with torch.no_grad():
        org = grid.origin[scene_idx].unsqueeze(-2)  # [W, 1, 2]
        last = (grid.dims[scene_idx].flip(-1) - 1).unsqueeze(-2)  # [W, 1, 2] (gx-1, gy-1)
        c = torch.floor((pos.detach() - org) / grid.cell).to(torch.long)  # [..., W, A, 2]
        c = torch.minimum(torch.maximum(c, torch.zeros_like(c)), last)
        S, gy, gx, k = grid.mask.shape
        flat = (scene_idx.unsqueeze(-1) * gy + c[..., 1]) * gx + c[..., 0]  # [..., W, A] cell id
        pts = grid.points.reshape(S * gy * gx, k, 2)[flat]  # [..., W, A, K, 2]
        return pts, grid.mask.reshape(S * gy * gx, k)[flat]
