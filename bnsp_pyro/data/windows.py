"""Cutting track files into scene windows (the Social-GAN protocol).

Rule (DESIGN section 3): take the sorted unique frame ids of a file; every run of ``T`` = 20
consecutive unique frames (stride 1) is a candidate window; a pedestrian *counts* if it is annotated
in all 20 frames; a window is kept when more than one pedestrian counts (``min_scored`` = 2).
Each kept window holds every agent annotated at its last observed frame (index ``H - 1``).

All of it is vectorised with numpy over rows, agents and windows (no loop over pedestrians).
"""
from __future__ import annotations

import numpy as np
import torch

from bnsp_pyro.data.batch import H_OBS, T_WIN, SceneInfo, SceneWindows
from bnsp_pyro.data.tracks import Tracks


def make_windows(tracks: Tracks, info: SceneInfo, min_scored: int = 2, T: int = T_WIN,
                 H: int = H_OBS, contiguous: bool = False) -> SceneWindows:
    """Cut one file's tracks into padded windows.

    Args:
        tracks: validated tracks of one file (world units).
        info: the scene's transform, obstacles and maps.
        min_scored: keep windows where at least this many agents are present in all ``T`` frames.
        contiguous: keep only windows whose ``T`` frames follow each other at ``tracks.frame_step``
            (no frame missing from the file inside the window). The Social-GAN protocol (False) takes
            ``T`` consecutive *unique* frames, so a window across a gap in the file treats the gap as one
            0.4 s step; ETH/UCY keep that rule (its files have such gaps, and the test counts of DESIGN
            section 3 follow it), a user's own files do not (:mod:`bnsp_pyro.data.userdata`).

    Returns:
        :class:`SceneWindows` with ``W`` windows (possibly 0).
    """
    uniq, u = np.unique(tracks.frame, return_inverse=True)  # u: [R] unique-frame index of each row
    agents, ag = np.unique(tracks.agent_id, return_inverse=True)
    n_agents = agents.size
    R = u.size
    # Dense presence grid [n_frames, n_agents] -> row index (or -1); n_frames * n_agents is small
    # (univ: 444 x 415) so this stays cheap and makes every later lookup O(1).
    grid = np.full((uniq.size, n_agents), -1, dtype=np.int64)
    grid[u, ag] = np.arange(R)
    present = grid >= 0
    n_starts = uniq.size - T + 1
    if n_starts <= 0:
        return _empty(info, T)
    # full[s, a]: agent a present in all T frames starting at s (sliding-window sum over frames).
    csum = np.concatenate([np.zeros((1, n_agents), np.int64), np.cumsum(present, 0)])
    full = (csum[T:T + n_starts] - csum[:n_starts]) == T  # [n_starts, n_agents]
    ok_start = full.sum(1) >= min_scored
    if contiguous:  # the window's last frame is exactly T - 1 steps after its first
        ok_start &= (uniq[T - 1:] - uniq[:n_starts]) == (T - 1) * tracks.frame_step
    keep = np.flatnonzero(ok_start)  # [W] window starts
    W = keep.size
    if W == 0:
        return _empty(info, T)
    rolled_grid = present[keep + H - 1]  # [W, n_agents] visible at the last observed frame
    counts = rolled_grid.sum(1)
    A = int(counts.max())
    w_idx, a_idx = np.nonzero(rolled_grid)  # row-major: grouped by window, agent ids ascending
    slot = np.arange(w_idx.size) - np.repeat(np.cumsum(counts) - counts, counts)  # rank within window
    frame_idx = keep[:, None] + np.arange(T)  # [W, T]
    rows = grid[frame_idx[w_idx], a_idx[:, None]]  # [n, T] row index or -1
    ok = rows >= 0
    world = np.zeros((W, A, T, 2), np.float64)
    mask = np.zeros((W, A, T), bool)
    world[w_idx, slot] = np.where(ok[..., None], tracks.xy[np.maximum(rows, 0)], 0.0)
    mask[w_idx, slot] = ok
    model = np.where(mask[..., None], info.transform.to_model(world), 0.0)
    scored = np.zeros((W, A), bool)
    scored[w_idx, slot] = full[keep[w_idx], a_idx]
    rolled = np.zeros((W, A), bool)
    rolled[w_idx, slot] = True
    agent_id = np.full((W, A), -1, np.int64)
    agent_id[w_idx, slot] = agents[a_idx]
    return SceneWindows(
        pos=torch.as_tensor(model, dtype=torch.float32),
        world=torch.as_tensor(world, dtype=torch.float32),
        mask=torch.as_tensor(mask), scored=torch.as_tensor(scored), rolled=torch.as_tensor(rolled),
        agent_id=torch.as_tensor(agent_id), frames=torch.as_tensor(uniq[frame_idx]),
        scene_idx=torch.zeros(W, dtype=torch.long), scenes=(info,))


def _empty(info: SceneInfo, T: int) -> SceneWindows:
    z = torch.zeros
    return SceneWindows(pos=z(0, 1, T, 2), world=z(0, 1, T, 2), mask=z(0, 1, T, dtype=torch.bool),
                        scored=z(0, 1, dtype=torch.bool), rolled=z(0, 1, dtype=torch.bool),
                        agent_id=z(0, 1, dtype=torch.long), frames=z(0, T, dtype=torch.long),
                        scene_idx=z(0, dtype=torch.long), scenes=(info,))
