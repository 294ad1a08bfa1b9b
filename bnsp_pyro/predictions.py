"""``predictions.npz``: sampled futures of every scored agent, in world units (DESIGN section 6).

The file is read by outside checkers, so its layout is exact (``N`` scored agents, ``K`` samples):

===========  ========================  ==============================================================
key          shape / type              meaning
===========  ========================  ==============================================================
``pred``     float32 [N, K, 12, 2]     sampled futures, world units
``obs``      float32 [N, 8, 2]         observed history, world units
``gt``       float32 [N, 12, 2]        true future, world units
``scene``    str [N]                   source file stem, e.g. ``biwi_eth``, ``students001``
``frame``    int64 [N]                 the window's first frame id, as written in the source file
``agent_id`` int64 [N]                 the agent's id in the source file
``meta``     str (JSON)                units, K, goals, neighbours, selection, run id, ...
===========  ========================  ==============================================================

Strings are stored as numpy unicode arrays (``<U``), so the file loads with ``allow_pickle=False``.
Rows sharing ``(scene, frame)`` come from one window; that is how the evaluator rebuilds neighbours.
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data.batch import F_FUT, H_OBS, SceneWindows
from bnsp_pyro.errors import DataError

KEYS = ("pred", "obs", "gt", "scene", "frame", "agent_id", "meta")
# meta vocabularies (DESIGN sections 4, 6); "none" is for baselines that use no goals or neighbours
GOALS = ("model", "ynet", "oracle", "none")
NEIGHBOURS = ("predicted", "ground-truth", "none")
SELECTIONS = ("best-of-k", "per-step-oracle")
REQUIRED_META = ("units", "K", "goals", "neighbours", "selection", "run_id")


@dataclass(frozen=True, eq=False)
class Predictions:
    """The contents of one ``predictions.npz`` (numpy arrays, world units).

    Attributes:
        pred: float32 [N, K, 12, 2]. obs: float32 [N, 8, 2]. gt: float32 [N, 12, 2].
        scene: str [N]. frame: int64 [N]. agent_id: int64 [N].
        meta: the decoded JSON meta dict. path: the file it was read from.
    """

    pred: np.ndarray
    obs: np.ndarray
    gt: np.ndarray
    scene: np.ndarray
    frame: np.ndarray
    agent_id: np.ndarray
    meta: dict
    path: str = ""

    def __len__(self) -> int:
        return int(self.pred.shape[0])

    @property
    def num_samples(self) -> int:
        return int(self.pred.shape[1])

    def is_oracle(self) -> bool:
        """True when the numbers use the future (oracle goals, per-step oracle selection, ground-truth neighbours)."""
        return is_oracle(self.meta)


def is_oracle(meta: dict) -> bool:
    """Whether ``meta`` describes an oracle result: true goals, ultra-sampling's per-step selection, or
    ground-truth neighbour futures."""
    return (meta.get("goals") == "oracle" or "oracle" in str(meta.get("selection", ""))
            or meta.get("neighbours") == "ground-truth")


def _np(x, dtype) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def _check(arrays: dict, where: str, err=ValueError) -> None:
    """Shape/dtype/finiteness contract shared by save (ValueError: caller's bug) and load (DataError)."""
    pred = arrays["pred"]
    if pred.ndim != 4 or pred.shape[2:] != (F_FUT, 2) or pred.shape[1] < 1:
        raise err(f"{where}: 'pred' has shape {pred.shape}, expected [N, K, {F_FUT}, 2]")
    n = pred.shape[0]
    want = {"obs": (n, H_OBS, 2), "gt": (n, F_FUT, 2), "scene": (n,), "frame": (n,), "agent_id": (n,)}
    for key, shape in want.items():
        if arrays[key].shape != shape:
            raise err(f"{where}: '{key}' has shape {arrays[key].shape}, expected {shape} (N = {n} from 'pred')")
    kinds = {"pred": np.float32, "obs": np.float32, "gt": np.float32, "frame": np.int64, "agent_id": np.int64}
    for key, dt in kinds.items():
        if arrays[key].dtype != dt:
            raise err(f"{where}: '{key}' has dtype {arrays[key].dtype}, expected {np.dtype(dt).name}")
    for key in ("scene", "meta"):
        if arrays[key].dtype.kind != "U":
            raise err(f"{where}: '{key}' has dtype {arrays[key].dtype}, expected a unicode string array")
    if arrays["meta"].shape != ():
        raise err(f"{where}: 'meta' has shape {arrays['meta'].shape}, expected a single JSON string")
    for key in ("pred", "obs", "gt"):
        if not np.isfinite(arrays[key]).all():
            raise err(f"{where}: '{key}' holds NaN or infinite values")


def save_predictions(path, pred, obs, gt, scene, frame, agent_id, meta: dict) -> Path:
    """Write ``predictions.npz`` atomically (temporary file in the same folder, then ``os.replace``).

    Args:
        path: destination file (``.npz``); parent folders are created.
        pred: [N, K, 12, 2] sampled futures, world units (tensor or array; stored float32).
        obs: [N, 8, 2] observed history, world units.
        gt: [N, 12, 2] true future, world units.
        scene: [N] source file stems.
        frame: [N] first frame id of each row's window (source file numbering).
        agent_id: [N] agent ids in the source file.
        meta: JSON-serialisable dict. Must hold ``units`` (``"m"``/``"px"``), ``goals`` (one of
            :data:`GOALS`), ``neighbours`` (:data:`NEIGHBOURS`), ``selection`` (:data:`SELECTIONS`) and
            ``run_id``; ``K`` is filled in from ``pred`` (and must agree if given).

    Returns:
        The path written.

    Raises:
        ValueError: arrays or meta break the contract (a bug in the caller, not user input).
    """
    path = Path(path)
    arrays = {
        "pred": _np(pred, np.float32), "obs": _np(obs, np.float32), "gt": _np(gt, np.float32),
        "scene": np.asarray([str(s) for s in np.asarray(scene, dtype=object).reshape(-1)], dtype=np.str_),
        "frame": _np(frame, np.int64), "agent_id": _np(agent_id, np.int64),
    }
    meta = dict(meta)
    k = int(arrays["pred"].shape[1]) if arrays["pred"].ndim == 4 else None
    if meta.setdefault("K", k) != k:
        raise ValueError(f"{path}: meta K = {meta['K']} but pred holds {k} samples")
    missing = [m for m in REQUIRED_META if m not in meta]
    if missing:
        raise ValueError(f"{path}: meta lacks {missing} (required: {list(REQUIRED_META)})")
    for key, allowed in (("goals", GOALS), ("neighbours", NEIGHBOURS), ("selection", SELECTIONS)):
        if meta[key] not in allowed:
            raise ValueError(f"{path}: meta {key} = {meta[key]!r}, expected one of {allowed}")
    if arrays["scene"].size == 0:  # np.asarray([], str_) is <U1; keep the kind 'U' anyway
        arrays["scene"] = np.zeros(0, dtype="<U1")
    arrays["meta"] = np.asarray(json.dumps(meta, sort_keys=True), dtype=np.str_)
    _check(arrays, str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **{key: arrays[key] for key in KEYS})
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_predictions(path) -> Predictions:
    """Read and validate a ``predictions.npz``.

    Raises:
        DataError: one line naming the file: missing, not an npz, missing or unexpected keys, wrong
            shapes or dtypes, non-finite positions, meta that is not a JSON object or whose ``K``
            disagrees with ``pred``.
    """
    path = str(path)
    if not os.path.exists(path):
        raise DataError(f"{path}: no such file")
    if os.path.isdir(path):
        raise DataError(f"{path}: is a directory, expected a predictions.npz file")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise DataError(f"{path}: a single .npy array, expected an .npz archive with keys {list(KEYS)}")
        with z:
            keys = set(z.files)
            missing = [k for k in KEYS if k not in keys]
            if missing:
                raise DataError(f"{path}: missing keys {missing} (expected exactly {list(KEYS)})")
            extra = sorted(keys - set(KEYS))
            if extra:
                raise DataError(f"{path}: unexpected keys {extra} (expected exactly {list(KEYS)})")
            arrays = {k: z[k] for k in KEYS}
    except DataError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise DataError(f"{path}: not a readable .npz archive ({err})") from None
    except ValueError as err:  # pickled data (object arrays, or not numpy at all): we never write it
        raise DataError(f"{path}: not a predictions .npz ({str(err).splitlines()[0]})") from None
    _check(arrays, path, err=DataError)
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: 'meta' is not valid JSON ({err.msg})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: 'meta' is JSON but not an object")
    if "K" in meta and meta["K"] != arrays["pred"].shape[1]:
        raise DataError(f"{path}: meta K = {meta['K']} but 'pred' holds {arrays['pred'].shape[1]} samples")
    return Predictions(arrays["pred"], arrays["obs"], arrays["gt"], arrays["scene"], arrays["frame"],
                       arrays["agent_id"], meta, path)


def _as_wak(windows: SceneWindows, pred: torch.Tensor, layout: str | None) -> torch.Tensor:
    """Bring ``pred`` to [W, A, K, F, 2] from [W, A, K, F, 2], [K, W, A, F, 2] or [W, A, F, 2]."""
    W, A = len(windows), windows.num_agents
    if pred.dim() == 4:
        pred = pred.unsqueeze(2)  # [W, A, 1, F, 2]
        layout = "WAK"
    if pred.dim() != 5 or pred.shape[-2:] != (F_FUT, 2):
        raise ValueError(f"pred_world has shape {tuple(pred.shape)}, expected [W, A, K, {F_FUT}, 2] or "
                         f"[K, W, A, {F_FUT}, 2] with W = {W}, A = {A}")
    wak = tuple(pred.shape[:2]) == (W, A)
    kwa = tuple(pred.shape[1:3]) == (W, A)
    if layout is None:
        if wak and kwa:
            raise ValueError(f"pred_world shape {tuple(pred.shape)} is ambiguous; pass layout='WAK' or 'KWA'")
        layout = "WAK" if wak else "KWA" if kwa else None
    if layout == "KWA" and kwa:
        return pred.permute(1, 2, 0, 3, 4)  # [W, A, K, F, 2]
    if layout == "WAK" and wak:
        return pred
    raise ValueError(f"pred_world has shape {tuple(pred.shape)}, which is neither [W, A, K, F, 2] nor "
                     f"[K, W, A, F, 2] for W = {W}, A = {A}")


def from_windows(windows: SceneWindows, pred_world: torch.Tensor, layout: str | None = None) -> dict:
    """The arrays of ``predictions.npz`` for the scored agents of ``windows``.

    Rows are the scored agents in window order, then slot order (``windows.scored.nonzero()``).

    Args:
        windows: the evaluated batch (its ``world`` gives ``obs`` and ``gt``).
        pred_world: [W, A, K, 12, 2] or [K, W, A, 12, 2] (or [W, A, 12, 2] for K = 1) sampled futures in
            **world units** (see :func:`model_to_world`); entries of unscored agents are ignored.
        layout: ``"WAK"`` or ``"KWA"`` when the shape alone is ambiguous (K = W = A).

    Returns:
        dict with ``pred`` [N, K, 12, 2], ``obs`` [N, 8, 2], ``gt`` [N, 12, 2] (float32 tensors),
        ``scene`` list[str] [N], ``frame`` int64 [N], ``agent_id`` int64 [N]: pass it to
        ``save_predictions(path, **arrays, meta=meta)``.
    """
    pred = _as_wak(windows, torch.as_tensor(pred_world), layout)
    w_idx, a_idx = windows.scored.nonzero(as_tuple=True)  # [N] each, window-major
    names = windows.scene_names()
    world = windows.world
    return {
        "pred": pred[w_idx, a_idx].float().cpu(),  # [N, K, F, 2]
        "obs": world[w_idx, a_idx, :H_OBS].float().cpu(),  # [N, H, 2]
        "gt": world[w_idx, a_idx, H_OBS:].float().cpu(),  # [N, F, 2]
        "scene": [names[i] for i in w_idx.tolist()],
        "frame": windows.frame[w_idx].long().cpu(),
        "agent_id": windows.agent_id[w_idx, a_idx].long().cpu(),
    }


def model_to_world(windows: SceneWindows, pred_model: torch.Tensor, window_dim: int = 0) -> torch.Tensor:
    """Map predictions from model units (px) to world units with each window's scene transform.

    Args:
        windows: the batch the predictions belong to.
        pred_model: [..., 2] positions in model units whose dim ``window_dim`` indexes the windows
            (0 for [W, A, K, F, 2], 1 for [K, W, A, F, 2]).
        window_dim: which dim of ``pred_model`` is ``W``.

    Returns:
        float32 tensor of the same shape, world units.
    """
    x = torch.as_tensor(pred_model).detach().cpu().movedim(window_dim, 0)  # [W, ..., 2]
    out = torch.empty_like(x, dtype=torch.float32)
    sidx = windows.scene_idx.cpu()
    for s, info in enumerate(windows.scenes):  # loop over scene files (a handful), not agents
        sel = (sidx == s).nonzero(as_tuple=True)[0]
        if sel.numel():
            world = info.transform.to_world(x[sel].double().numpy())
            out[sel] = torch.as_tensor(world, dtype=torch.float32)
    return out.movedim(0, window_dim)
