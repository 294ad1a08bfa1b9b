"""Typed, padded batches of scene windows.

Glossary used in every shape below: ``W`` windows, ``A`` agents per window (padded), ``T`` = 20 frames
of a window (``H`` = 8 observed + ``F`` = 12 future), ``O`` obstacle points, ``2`` = (x, y).
Positions are in *model units* (pixels of the scene image) unless the field says world units.
Time step ``dt`` = 0.4 s between consecutive frames.

A window holds every agent visible at the last observed frame (``t = H - 1``); those are the agents a
forecaster rolls out. Agents present in all ``T`` frames are *scored*. Agents that first appear after
``t = H - 1`` are unknown at test time and are not in the batch.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

H_OBS = 8      # observed positions (t_h = 7)
F_FUT = 12     # predicted positions
T_WIN = H_OBS + F_FUT
DT = 0.4       # seconds per step


@dataclass(frozen=True, eq=False)
class SceneInfo:
    """Static description of one source scene (file).

    Attributes:
        name: source file stem, e.g. ``biwi_eth`` or ``students001``.
        transform: world <-> model transform (:class:`~bnsp_pyro.data.transforms.Homography` or ``Scale``).
        unit: world unit (``"m"`` or ``"px"``).
        obstacles: float32 [O, 2] obstacle boundary points, model units (may be empty).
        walkable: uint8 [rows, cols] walkable mask in the model frame (1 = walkable), or None.
        image: path of a reference image in the model frame, or None.
        collision_radius: disc radius for the collision rate, world units (0.2 m / 7.5 px).
        px_per_m: model units (px) per metre, where the collision physics' radii (stated in metres) are
            converted (:mod:`bnsp_pyro.physics`); None = ``physics.DEFAULT_PX_PER_M``.
    """

    name: str
    transform: object
    unit: str = "m"
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    walkable: np.ndarray | None = None
    image: str | None = None
    collision_radius: float = 0.2
    px_per_m: float | None = None


@dataclass(frozen=True, eq=False)
class SceneWindows:
    """A padded batch of scene windows.

    Attributes:
        pos: float32 [W, A, T, 2] positions, model units (px); 0 where ``mask`` is False.
        world: float32 [W, A, T, 2] positions, world units, as read from the source file.
        mask: bool [W, A, T] agent annotated at that frame.
        scored: bool [W, A] agent present in all T frames (evaluated).
        rolled: bool [W, A] agent present at frame H-1 (rolled out); False marks padding.
        agent_id: int64 [W, A] id in the source file (-1 for padding).
        frames: int64 [W, T] frame ids of the window (source file numbering).
        scene_idx: int64 [W] index into ``scenes``.
        scenes: tuple of :class:`SceneInfo`.
    """

    pos: torch.Tensor
    world: torch.Tensor
    mask: torch.Tensor
    scored: torch.Tensor
    rolled: torch.Tensor
    agent_id: torch.Tensor
    frames: torch.Tensor
    scene_idx: torch.Tensor
    scenes: tuple

    # ---- sizes -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.pos.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.pos.shape[1])

    @property
    def num_scored(self) -> int:
        return int(self.scored.sum())

    @property
    def frame(self) -> torch.Tensor:
        """int64 [W] first frame id of each window."""
        return self.frames[:, 0]

    @property
    def device(self) -> torch.device:
        return self.pos.device

    # ---- views -------------------------------------------------------------------------------
    @property
    def obs(self) -> torch.Tensor:
        """float32 [W, A, H, 2] observed positions, model units."""
        return self.pos[:, :, :H_OBS]

    @property
    def fut(self) -> torch.Tensor:
        """float32 [W, A, F, 2] future positions, model units (valid where ``mask[..., H:]``)."""
        return self.pos[:, :, H_OBS:]

    def last_velocity(self) -> torch.Tensor:
        """float32 [W, A, 2] velocity at t = H-1 (model units / s); 0 if the agent was absent at H-2."""
        both = self.mask[:, :, H_OBS - 1] & self.mask[:, :, H_OBS - 2]
        v = (self.pos[:, :, H_OBS - 1] - self.pos[:, :, H_OBS - 2]) / DT
        return torch.where(both[..., None], v, torch.zeros_like(v))

    def scene_names(self) -> list[str]:
        """The scene name of every window, [W]."""
        names = [s.name for s in self.scenes]
        return [names[i] for i in self.scene_idx.tolist()]

    # ---- transforms --------------------------------------------------------------------------
    def index(self, idx) -> "SceneWindows":
        """Select windows (an index tensor, list or slice) and trim the agent padding."""
        if isinstance(idx, slice):
            idx = torch.arange(len(self))[idx]
        idx = torch.as_tensor(idx, dtype=torch.long, device=self.pos.device)
        rolled = self.rolled[idx]
        a = max(int(rolled.sum(1).max()) if idx.numel() else 1, 1)
        return SceneWindows(
            pos=self.pos[idx, :a], world=self.world[idx, :a], mask=self.mask[idx, :a],
            scored=self.scored[idx, :a], rolled=rolled[:, :a], agent_id=self.agent_id[idx, :a],
            frames=self.frames[idx], scene_idx=self.scene_idx[idx], scenes=self.scenes)

    def to(self, device) -> "SceneWindows":
        device = torch.device(device)
        return replace(self, **{k: getattr(self, k).to(device) for k in
                                ("pos", "world", "mask", "scored", "rolled", "agent_id", "frames", "scene_idx")})

    def obstacles(self, max_points: int | None = None):
        """Padded obstacle points per window.

        Returns:
            (points float32 [W, O, 2] model units, valid bool [W, O]).
        """
        per_scene = [torch.as_tensor(s.obstacles, dtype=torch.float32).reshape(-1, 2) for s in self.scenes]
        o = max([p.shape[0] for p in per_scene] + [1])
        pts = torch.zeros(len(per_scene), o, 2)
        valid = torch.zeros(len(per_scene), o, dtype=torch.bool)
        for i, p in enumerate(per_scene):  # loop over scenes (files), not agents
            pts[i, : p.shape[0]] = p
            valid[i, : p.shape[0]] = True
        idx = self.scene_idx.cpu()
        return pts[idx].to(self.device), valid[idx].to(self.device)

    @staticmethod
    def concat(parts: Sequence["SceneWindows"]) -> "SceneWindows":
        """Concatenate batches (their scenes are appended; agent padding grows to the widest)."""
        parts = [p for p in parts if len(p)]
        if not parts:
            raise ValueError("nothing to concatenate")
        a = max(p.num_agents for p in parts)

        def pad(x, fill):
            if x.shape[1] == a:
                return x
            shape = list(x.shape)
            shape[1] = a - x.shape[1]
            return torch.cat([x, torch.full(shape, fill, dtype=x.dtype, device=x.device)], 1)

        scenes, offsets = [], []
        for p in parts:
            offsets.append(len(scenes))
            scenes.extend(p.scenes)
        return SceneWindows(
            pos=torch.cat([pad(p.pos, 0) for p in parts]),
            world=torch.cat([pad(p.world, 0) for p in parts]),
            mask=torch.cat([pad(p.mask, False) for p in parts]),
            scored=torch.cat([pad(p.scored, False) for p in parts]),
            rolled=torch.cat([pad(p.rolled, False) for p in parts]),
            agent_id=torch.cat([pad(p.agent_id, -1) for p in parts]),
            frames=torch.cat([p.frames for p in parts]),
            scene_idx=torch.cat([p.scene_idx + off for p, off in zip(parts, offsets)]),
            scenes=tuple(scenes))

    def summary(self) -> str:
        return (f"{len(self)} windows, {self.num_scored} scored agents, "
                f"{int(self.rolled.sum())} rolled-out agents, {len(self.scenes)} scene file(s)")
