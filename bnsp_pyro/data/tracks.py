"""Reading and validating trajectory files.

A track file holds one annotation per line: ``frame agent_id x y`` (comma-, tab- or space-separated,
optionally with a header line naming the columns). x and y are world units (metres for ETH/UCY,
pixels for SDD). Everything a later stage relies on is checked here and reported as a one-line
:class:`~bnsp_pyro.errors.DataError` naming the file: missing or empty file, wrong column count,
non-numeric or non-finite values, non-integer frame/agent ids, duplicated (frame, agent) rows, frames
that go backwards, frame steps that are not multiples of the declared step, fewer than two agents.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bnsp_pyro.errors import DataError

_SPLIT = re.compile(r"[,\s]+")


@dataclass(frozen=True)
class Tracks:
    """All annotations of one source file, in file order (sorted by frame).

    Attributes:
        name: source file stem with any ``_train``/``_val`` suffix removed (e.g. ``biwi_eth``).
        path: the file it came from.
        frame: int64 [R] frame ids as written in the file.
        agent_id: int64 [R] agent ids as written in the file.
        xy: float64 [R, 2] world positions (metres or pixels, see ``unit``).
        frame_step: the frame-id increment of one time step (``dt`` = 0.4 s).
        unit: world unit name (``"m"`` or ``"px"``).
    """

    name: str
    path: str
    frame: np.ndarray
    agent_id: np.ndarray
    xy: np.ndarray
    frame_step: int
    unit: str = "m"

    @property
    def num_agents(self) -> int:
        return int(np.unique(self.agent_id).size)


def scene_name(path: str | os.PathLike) -> str:
    """``.../crowds_zara01_train.txt`` -> ``crowds_zara01``."""
    stem = Path(path).stem
    return re.sub(r"_(train|val|test)$", "", stem)


def parse_track_text(text: str, path: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse a track file's text into (float64 [R, 4] frame/agent/x/y, int64 [R] line numbers).

    Raises a one-line DataError for any malformed line."""
    lines = text.splitlines()
    rows, line_no = [], []
    for i, line in enumerate(lines, start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        rows.append(_SPLIT.split(s))
        line_no.append(i)
    if not rows:
        raise DataError(f"{path}: file is empty (expected lines of 'frame agent_id x y')")
    # A header line is allowed if it is the first non-empty line and is not numeric.
    first = rows[0]
    if not _is_number(first[0]):
        if not first[0].lower().startswith("frame"):
            raise DataError(f"{path}: line {line_no[0]}: non-numeric value {first[0]!r} "
                            "(expected 'frame agent_id x y')")
        names = [c.lower() for c in first]
        if len(names) != 4:
            raise DataError(f"{path}: header has {len(names)} columns, expected 4 (frame,agent_id,x,y)")
        order = _header_order(names, path)
        rows, line_no = rows[1:], line_no[1:]
        if not rows:
            raise DataError(f"{path}: file has a header but no data rows")
        rows = [[r[j] for j in order] if len(r) == 4 else r for r in rows]
    lengths = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero(lengths != 4)
    if bad.size:
        k = int(bad[0])
        raise DataError(f"{path}: line {line_no[k]}: expected 4 columns (frame agent_id x y), "
                        f"found {lengths[k]}")
    arr = np.array(rows, dtype=object)
    try:
        data = arr.astype(np.float64)
    except (ValueError, TypeError):
        for k, r in enumerate(rows):
            for v in r:
                if not _is_number(v):
                    raise DataError(f"{path}: line {line_no[k]}: non-numeric value {v!r}") from None
        raise DataError(f"{path}: could not parse numbers") from None
    finite = np.isfinite(data).all(axis=1)
    if not finite.all():
        k = int(np.flatnonzero(~finite)[0])
        raise DataError(f"{path}: line {line_no[k]}: NaN or infinite value")
    ints = data[:, :2]
    nonint = (ints != np.round(ints)).any(axis=1)
    if nonint.any():
        k = int(np.flatnonzero(nonint)[0])
        raise DataError(f"{path}: line {line_no[k]}: frame and agent id must be integers, "
                        f"found {rows[k][0]} {rows[k][1]}")
    data = data.copy()
    data_line = np.asarray(line_no)
    return data, data_line


def _header_order(names: list[str], path: str) -> list[int]:
    want = {"frame": ("frame", "frame_id"), "agent": ("agent_id", "ped_id", "trackid", "track_id", "id", "agent"),
            "x": ("x",), "y": ("y",)}
    order = []
    for key, aliases in want.items():
        idx = [i for i, n in enumerate(names) if n in aliases]
        if not idx:
            raise DataError(f"{path}: header {','.join(names)} lacks a '{aliases[0]}' column "
                            "(expected frame,agent_id,x,y)")
        order.append(idx[0])
    return order


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def validate_tracks(frame: np.ndarray, agent: np.ndarray, line: np.ndarray, path: str,
                    frame_step: int | None) -> int:
    """Check order, duplicates and frame steps; return the frame step (inferred if not given)."""
    back = np.flatnonzero(np.diff(frame) < 0)
    if back.size:
        k = int(back[0]) + 1
        raise DataError(f"{path}: line {line[k]}: frames are not sorted (frame {frame[k]} after "
                        f"{frame[k - 1]}); sort the file by frame")
    key = np.stack([frame, agent], axis=1)
    _, first, counts = np.unique(key, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        j = int(np.flatnonzero(counts > 1)[0])
        k = int(first[j])
        raise DataError(f"{path}: duplicated row for frame {frame[k]} agent {agent[k]} "
                        f"(first at line {line[k]})")
    uniq = np.unique(frame)
    if uniq.size > 1:
        diffs = np.diff(uniq)
        if frame_step is None:
            frame_step = int(np.gcd.reduce(diffs))
        else:
            off = np.flatnonzero(diffs % frame_step != 0)
            if off.size:
                k = int(off[0])
                raise DataError(f"{path}: frame step {diffs[k]} between frames {uniq[k]} and {uniq[k + 1]} "
                                f"is not a multiple of the declared step {frame_step}")
    elif frame_step is None:
        frame_step = 1
    if np.unique(agent).size < 2:
        raise DataError(f"{path}: only {np.unique(agent).size} agent in the file; a scene needs at least two")
    return int(frame_step)


def read_tracks(path: str | os.PathLike, frame_step: int | None = None, unit: str = "m",
                name: str | None = None) -> Tracks:
    """Read and validate one track file.

    Args:
        path: a text file of ``frame agent_id x y`` rows (CSV or whitespace, optional header).
        frame_step: frame-id increment per 0.4 s step; ``None`` infers it (gcd of frame differences).
        unit: world unit of x and y.
        name: scene name; defaults to the file stem without ``_train``/``_val``.

    Returns:
        :class:`Tracks`.

    Raises:
        DataError: one line naming the file and the problem.
    """
    path = str(path)
    if not os.path.exists(path):
        raise DataError(f"{path}: no such file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a directory, expected a track file")
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError:
        raise DataError(f"{path}: not a text file") from None
    data, line = parse_track_text(text, path)
    frame = data[:, 0].astype(np.int64)
    agent = data[:, 1].astype(np.int64)
    step = validate_tracks(frame, agent, line, path, frame_step)
    return Tracks(name=name or scene_name(path), path=path, frame=frame, agent_id=agent,
                  xy=data[:, 2:4].copy(), frame_step=step, unit=unit)


def tracks_from_arrays(name: str, frame, agent_id, xy, frame_step: int | None = None, unit: str = "m",
                       path: str = "<memory>") -> Tracks:
    """Build validated :class:`Tracks` from arrays (used by the synthetic generator and SDD loaders).

    Rows are sorted by (frame, agent) first; validation then checks duplicates and steps.
    """
    frame = np.asarray(frame, dtype=np.int64)
    agent_id = np.asarray(agent_id, dtype=np.int64)
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if not np.isfinite(xy).all():
        raise DataError(f"{path}: NaN or infinite position")
    order = np.lexsort((agent_id, frame))
    frame, agent_id, xy = frame[order], agent_id[order], xy[order]
    step = validate_tracks(frame, agent_id, np.arange(1, frame.size + 1), path, frame_step)
    return Tracks(name=name, path=path, frame=frame, agent_id=agent_id, xy=xy, frame_step=step, unit=unit)
