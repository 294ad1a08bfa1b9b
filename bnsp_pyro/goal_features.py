"""What the goal sampler reads about an agent, as plain tensor code: its heading frame, its nearest neighbours, and
the scale augmentation of its offsets.

The goal CVAE (:mod:`models.goal_sampler`) works in each agent's own frame: origin at its last observed position,
x along its heading, lengths divided by a fixed scale. That makes it translation and rotation equivariant. Its
neighbour code reads the last two observed positions of the agents nearest to it at the last observed frame. The
goal reduction (:mod:`bnsp_pyro.goal_reduction`) uses the same frame and neighbours to order and decollide the K
goals, so both live here, below the model.
"""
from __future__ import annotations

import torch
from torch import Tensor

NBR_CHUNK_WINDOWS = 256  # windows per neighbour-search block (bounds the [W, A, A] distance block)


def draw(fn, *args, generator: torch.Generator | None, device) -> Tensor:
    """``fn(*args)`` (``torch.randn`` etc.) drawn on the generator's own device, then moved to ``device``.

    A seeded CPU generator then gives the same numbers whatever device the computation runs on: CUDA refuses a CPU
    generator in ``torch.randn(..., device="cuda")``.
    """
    gdev = generator.device if generator is not None else torch.device(device)
    return fn(*args, generator=generator, device=gdev).to(device)


def nearest_agents(last: Tensor, present: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Indices of the ``m`` agents of the same window nearest to each agent (vectorised over windows and agents;
    chunked by :data:`NBR_CHUNK_WINDOWS` windows).

    Args:
        last: float [W, A, 2] positions.
        present: bool [W, A] agents that can be neighbours.
        m: neighbour slots M.

    Returns:
        (idx int64 [W, A, M] agent index within the window, nearest first (0 in unused slots),
        mask bool [W, A, M]: slot holds a present agent other than the agent itself).
    """
    W, A = present.shape
    if W > NBR_CHUNK_WINDOWS:
        parts = [nearest_agents(last[i:i + NBR_CHUNK_WINDOWS], present[i:i + NBR_CHUNK_WINDOWS], m)
                 for i in range(0, W, NBR_CHUNK_WINDOWS)]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    idx = torch.zeros(W, A, m, dtype=torch.long, device=last.device)
    mask = torch.zeros(W, A, m, dtype=torch.bool, device=last.device)
    k = min(m, max(A - 1, 0))
    if k == 0:
        return idx, mask
    d = (last[:, None, :, :] - last[:, :, None, :]).norm(dim=-1)  # [W, A(i), A(j)]
    ok = present[:, None, :] & present[:, :, None] & ~torch.eye(A, dtype=torch.bool, device=last.device)
    dist_k, near = d.masked_fill(~ok, float("inf")).topk(k, dim=-1, largest=False)  # [W, A, k]
    used = torch.isfinite(dist_k)
    idx[:, :, :k] = torch.where(used, near, 0)
    mask[:, :, :k] = used
    return idx, mask


def neighbour_offsets(hist: Tensor, present: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """The ``m`` agents of the same window nearest to each agent at the last observed frame, as offsets from the
    agent's own last observed position (vectorised over windows and agents).

    Args:
        hist: float32 [W, A, H, 2] px, complete (gaps filled) for ``present`` agents.
        present: bool [W, A] agents that can be neighbours (observed at the last frame).
        m: neighbour slots M.

    Returns:
        (off float32 [W, A, M, 2, 2] px: neighbour j's positions at frames H-2 and H-1 minus agent i's position at
        H-1 (0 in unused slots), mask bool [W, A, M]: slot holds a present agent other than i).
    """
    W, A = present.shape
    last = hist[:, :, -1]  # [W, A, 2]
    idx, mask = nearest_agents(last, present, m)  # [W, A, M]
    two = hist[:, :, -2:]  # [W, A, 2, 2]
    w = torch.arange(W, device=hist.device)[:, None, None]
    nb = two[w, idx]  # [W, A, M, 2, 2]
    off = torch.where(mask[..., None, None], nb - last[:, :, None, None, :], hist.new_zeros(()))
    return off, mask


def heading_frame(hist: Tensor, min_step: float, rotate: bool = True) -> tuple[Tensor, Tensor]:
    """Origin and rotation of an agent's own frame.

    The heading is the last observed step, or, for an agent that moved less than ``min_step`` in it, the whole
    history's displacement; an agent that did not move at all keeps the identity.

    Args:
        hist: [..., H, 2] px.
        min_step: px; a last step shorter than this uses the whole history's displacement.
        rotate: False returns the identity rotation.

    Returns:
        (origin [..., 2] = p^{H-1}, R [..., 2, 2] with ``R @ heading`` along +x; ``x_local = R (x - o)``).
    """
    origin = hist[..., -1, :]
    if not rotate:
        eye = torch.eye(2, dtype=hist.dtype, device=hist.device)
        return origin, eye.expand(*origin.shape[:-1], 2, 2)
    last = hist[..., -1, :] - hist[..., -2, :]
    whole = hist[..., -1, :] - hist[..., 0, :]
    d = torch.where((last.norm(dim=-1, keepdim=True) >= min_step), last, whole)  # [..., 2]
    n = d.norm(dim=-1, keepdim=True)
    still = n < 1e-6
    u = torch.where(still, torch.tensor([1.0, 0.0], dtype=hist.dtype, device=hist.device), d / n.clamp(min=1e-6))
    c, s = u[..., 0], u[..., 1]
    R = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # [..., 2, 2] rows: u, u_perp
    return origin, R


def to_local(x: Tensor, origin: Tensor, R: Tensor, L: float) -> Tensor:
    """x [..., P, 2] px -> R (x - o) / L (origin [..., 2], R [..., 2, 2])."""
    return torch.einsum("...ij,...pj->...pi", R, x - origin.unsqueeze(-2)) / L


def to_px(y: Tensor, origin: Tensor, R: Tensor, L: float) -> Tensor:
    """y [..., 2] normalised -> o + L R^T y px (origin, R broadcast against y's leading dims)."""
    return origin + L * torch.einsum("...ji,...j->...i", R, y)


def scale_about_last(hist: Tensor, goal: Tensor, nbr: Tensor | None, s: Tensor) -> tuple:
    """Every offset from each agent's last observed position times that agent's ``s`` (its history, its endpoint
    and its neighbours' offsets), the last observed position itself unchanged: the same walk at another speed, or
    in an image with another number of pixels per metre (``GoalSamplerConfig.scale_augment``).

    Args:
        hist: [..., H, 2] px; goal: [..., 2] px; nbr: [..., M, 2, 2] px offsets from the last observed position, or
            None; s: [...] positive factors.

    Returns:
        (hist, goal, nbr) scaled (nbr None when given None).
    """
    o = hist[..., -1:, :]
    hist = o + s[..., None, None] * (hist - o)
    goal = o[..., 0, :] + s[..., None] * (goal - o[..., 0, :])
    return hist, goal, None if nbr is None else nbr * s[..., None, None, None]
