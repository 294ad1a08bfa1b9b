"""Stanford Drone Dataset (SDD) loaders, all in pixels of the Y-net reference image of each scene.

SDD's world unit *is* the pixel (metrics are reported in px, as the literature does), so the world ->
model transform is ``Scale(1.0)``, the unit is ``"px"`` and the collision disc is 7.5 px (paper Sec. 4.3).
The frame step is 12 video frames = 0.4 s; a sample is 20 frames (8 observed + 12 future).
Data layout and provenance: ``$BNSP_DATA/README.md`` sections 6-9.

Three sources:

* **NSP pickles** (``sdd/nsp/{train,test}.pickle``, ``goals_Ynet.pickle``): the exact NSP/BNSP-SFM target
  samples, with 20 Y-net goals per test sample, but *no frame or track ids*, so no neighbours can be
  recovered (README section 7). :meth:`NSPSamples.to_windows` makes each sample its own window holding
  one scored agent (``A = 1``); ``frames`` are then relative (``0, 12, ..., 228``) and ``agent_id`` is
  the running NSP sample index.
* **Y-net TrajNet test** (``sdd/ynet_trajnet/test_trajnet.csv``): 2829 samples with frame and track ids.
* **TrajNet train files** (``sdd/trajnet_meters/Train/stanford/*.txt``, metres) mapped to pixels with
  ``x_px = x_m / s + 712``, ``y_px = y_m / s + 544``, ``s`` the video's metres/pixel scale from
  ``estimated_scales.yaml`` (file ``coupa_3`` -> yaml ``coupa: video3``). Not Y-net's exact train split.

Windows with neighbours (TrajNet test and train). A *sample* is one 20-frame block of one track. The
samples of a scene are grouped by their first frame: each group is one window whose scored agents are
those samples. Every other sample of the scene annotated at the window's last observed frame
(index ``H - 1``) joins the window as a rolled-out, unscored neighbour, with its positions on the
window's 20 frames where it is annotated (``mask``). Every sample is therefore scored exactly once.
Within a window, scored agents come first, each group sorted by id.

Maps. The Y-net semantic masks (README section 8) have classes 1..5. **Walkable = classes 1 and 2**
(:data:`WALKABLE_CLASSES`): NSP's environment force (``model_nsp_wo.environment``) repels only from
classes 3, 4 and 5, and on scenes such as bookstore most trajectory points lie on class 2 (bookstore_0:
38% of points on class 1, 90% on classes 1-2). Obstacle points come from
:func:`bnsp_pyro.obstacles.obstacle_points` on that walkable mask. Mask rows are image y, columns x.
"""
from __future__ import annotations

import pickle
import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data.batch import H_OBS, T_WIN, SceneInfo, SceneWindows
from bnsp_pyro.data.paths import data_root
from bnsp_pyro.data.transforms import Scale
from bnsp_pyro.errors import DataError

FRAME_STEP = 12                  # SDD video frames per 0.4 s step (30 FPS)
COLLISION_RADIUS_PX = 7.5        # collision disc radius, px (paper Sec. 4.3)
PIXEL_ORIGIN = (712.0, 544.0)    # pixel of the TrajNet metre origin: x_m = s * (x_px - 712), README s. 9
WALKABLE_CLASSES = (1, 2)        # Y-net mask classes a pedestrian may stand on (see module docstring)
VAL_FRACTION = 0.15              # TrajNet train: last 15% of each file's frame span -> val
NSP_VAL_FRACTION = 0.10          # NSP train: a seeded 10% of the samples -> val
NSP_VAL_SEED = 0
HYANG_1_TRAJNET_SCALE = 0.054992233  # what TrajNet used for hyang_1 = the yaml's hyang video2 scale (yaml video1: 0.0453136)


def sdd_root() -> Path:
    root = data_root() / "sdd"
    if not root.is_dir():
        raise DataError(f"{root}: SDD data folder not found (set BNSP_DATA to the data folder)")
    return root


def _require(path: Path) -> Path:
    if not path.is_file():
        raise DataError(f"{path}: no such file")
    return path


# ---- pickles ----------------------------------------------------------------------------------------
class _NumpyCompatUnpickler(pickle.Unpickler):
    """Maps ``numpy.core`` (numpy 1 pickles) to ``numpy._core`` on numpy 2, and back on numpy 1."""

    def find_class(self, module, name):
        if np.lib.NumpyVersion(np.__version__) >= "2.0.0":
            if module == "numpy.core" or module.startswith("numpy.core."):
                module = "numpy._core" + module[len("numpy.core"):]
        elif module == "numpy._core" or module.startswith("numpy._core."):
            module = "numpy.core" + module[len("numpy._core"):]
        return super().find_class(module, name)


def _load_pickle(path: Path):
    _require(path)
    try:
        with open(path, "rb") as fh:
            return _NumpyCompatUnpickler(fh).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError) as err:
        raise DataError(f"{path}: cannot unpickle ({type(err).__name__}: {err})") from None


# ---- scales -----------------------------------------------------------------------------------------
def read_scales(path: Path | None = None) -> dict[str, float]:
    """Metres/pixel scale of every SDD video, keyed by TrajNet file stem (``coupa_3``).

    Parses the small two-level YAML ``<scene>:`` / ``video<k>:`` / ``scale: <float>`` by hand
    (PyYAML is not a dependency).
    """
    path = _require(Path(path) if path else sdd_root() / "estimated_scales.yaml")
    out: dict[str, float] = {}
    scene = video = None
    for n, raw in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        line = raw.split("#", 1)[0].rstrip()
        if not line.strip():
            continue
        key, _, value = line.strip().partition(":")
        if line[0] not in " \t":
            scene, video = key, None
        elif re.fullmatch(r"video\d+", key):
            video = int(key[5:])
        elif key == "scale":
            if scene is None or video is None:
                raise DataError(f"{path}: line {n}: 'scale' outside a <scene>: video<k>: block")
            try:
                out[f"{scene}_{video}"] = float(value)
            except ValueError:
                raise DataError(f"{path}: line {n}: scale {value.strip()!r} is not a number") from None
    if not out:
        raise DataError(f"{path}: no '<scene>: video<k>: scale' entries")
    return out


def metres_to_pixels(xy_m: np.ndarray, scale: float) -> np.ndarray:
    """TrajNet metres [..., 2] -> SDD reference-image pixels [..., 2] (``x_m / s + 712``, ``y_m / s + 544``)."""
    return np.asarray(xy_m, dtype=np.float64) / scale + np.asarray(PIXEL_ORIGIN)


# ---- maps -------------------------------------------------------------------------------------------
def _find(name: str, kind: str) -> Path | None:
    root = sdd_root()
    for split in ("test", "train"):
        p = (root / "semantic_maps" / f"{split}_masks" / f"{name}_mask.png" if kind == "mask"
             else root / "reference_images" / split / f"{name}.jpg")
        if p.is_file():
            return p
    return None


def read_semantic_mask(name: str) -> np.ndarray:
    """uint8 [rows, cols] Y-net class map (1..5) of scene ``name`` (rows = image y, cols = x)."""
    from PIL import Image

    path = _find(name, "mask")
    if path is None:
        raise DataError(f"{sdd_root() / 'semantic_maps'}/{{test,train}}_masks/{name}_mask.png: no such file")
    try:
        return np.asarray(Image.open(path).convert("L"))
    except Exception as err:  # PIL raises many types for a bad image
        raise DataError(f"{path}: cannot read mask image ({err})") from None


def walkable_from_mask(mask: np.ndarray, classes=WALKABLE_CLASSES) -> np.ndarray:
    """uint8 [rows, cols]: 1 where the class is walkable."""
    return np.isin(mask, classes).astype(np.uint8)


def scene_info(name: str, maps: bool = True) -> SceneInfo:
    """SceneInfo of one SDD video (``coupa_0``): ``Scale(1.0)``, px, 7.5 px collision radius, and
    ``px_per_m`` = 1 / the video's metres/pixel scale in ``estimated_scales.yaml`` (for hyang_1 the yaml's
    own video1 value, not the one TrajNet's metre files used).

    Args:
        name: scene (video) name as in the data files.
        maps: read the semantic mask and compute walkable mask and obstacle points (slow-ish: a mask is
            about 2000 x 1400); ``False`` leaves them empty (for counting and tests).
    """
    return _scene_info(str(sdd_root()), name, maps)


@lru_cache(maxsize=None)
def _scene_info(root: str, name: str, maps: bool) -> SceneInfo:  # cached per data root
    image = _find(name, "image")
    walkable, obstacles = None, np.zeros((0, 2), np.float32)
    if maps:
        from bnsp_pyro.obstacles import obstacle_points  # lazy: another module, heavy

        walkable = walkable_from_mask(read_semantic_mask(name))
        obstacles = np.asarray(obstacle_points(walkable), dtype=np.float32).reshape(-1, 2)
    scales = _scales(root)
    if name not in scales:
        raise DataError(f"{Path(root) / 'estimated_scales.yaml'}: no scale for SDD video {name!r}")
    return SceneInfo(name=name, transform=Scale(1.0), unit="px", obstacles=obstacles, walkable=walkable,
                     image=str(image) if image else None, collision_radius=COLLISION_RADIUS_PX,
                     px_per_m=1.0 / scales[name])


@lru_cache(maxsize=None)
def _scales(root: str) -> dict[str, float]:  # cached per data root
    return read_scales(Path(root) / "estimated_scales.yaml")


# ---- NSP pickles ------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class NSPSamples:
    """The NSP/BNSP-SFM SDD samples of one split (targets only, no neighbours).

    Attributes:
        split: ``"train"`` or ``"test"``.
        traj: float32 [N, 20, 2] positions, px.
        scene: str [N] scene (video) name of each sample, e.g. ``coupa_0``.
        sample_idx: int64 [N] NSP's running sample index (0..N-1 in file order).
        ynet_goals: float32 [N, 20, 2] the 20 Y-net goals of each sample, px (test only, else None).
    """

    split: str
    traj: np.ndarray
    scene: np.ndarray
    sample_idx: np.ndarray
    ynet_goals: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.traj.shape[0])

    @property
    def scene_names(self) -> list[str]:
        """Distinct scene names in file order."""
        _, first = np.unique(self.scene, return_index=True)
        return [str(self.scene[i]) for i in np.sort(first)]

    def subset(self, idx) -> "NSPSamples":
        idx = np.asarray(idx, dtype=np.int64)
        return NSPSamples(self.split, self.traj[idx], self.scene[idx], self.sample_idx[idx],
                          None if self.ynet_goals is None else self.ynet_goals[idx])

    def to_windows(self, maps: bool = True) -> SceneWindows:
        """One window per sample, one scored agent each (``A = 1``), in sample order.

        ``frames`` are relative (``0, 12, ..., 228``: the files hold no frame ids) and ``agent_id`` is
        :attr:`sample_idx`.
        """
        names = self.scene_names
        code = {n: i for i, n in enumerate(names)}
        n = len(self)
        pos = torch.as_tensor(self.traj, dtype=torch.float32).reshape(n, 1, T_WIN, 2)  # [W, 1, T, 2]
        return SceneWindows(
            pos=pos, world=pos.clone(), mask=torch.ones(n, 1, T_WIN, dtype=torch.bool),
            scored=torch.ones(n, 1, dtype=torch.bool), rolled=torch.ones(n, 1, dtype=torch.bool),
            agent_id=torch.as_tensor(self.sample_idx, dtype=torch.long).reshape(n, 1),
            frames=(torch.arange(T_WIN, dtype=torch.long) * FRAME_STEP).expand(n, T_WIN).clone(),
            scene_idx=torch.as_tensor([code[s] for s in self.scene.tolist()], dtype=torch.long),
            scenes=tuple(scene_info(nm, maps) for nm in names))


def load_nsp(split: str) -> NSPSamples:
    """The NSP pickles: ``train`` (6438 samples, 27 scenes) or ``test`` (2123, 16 scenes, with Y-net goals)."""
    if split not in ("train", "test"):
        raise DataError(f"sdd:nsp: unknown pickle split {split!r} (train, test)")
    folder = sdd_root() / "nsp"
    path = folder / f"{split}.pickle"
    data = _load_pickle(path)
    try:
        trajs, idx, names = data
        traj = np.concatenate([np.asarray(t, dtype=np.float32).reshape(-1, T_WIN, 2) for t in trajs])
        sample_idx = np.concatenate([np.asarray(i, dtype=np.int64).reshape(-1) for i in idx])
        counts = [int(np.asarray(t).shape[0]) for t in trajs]
        scene = np.repeat(np.asarray([str(n) for n in names]), counts)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: expected [trajs (N_scene, 20, 2) list, idx list, scene names] ({err})") from None
    if sample_idx.shape[0] != traj.shape[0] or len(names) != len(trajs):
        raise DataError(f"{path}: {traj.shape[0]} trajectories but {sample_idx.shape[0]} indices")
    goals = None
    if split == "test":
        goals = _read_ynet_goals(folder / "goals_Ynet.pickle", [str(n) for n in names], counts)
    return NSPSamples(split, traj, scene, sample_idx, goals)


def _read_ynet_goals(path: Path, names: list[str], counts: list[int]) -> np.ndarray:
    data = _load_pickle(path)
    try:
        _, goals20, gnames = data
        # 'coupavideo0.pickle' -> 'coupa_0'
        gnames = [re.sub(r"video(\d+)(\.pickle)?$", r"_\1", str(g)) for g in gnames]
        parts = [np.asarray(g, dtype=np.float32) for g in goals20]  # each (20, N_scene, 2)
    except (TypeError, ValueError) as err:
        raise DataError(f"{path}: expected [goal_gt, goals20 (20, N_scene, 2) list, names] ({err})") from None
    if gnames != names:
        raise DataError(f"{path}: scenes {gnames} do not match test.pickle's {names}")
    bad = [n for n, g, c in zip(names, parts, counts) if g.shape != (20, c, 2)]
    if bad:
        raise DataError(f"{path}: goal array of {bad[0]} is not (20, N_scene, 2) with test.pickle's N_scene")
    return np.concatenate([g.transpose(1, 0, 2) for g in parts])  # [N, 20, 2]


@lru_cache(maxsize=4)
def _nsp_test_goals(root: str) -> np.ndarray:  # cached per data root
    return load_nsp("test").ynet_goals


def ynet_goals() -> np.ndarray:
    """float32 [N, 20, 2] Y-net goals (px) of the ``sdd:nsp`` test windows, in window order."""
    return _nsp_test_goals(str(sdd_root())).copy()


def nsp_val_indices(n: int, fraction: float = NSP_VAL_FRACTION, seed: int = NSP_VAL_SEED) -> np.ndarray:
    """int64 sorted indices of the seeded validation subset of ``n`` NSP train samples."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.permutation(n)[: int(round(fraction * n))])


# ---- windows with neighbours ------------------------------------------------------------------------
def windows_from_samples(scene_idx, agent_id, frames, xy, scenes, T: int = T_WIN, H: int = H_OBS) -> SceneWindows:
    """Group 20-frame samples into scene windows with neighbours (the rule in the module docstring).

    Args:
        scene_idx: int64 [S] index into ``scenes`` of each sample.
        agent_id: int64 [S] id of each sample (unique within a scene).
        frames: int64 [S, T] frame ids of each sample, consecutive steps of one common size.
        xy: float [S, T, 2] positions, px (world = model units for SDD).
        scenes: tuple of :class:`SceneInfo`.

    Returns:
        :class:`SceneWindows`, windows sorted by (scene, first frame).
    """
    scene_idx = np.asarray(scene_idx, np.int64)
    agent_id = np.asarray(agent_id, np.int64)
    frames = np.asarray(frames, np.int64)
    xy = np.asarray(xy, np.float64)
    S = scene_idx.size
    K = int(frames.max()) + 1 if S else 1
    # windows: unique (scene, first frame); combined int64 key scene * K + frame
    wkey, s_win = np.unique(scene_idx * K + frames[:, 0], return_inverse=True)  # [W], [S]
    W = wkey.size
    win_frames = frames[np.unique(s_win, return_index=True)[1]]  # [W, T] frames of a scored sample
    last_key = wkey + (win_frames[:, H - 1] - win_frames[:, 0])  # [W] key of the last observed frame
    # every annotation (sample j, index t) keyed by scene * K + frame, sorted for range look-ups
    okey = (scene_idx[:, None] * K + frames).reshape(-1)      # [S*T]
    order = np.argsort(okey, kind="stable")
    okey = okey[order]
    lo = np.searchsorted(okey, last_key, "left")
    hi = np.searchsorted(okey, last_key, "right")
    counts = hi - lo                                          # [W] agents per window
    w_rep = np.repeat(np.arange(W), counts)                   # [n] window of each (window, agent) pair
    pos_in = lo[w_rep] + np.arange(w_rep.size) - np.repeat(np.cumsum(counts) - counts, counts)
    j = order[pos_in] // T                                    # [n] sample index
    t_last = order[pos_in] % T                                # [n] its index at the window's frame H-1
    d = t_last - (H - 1)                                      # [n] sample index of window frame 0
    is_scored = d == 0  # starts at the window's first frame (all samples share one step, checked on read)
    # scored first, then neighbours, each sorted by id
    srt = np.lexsort((agent_id[j], ~is_scored, w_rep))
    w_rep, j, d, is_scored = w_rep[srt], j[srt], d[srt], is_scored[srt]
    counts = np.bincount(w_rep, minlength=W)
    slot = np.arange(w_rep.size) - np.repeat(np.cumsum(counts) - counts, counts)  # rank within window
    A = max(int(counts.max()) if W else 1, 1)
    idx = np.arange(T)[None, :] + d[:, None]                  # [n, T] sample index of each window frame
    ok = (idx >= 0) & (idx < T)
    world = np.zeros((W, A, T, 2), np.float64)
    mask = np.zeros((W, A, T), bool)
    world[w_rep, slot] = np.where(ok[..., None], xy[j[:, None], np.clip(idx, 0, T - 1)], 0.0)
    mask[w_rep, slot] = ok
    scored = np.zeros((W, A), bool)
    scored[w_rep, slot] = is_scored
    rolled = np.zeros((W, A), bool)
    rolled[w_rep, slot] = True
    aid = np.full((W, A), -1, np.int64)
    aid[w_rep, slot] = agent_id[j]
    world_t = torch.as_tensor(world, dtype=torch.float32)
    return SceneWindows(
        pos=world_t, world=world_t.clone(), mask=torch.as_tensor(mask), scored=torch.as_tensor(scored),
        rolled=torch.as_tensor(rolled), agent_id=torch.as_tensor(aid), frames=torch.as_tensor(win_frames),
        scene_idx=torch.as_tensor(wkey // K), scenes=tuple(scenes))


def _check_samples(frames: np.ndarray, where: str, what: str) -> None:
    """Each sample's frames must advance by one constant step of FRAME_STEP."""
    steps = np.diff(frames, axis=1)
    bad = np.flatnonzero((steps != FRAME_STEP).any(axis=1))
    if bad.size:
        k = int(bad[0])
        raise DataError(f"{where}: {what} {k} (first frame {frames[k, 0]}) does not advance by "
                        f"{FRAME_STEP} frames per step")


# ---- Y-net TrajNet test -----------------------------------------------------------------------------
def read_trajnet_test_csv(path: Path | None = None):
    """The Y-net TrajNet test CSV (``sceneId,metaId,trackId,frame,x,y``), one row per sample.

    Returns:
        (scene str [S], meta_id int64 [S], track_id int64 [S], frames int64 [S, 20], xy float64 [S, 20, 2] px),
        samples sorted by metaId.
    """
    path = _require(Path(path) if path else sdd_root() / "ynet_trajnet" / "test_trajnet.csv")
    with open(path, encoding="utf-8") as fh:
        header = fh.readline().strip().split(",")
    want = ["sceneId", "metaId", "trackId", "frame", "x", "y"]
    if header != want:
        raise DataError(f"{path}: header {','.join(header)} is not {','.join(want)}")
    try:
        num = np.loadtxt(path, delimiter=",", skiprows=1, usecols=(1, 2, 3, 4, 5), ndmin=2)
        scene = np.loadtxt(path, delimiter=",", skiprows=1, usecols=0, dtype=str, ndmin=1)
    except ValueError as err:
        raise DataError(f"{path}: malformed row ({err})") from None
    if not np.isfinite(num).all():
        raise DataError(f"{path}: NaN or infinite value")
    order = np.lexsort((num[:, 2], num[:, 0]))  # by metaId, then frame
    num, scene = num[order], scene[order]
    meta, cnt = np.unique(num[:, 0], return_counts=True)
    if (cnt != T_WIN).any():
        k = int(np.flatnonzero(cnt != T_WIN)[0])
        raise DataError(f"{path}: metaId {int(meta[k])} has {cnt[k]} rows, expected {T_WIN}")
    S = meta.size
    blk = num.reshape(S, T_WIN, 5)
    sc = scene.reshape(S, T_WIN)
    if (sc != sc[:, :1]).any() or (blk[:, :, 1] != blk[:, :1, 1]).any():
        raise DataError(f"{path}: a metaId spans several scenes or trackIds")
    frames = blk[:, :, 2].astype(np.int64)
    _check_samples(frames, str(path), "metaId")
    return sc[:, 0], blk[:, 0, 0].astype(np.int64), blk[:, 0, 1].astype(np.int64), frames, blk[:, :, 3:5].copy()


def load_trajnet_test(maps: bool = True) -> SceneWindows:
    """Y-net TrajNet SDD test set (2829 scored samples, 17 scenes), with neighbours; px.

    ``agent_id`` is the sample's ``trackId`` (unique per sample within a scene; it equals the id in
    ``trajnet_meters/Test``).
    """
    scene, _, track, frames, xy = read_trajnet_test_csv()
    names, code = np.unique(scene, return_inverse=True)
    return windows_from_samples(code, track, frames, xy, tuple(scene_info(str(n), maps) for n in names))


def read_trajnet_test_observed(path: Path):
    """The observed rows of a TrajNet *Test* file (metres; future rows are ``? ?``).

    Returns:
        (frame int64 [R], track_id int64 [R], xy float64 [R, 2] metres).
    """
    path = _require(Path(path))
    try:
        a = np.loadtxt(path, dtype=str, ndmin=2)
    except ValueError as err:
        raise DataError(f"{path}: malformed row ({err})") from None
    if a.shape[1] != 4:
        raise DataError(f"{path}: expected 4 columns (frame trackId x y), found {a.shape[1]}")
    a = a[a[:, 2] != "?"]
    try:
        v = a.astype(np.float64)
    except ValueError as err:
        raise DataError(f"{path}: non-numeric value ({err})") from None
    return v[:, 0].astype(np.int64), v[:, 1].astype(np.int64), v[:, 2:4]


# ---- TrajNet train (metres -> pixels) ---------------------------------------------------------------
def read_trajnet_train_file(path: Path):
    """One TrajNet train file: 20-row blocks of ``frame trackId x y`` (metres), one block per sample.

    Returns:
        (track_id int64 [B], frames int64 [B, 20], xy float64 [B, 20, 2] metres).
    """
    path = _require(Path(path))
    try:
        a = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise DataError(f"{path}: malformed row ({err})") from None
    if a.shape[1] != 4:
        raise DataError(f"{path}: expected 4 columns (frame trackId x y), found {a.shape[1]}")
    if a.shape[0] % T_WIN:
        raise DataError(f"{path}: {a.shape[0]} rows is not a multiple of the {T_WIN}-row block")
    if not np.isfinite(a).all():
        raise DataError(f"{path}: NaN or infinite value")
    blk = a.reshape(-1, T_WIN, 4)
    if (blk[:, :, 1] != blk[:, :1, 1]).any():
        k = int(np.flatnonzero((blk[:, :, 1] != blk[:, :1, 1]).any(1))[0])
        raise DataError(f"{path}: block {k} (line {k * T_WIN + 1}) mixes trackIds")
    frames = blk[:, :, 0].astype(np.int64)
    _check_samples(frames, str(path), "block")
    track = blk[:, 0, 1].astype(np.int64)
    if np.unique(track).size != track.size:
        raise DataError(f"{path}: a trackId is used by more than one block")
    return track, frames, blk[:, :, 2:4].copy()


def trajnet_train_files() -> list[Path]:
    folder = sdd_root() / "trajnet_meters" / "Train" / "stanford"
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataError(f"{folder}: no TrajNet train .txt files")
    return files


def read_trajnet_train(scales: dict[str, float] | None = None):
    """All TrajNet train blocks converted to pixels.

    Returns:
        (scene str [B], track int64 [B], frames int64 [B, 20], xy float64 [B, 20, 2] px), file by file.
    """
    files = trajnet_train_files()
    scales = scales or read_scales()
    parts = []
    for f in files:  # loop over files (31), not samples
        if f.stem not in scales:
            raise DataError(f"{f}: no scale for {f.stem} in estimated_scales.yaml")
        track, frames, xy_m = read_trajnet_train_file(f)
        parts.append((np.full(track.size, f.stem), track, frames, metres_to_pixels(xy_m, scales[f.stem])))
    return tuple(np.concatenate(p) for p in zip(*parts))


def train_val_mask(scene: np.ndarray, frames: np.ndarray, val_fraction: float) -> np.ndarray:
    """bool [B]: block is in val — its first frame lies in the last ``val_fraction`` of its file's frame span."""
    names, code = np.unique(scene, return_inverse=True)
    fmin = np.full(names.size, np.iinfo(np.int64).max)
    fmax = np.full(names.size, np.iinfo(np.int64).min)
    np.minimum.at(fmin, code, frames[:, 0])
    np.maximum.at(fmax, code, frames[:, -1])
    cut = fmin + (1.0 - val_fraction) * (fmax - fmin)         # [files]
    return frames[:, 0] >= cut[code]


def load_trajnet_train(split: str = "train", val_fraction: float = VAL_FRACTION, maps: bool = True) -> SceneWindows:
    """TrajNet SDD train files in pixels, windows with neighbours.

    Validation is split by time within each file: a block whose first frame lies in the last
    ``val_fraction`` of the file's frame span is val, every other block train. Neighbours come only from
    blocks of the same split, so no val position enters a train window (val windows just after the cut
    may miss neighbours that started before it).

    Args:
        split: ``"train"``, ``"val"`` or ``"all"`` (every block, no split).
        val_fraction: share of each file's frame span given to val (0 <= f < 1).
    """
    if split not in ("train", "val", "all"):
        raise DataError(f"sdd: unknown TrajNet train split {split!r} (train, val, all)")
    if not 0.0 <= val_fraction < 1.0:
        raise DataError(f"sdd: val_fraction {val_fraction} must be in [0, 1)")
    scene, track, frames, xy = read_trajnet_train()
    if split != "all":
        val = train_val_mask(scene, frames, val_fraction)
        keep = val if split == "val" else ~val
        scene, track, frames, xy = scene[keep], track[keep], frames[keep], xy[keep]
    if scene.size == 0:
        raise DataError(f"sdd: the {split} split is empty (val_fraction={val_fraction})")
    names, code = np.unique(scene, return_inverse=True)
    return windows_from_samples(code, track, frames, xy, tuple(scene_info(str(n), maps) for n in names))


# ---- specs ------------------------------------------------------------------------------------------
def load_split(spec_rest: str, split: str, maps: bool = True) -> SceneWindows:
    """``sdd`` (``spec_rest = ""``) or ``sdd:nsp`` (``"nsp"``) as :class:`SceneWindows`, px.

    * ``sdd``: train/val = TrajNet train files (time split, :func:`load_trajnet_train`);
      test = Y-net TrajNet test with neighbours.
    * ``sdd:nsp``: test = NSP test samples (one agent per window, Y-net goals via :func:`ynet_goals`);
      train = NSP train minus a seeded 10%; val = that 10% (:func:`nsp_val_indices`).
    """
    rest = spec_rest.removeprefix("sdd").lstrip(":")
    if split not in ("train", "val", "test"):
        raise DataError(f"sdd: unknown split {split!r} (train, val, test)")
    if rest == "":
        return load_trajnet_test(maps) if split == "test" else load_trajnet_train(split, maps=maps)
    if rest == "nsp":
        if split == "test":
            return load_nsp("test").to_windows(maps)
        train = load_nsp("train")
        val = nsp_val_indices(len(train))
        if split == "val":
            return train.subset(val).to_windows(maps)
        return train.subset(np.setdiff1d(np.arange(len(train)), val)).to_windows(maps)
    raise DataError(f"sdd:{rest}: unknown SDD spec (choose from sdd, sdd:nsp)")
