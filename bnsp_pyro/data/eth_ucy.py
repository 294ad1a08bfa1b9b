"""ETH/UCY leave-one-out experiments from ``$BNSP_DATA/eth_ucy``.

Each experiment (``eth``, ``hotel``, ``univ``, ``zara1``, ``zara2``) has ``train/``, ``val/`` and ``test/``
folders of world-coordinate files (metres, frame step 10 = 0.4 s). Every file is mapped to the pixel
frame of its scene with the Y-net homography (pixel -> world; inverse for world -> pixel; eth and
hotel swap x/y) and gets obstacle points from the scene's walkable "oracle" map
(``semantic_maps/ynet_oracle``), which is in the same pixel frame.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from bnsp_pyro.data.batch import SceneInfo, SceneWindows
from bnsp_pyro.data.paths import data_root
from bnsp_pyro.data.tracks import read_tracks, scene_name
from bnsp_pyro.data.transforms import Homography
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.errors import DataError

EXPERIMENTS = ("eth", "hotel", "univ", "zara1", "zara2")
FRAME_STEP = 10          # frame ids per 0.4 s step
COLLISION_RADIUS_M = 0.2  # paper Sec. 4.3
# source file stem -> (homography / map key, swap x and y)
SCENE_KEYS = {
    "biwi_eth": ("eth", True), "biwi_hotel": ("hotel", True),
    "crowds_zara01": ("zara1", False), "crowds_zara02": ("zara2", False), "crowds_zara03": ("zara3", False),
    "students001": ("students001", False), "students003": ("students003", False),
    "uni_examples": ("uni_examples", False),
}
REFERENCE_IMAGES = {"eth": "eth_reference.png", "hotel": "hotel_reference.png", "zara1": "zara1_reference.png",
                    "zara2": "zara2_reference.png", "students003": "univ_students003_reference.png"}


def eth_ucy_root() -> Path:
    root = data_root() / "eth_ucy"
    if not root.is_dir():
        raise DataError(f"{root}: ETH/UCY data folder not found (set BNSP_DATA to the data folder)")
    return root


def read_walkable(path: Path) -> np.ndarray:
    """uint8 [rows, cols] walkable mask (1 = walkable) from a PNG."""
    from PIL import Image

    if not path.exists():
        raise DataError(f"{path}: no such map file")
    try:
        a = np.asarray(Image.open(path).convert("L"))
    except Exception as err:  # PIL raises many types for a bad image
        raise DataError(f"{path}: cannot read map image ({err})") from None
    threshold = 0 if a.max() <= 1 else 127  # {0, 1} oracle maps, or 8-bit black/white images
    return (a > threshold).astype(np.uint8)


@lru_cache(maxsize=None)
def scene_info(stem: str) -> SceneInfo:
    """Transform, walkable map, obstacles and reference image of an ETH/UCY source file stem."""
    from bnsp_pyro.obstacles import obstacle_points

    if stem not in SCENE_KEYS:
        raise DataError(f"{stem}: unknown ETH/UCY scene (known: {', '.join(SCENE_KEYS)})")
    key, swap = SCENE_KEYS[stem]
    root = eth_ucy_root()
    H = Homography.from_file(str(root / "homography" / "ynet" / f"{key}_H.txt"), swap_xy=swap)
    walkable = read_walkable(root / "semantic_maps" / "ynet_oracle" / f"{key}_oracle.png")
    img = REFERENCE_IMAGES.get(key)
    image = str(root / "reference_images" / img) if img and (root / "reference_images" / img).exists() else None
    centre = (walkable.shape[1] / 2, walkable.shape[0] / 2)  # (x, y) px: the physics' scale is taken here
    return SceneInfo(name=stem, transform=H, unit="m", obstacles=obstacle_points(walkable), walkable=walkable,
                     image=image, collision_radius=COLLISION_RADIUS_M, px_per_m=H.px_per_world_unit(centre))


def load_experiment(experiment: str, split: str) -> SceneWindows:
    """Windows of one leave-one-out experiment's split (``train``/``val``/``test``), model units px."""
    if experiment not in EXPERIMENTS:
        raise DataError(f"eth_ucy:{experiment}: unknown experiment (choose from {', '.join(EXPERIMENTS)}, all)")
    if split not in ("train", "val", "test"):
        raise DataError(f"eth_ucy:{experiment}: unknown split {split!r} (train, val, test)")
    folder = eth_ucy_root() / experiment / split
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise DataError(f"{folder}: no .txt track files")
    parts = [make_windows(read_tracks(f, frame_step=FRAME_STEP), scene_info(scene_name(f))) for f in files]
    return SceneWindows.concat(parts)
