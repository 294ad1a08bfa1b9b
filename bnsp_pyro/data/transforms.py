"""World <-> model coordinate transforms.

The physics runs in *model units*, the pixels of the scene image, because the paper's
hyperparameters (``r_col`` = 100 px, the ``k_env`` prior, the 50 px obstacle box) are in pixels.
Metrics are reported in *world units* (metres for ETH/UCY, pixels for SDD).

* :class:`Homography`: ``H`` maps pixel -> world (the Y-net / EWAP convention). World -> pixel uses
  ``inv(H)`` and the projective divide. ETH and hotel's ``H`` returns (row, col), so for them the
  pixel x and y are swapped (``swap_xy=True``), as verified against Y-net's pixel test sets.
* :class:`Scale`: ``model = scale * (world - offset)`` for data with no homography.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from bnsp_pyro.errors import DataError


@dataclass(frozen=True)
class Homography:
    """Pixel -> world homography ``H`` (3x3); the model frame is the image's pixel frame."""

    H: tuple  # 3x3 nested tuple (hashable, frozen)
    swap_xy: bool = False
    source: str = ""

    @staticmethod
    def from_matrix(H, swap_xy: bool = False, source: str = "") -> "Homography":
        H = np.asarray(H, dtype=np.float64)
        where = source or "homography"
        if H.shape != (3, 3):
            raise DataError(f"{where}: homography must be 3x3, got shape {tuple(H.shape)}")
        if not np.isfinite(H).all():
            raise DataError(f"{where}: homography has NaN or infinite entries")
        cond = np.linalg.cond(H)
        if not np.isfinite(cond) or cond > 1e12:
            raise DataError(f"{where}: homography is singular (condition number {cond:.3g})")
        return Homography(tuple(map(tuple, H.tolist())), swap_xy, source)

    @staticmethod
    def from_file(path: str, swap_xy: bool = False) -> "Homography":
        try:
            H = np.loadtxt(path, dtype=np.float64, ndmin=2)
        except FileNotFoundError:
            raise DataError(f"{path}: no such file") from None
        except ValueError as err:
            raise DataError(f"{path}: homography is not a matrix of numbers ({err})") from None
        return Homography.from_matrix(H, swap_xy=swap_xy, source=path)

    @property
    def matrix(self) -> np.ndarray:
        return np.asarray(self.H, dtype=np.float64)

    def to_model(self, xy: np.ndarray) -> np.ndarray:
        """World [..., 2] -> pixels [..., 2] (x = column, y = row)."""
        xy = np.asarray(xy, dtype=np.float64)
        hom = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)  # [..., 3]
        p = hom @ np.linalg.inv(self.matrix).T
        p = p[..., :2] / p[..., 2:3]
        return p[..., ::-1].copy() if self.swap_xy else p

    def to_world(self, px: np.ndarray) -> np.ndarray:
        """Pixels [..., 2] -> world [..., 2]."""
        px = np.asarray(px, dtype=np.float64)
        if self.swap_xy:
            px = px[..., ::-1]
        hom = np.concatenate([px, np.ones_like(px[..., :1])], axis=-1)
        w = hom @ self.matrix.T
        return w[..., :2] / w[..., 2:3]

    def to_json(self) -> dict:
        return {"kind": "homography", "H": [list(r) for r in self.H], "swap_xy": self.swap_xy}

    def px_per_world_unit(self, px_point) -> float:
        """Local scale at a pixel: ``sqrt |det J|`` of world -> pixel there (px per metre for ETH/UCY).

        A perspective homography has no single scale (eth: 17-28 px/m across its image); the physics
        takes the scale at one point per scene, the image centre (see :func:`bnsp_pyro.data.eth_ucy.scene_info`).
        """
        w = self.to_world(np.asarray(px_point, dtype=np.float64))
        h = 1e-3
        jx = (self.to_model(w + np.array([h, 0.0])) - self.to_model(w)) / h
        jy = (self.to_model(w + np.array([0.0, h])) - self.to_model(w)) / h
        return float(np.sqrt(abs(jx[0] * jy[1] - jx[1] * jy[0])))


@dataclass(frozen=True)
class Scale:
    """``model = scale * (world - offset)``: a plain scale for data without a homography."""

    scale: float = 1.0
    offset: tuple = (0.0, 0.0)

    def to_model(self, xy):
        return (np.asarray(xy, dtype=np.float64) - np.asarray(self.offset)) * self.scale

    def to_world(self, px):
        return np.asarray(px, dtype=np.float64) / self.scale + np.asarray(self.offset)

    def to_json(self) -> dict:
        return {"kind": "scale", "scale": self.scale, "offset": list(self.offset)}


def transform_from_json(d: dict):
    if isinstance(d, str):
        d = json.loads(d)
    if d["kind"] == "homography":
        return Homography.from_matrix(d["H"], swap_xy=d["swap_xy"])
    return Scale(d["scale"], tuple(d["offset"]))


def pixels_per_world_unit(transform, at_world: np.ndarray) -> float:
    """Local scale (model units per world unit) near ``at_world`` [2], for converting radii."""
    at = np.asarray(at_world, dtype=np.float64)
    d = 0.5
    a = transform.to_model(at)
    b = transform.to_model(at + np.array([d, 0.0]))
    c = transform.to_model(at + np.array([0.0, d]))
    return float((np.linalg.norm(b - a) + np.linalg.norm(c - a)) / (2 * d))
