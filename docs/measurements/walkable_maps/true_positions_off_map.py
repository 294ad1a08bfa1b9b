"""Scratch measurement (docs/measurements/walkable_maps): fraction of true future positions on non-walkable pixels.

Usage: BNSP_DATA=../shared/data python docs/measurements/walkable_maps/true_positions_off_map.py RUN [SPLIT ...]
"""
import sys, numpy as np, json
from pathlib import Path
from bnsp_pyro.data import load_split
from inference.config import from_dict
from bnsp_pyro.data.batch import H_OBS
run = Path(sys.argv[1])
cfg = from_dict(json.loads((run / "config.json").read_text()))
for split in sys.argv[2:] or ["test"]:
    win = load_split(cfg.data, split)
    pos, mask = win.pos[:, :, H_OBS:].numpy(), win.mask[:, :, H_OBS:].numpy()
    sc = win.scored.numpy()
    tot = off = 0
    per = []
    for si, info in enumerate(win.scenes):
        here = win.scene_idx.numpy() == si
        if not here.any() or info.walkable is None:
            continue
        walk = np.asarray(info.walkable) != 0
        p = pos[here]; m = mask[here] & sc[here][..., None]
        c, r = np.floor(p[..., 0]).astype(int), np.floor(p[..., 1]).astype(int)
        inside = (r >= 0) & (r < walk.shape[0]) & (c >= 0) & (c < walk.shape[1])
        on = np.zeros(c.shape, bool); on[inside] = walk[r[inside], c[inside]]
        tot += m.sum(); off += (~on & m).sum()
        per.append((info.name if hasattr(info, "name") else si, float((~on & m).sum() / max(m.sum(), 1))))
    print(split, "true positions off the walkable map:", off / tot, "of", tot)
    print(sorted(per, key=lambda x: -x[1])[:8])
