"""A user's own tracks: one file, or a folder with ``train/ val/ test/`` subfolders of files.

Files hold ``frame,agent_id,x,y`` rows (CSV or whitespace, optional header), any frame step (inferred
as the gcd of frame differences unless declared). Optional sidecars next to a file (or in the folder):

* ``<stem>_H.txt`` or ``H.txt``: a 3x3 pixel -> world homography (world -> model uses its inverse);
* ``<stem>_map.png`` or ``map.png``: a walkable map in that pixel frame (non-zero = walkable);
* ``scene.json``: ``{"frame_step": 10, "unit": "m", "px_per_unit": 40, "swap_xy": false}``, and for
  pixel data (``"unit": "px"``) ``"px_per_m"``: the camera's pixels per metre.

Without a homography the model frame is ``px_per_unit * world`` (default 40 px per metre, close to the
ETH/UCY cameras, so the paper's pixel hyperparameters keep their meaning; 1 for pixel data).
The collision physics is stated in metres and needs the frame's pixels per metre: ``px_per_unit`` for
metre data, the homography's local scale (at the map's centre, else at the world origin) with one, and
``px_per_m`` from ``scene.json`` for pixel data (40 if it is not given: say it if your camera differs).
A single file is split by time: the first 70% of its frames train, the next 10% validate, the last
20% test. A window never spans a gap in the file's frames (a frame id missing between two present
ones, at the file's frame step): the steps inside a window are 0.4 s each, so windows across a gap
are left out (``make_windows(contiguous=True)``; ETH/UCY keep the Social-GAN rule instead).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from bnsp_pyro.data.batch import SceneInfo, SceneWindows
from bnsp_pyro.data.tracks import Tracks, read_tracks
from bnsp_pyro.data.transforms import Homography, Scale
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.errors import DataError

SPLIT_FRACTIONS = {"train": (0.0, 0.7), "val": (0.7, 0.8), "test": (0.8, 1.0)}
DEFAULT_PX_PER_M = 40.0
TRACK_SUFFIXES = (".txt", ".csv", ".tsv", ".dat")


def _options(folder: Path) -> dict:
    f = folder / "scene.json"
    if not f.exists():
        return {}
    try:
        opts = json.loads(f.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{f}: not valid JSON ({err.msg} at line {err.lineno})") from None
    known = {"frame_step", "unit", "px_per_unit", "px_per_m", "swap_xy"}
    extra = set(opts) - known
    if extra:
        raise DataError(f"{f}: unknown keys {sorted(extra)} (known: {sorted(known)})")
    return opts


def _sidecar(path: Path, suffix: str, plain: str) -> Path | None:
    for cand in (path.with_name(path.stem + suffix), path.parent / plain, path.parent.parent / plain):
        if cand.exists():
            return cand
    return None


def user_scene_info(path: Path, opts: dict) -> SceneInfo:
    from bnsp_pyro.data.eth_ucy import read_walkable

    unit = opts.get("unit", "m")
    h = _sidecar(path, "_H.txt", "H.txt")
    m = _sidecar(path, "_map.png", "map.png")
    if h is not None:
        transform = Homography.from_file(str(h), swap_xy=bool(opts.get("swap_xy", False)))
    else:
        transform = Scale(float(opts.get("px_per_unit", DEFAULT_PX_PER_M if unit == "m" else 1.0)))
    walkable = read_walkable(m) if m is not None else None
    obstacles = np.zeros((0, 2), np.float32)
    if walkable is not None:
        from bnsp_pyro.obstacles import obstacle_points

        obstacles = obstacle_points(walkable)
    radius = 0.2 if unit == "m" else 7.5
    where = path.parent / "scene.json"
    if unit == "m":
        if "px_per_m" in opts:
            raise DataError(f"{where}: px_per_m is for pixel data; metre data take it from px_per_unit or the homography")
        if isinstance(transform, Homography):
            at = ((walkable.shape[1] / 2, walkable.shape[0] / 2) if walkable is not None
                  else transform.to_model(np.zeros(2)))
            ppm = transform.px_per_world_unit(at)
        else:
            ppm = transform.scale
    else:
        ppm = opts.get("px_per_m", DEFAULT_PX_PER_M)
        if not isinstance(ppm, (int, float)) or not np.isfinite(ppm) or ppm <= 0:
            raise DataError(f"{where}: px_per_m must be a positive number, got {ppm!r}")
    return SceneInfo(name=path.stem, transform=transform, unit=unit, obstacles=obstacles, walkable=walkable,
                     image=None, collision_radius=radius, px_per_m=float(ppm))


def _time_slice(tracks: Tracks, split: str) -> Tracks:
    lo, hi = SPLIT_FRACTIONS[split]
    uniq = np.unique(tracks.frame)
    a, b = int(round(lo * uniq.size)), int(round(hi * uniq.size))
    keep = (tracks.frame >= uniq[min(a, uniq.size - 1)]) & (tracks.frame <= uniq[max(b - 1, 0)])
    return Tracks(tracks.name, tracks.path, tracks.frame[keep], tracks.agent_id[keep], tracks.xy[keep],
                  tracks.frame_step, tracks.unit)


def _windows(files: list[Path], opts: dict, split: str | None) -> SceneWindows:
    parts, gaps = [], []
    for f in files:
        tracks = read_tracks(f, frame_step=opts.get("frame_step"), unit=opts.get("unit", "m"))
        if split is not None:
            tracks = _time_slice(tracks, split)
        parts.append(make_windows(tracks, user_scene_info(f, opts), contiguous=True))
        n_gaps = int((np.diff(np.unique(tracks.frame)) != tracks.frame_step).sum())
        if n_gaps:
            gaps.append(f"{n_gaps} gap(s) in the frame ids of {f.name} at its frame step {tracks.frame_step}")
    out = SceneWindows.concat(parts) if any(len(p) for p in parts) else parts[0]
    if len(out) == 0:
        where = ", ".join(str(f) for f in files)
        raise DataError(f"{where}: no 20-frame window with at least two agents present throughout"
                        + (f" in the {split} part" if split else "")
                        + (f" (windows do not span gaps: {'; '.join(gaps)})" if gaps else ""))
    return out


def load_user(path: str, split: str) -> SceneWindows:
    """Windows of a user's file (split by time) or folder (``train/ val/ test/``)."""
    p = Path(path)
    if not p.exists():
        raise DataError(f"{path}: no such file or folder (expected a track file, a folder with train/ val/ test/, "
                        "or one of: synthetic, eth_ucy:<scene>, sdd)")
    if p.is_file():
        return _windows([p], _options(p.parent), split)
    sub = p / split
    if not sub.is_dir():
        raise DataError(f"{p}: folder has no {split}/ subfolder (expected train/ val/ test/)")
    files = sorted(f for f in sub.iterdir() if f.suffix in TRACK_SUFFIXES and not f.name.endswith("_H.txt")
                   and f.name != "H.txt")
    if not files:
        raise DataError(f"{sub}: no track files ({', '.join(TRACK_SUFFIXES)})")
    opts = _options(p)
    opts.update(_options(sub))
    return _windows(files, opts, None)
