"""Data pipeline: track validation, Social-GAN windows, homographies, user files."""
from __future__ import annotations

import csv
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from bnsp_pyro.data import load_split
from bnsp_pyro.data.batch import SceneInfo
from bnsp_pyro.data.tracks import read_tracks, tracks_from_arrays
from bnsp_pyro.data.transforms import Homography, Scale
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.errors import DataError
from bnsp_pyro.obstacles import grid_for_scenes

PROTOCOL_COUNTS = {"eth": 181, "hotel": 1053, "univ": 24334, "zara1": 2253, "zara2": 5833}


# ---------------------------------------------------------------- windows on hand-built tracks
def _grid_tracks(presence: dict[int, range], name="toy"):
    """Tracks where agent a is at (frame_idx, a) for each frame index in presence[a]."""
    f, a, xy = [], [], []
    for agent, frames in presence.items():
        for k in frames:
            f.append(10 * k)
            a.append(agent)
            xy.append((float(k), float(agent)))
    return tracks_from_arrays(name, f, a, xy, frame_step=10)


def test_windows_rule_counts_and_masks():
    # agents 1, 2 present in frames 0..24; agent 3 in 5..14 (partial); agent 4 from frame 10 on.
    tr = _grid_tracks({1: range(25), 2: range(25), 3: range(5, 15), 4: range(10, 25)})
    w = make_windows(tr, SceneInfo("toy", Scale()))
    # 25 unique frames -> 6 candidate starts; each has agents 1 and 2 full -> all kept.
    assert len(w) == 6
    assert w.num_scored == 12
    # window 0 (frames 0..19): visible at index 7 = agents 1, 2, 3 (4 appears at 10, unknown at test time)
    ids = w.agent_id[0][w.rolled[0]].tolist()
    assert ids == [1, 2, 3]
    a3 = ids.index(3)
    assert w.mask[0, a3].tolist() == [k in range(5, 15) for k in range(20)]
    assert not w.scored[0, a3]
    assert torch.equal(w.frames[0], torch.arange(0, 200, 10))
    # positions are the true ones at each frame
    assert torch.allclose(w.world[0, 0, :, 0], torch.arange(20.0))


def test_windows_need_two_full_agents():
    tr = _grid_tracks({1: range(20), 2: range(19)})
    w = make_windows(tr, SceneInfo("toy", Scale()))
    assert len(w) == 0


def test_index_trims_padding_and_concat():
    tr = _grid_tracks({1: range(25), 2: range(25), 3: range(5, 15)})
    w = make_windows(tr, SceneInfo("toy", Scale()))
    last = w.index([5])  # frames 5..24: agent 3 absent at index 7? present 5..14 -> yes at 12
    assert last.num_agents == 3
    both = type(w).concat([w, w])
    assert len(both) == 12 and len(both.scenes) == 2 and both.scene_idx[-1] == 1


# ---------------------------------------------------------------- real ETH/UCY
@pytest.mark.parametrize("exp", list(PROTOCOL_COUNTS))
def test_protocol_test_counts(real_data, exp):
    w = load_split(f"eth_ucy:{exp}", "test")
    assert w.num_scored == PROTOCOL_COUNTS[exp]
    # every scored agent's 20 frames are exactly 10 apart
    assert bool(((w.frames[:, 1:] - w.frames[:, :-1]) == 10).all())


def test_train_val_load(real_data):
    tr = load_split("eth_ucy:zara1", "train")
    va = load_split("eth_ucy:zara1", "val")
    assert tr.num_scored > 5 * va.num_scored > 0
    assert {s.name for s in tr.scenes} >= {"biwi_eth", "biwi_hotel", "students001"}
    assert "crowds_zara01" not in {s.name for s in tr.scenes}


@pytest.mark.parametrize("scene,stem", [("eth", "biwi_eth"), ("hotel", "biwi_hotel"), ("zara1", "crowds_zara01")])
def test_homography_matches_ynet_pixels(real_data, scene, stem):
    from bnsp_pyro.data.eth_ucy import scene_info

    tr = read_tracks(real_data / "eth_ucy" / scene / "test" / f"{stem}.txt", frame_step=10)
    info = scene_info(stem)
    px = info.transform.to_model(tr.xy)
    key = {(int(f), int(a)): i for i, (f, a) in enumerate(zip(tr.frame, tr.agent_id))}
    with open(real_data / "eth_ucy" / "ynet_pixel_test" / f"{scene}_test_pixel.csv") as fh:
        rows = list(csv.DictReader(fh))
    idx = np.array([key[(int(float(r["frame"])), int(float(r["trackId"])))] for r in rows])
    ref = np.array([[float(r["x"]), float(r["y"])] for r in rows])
    err = np.abs(px[idx] - ref).max()
    assert err < 0.01, err
    # and back to world
    back = info.transform.to_world(px)
    assert np.abs(back - tr.xy).max() < 1e-6


def test_walkable_map_and_obstacles(real_data):
    from bnsp_pyro.data.eth_ucy import scene_info

    info = scene_info("biwi_eth")
    assert info.walkable.shape == (480, 640) and set(np.unique(info.walkable)) <= {0, 1}
    assert info.obstacles.shape[1] == 2 and len(info.obstacles) > 100
    rows = np.clip(info.obstacles[:, 1].astype(int), 0, 479)
    cols = np.clip(info.obstacles[:, 0].astype(int), 0, 639)
    assert (info.walkable[rows, cols] == 0).mean() > 0.9  # obstacle points lie on non-walkable pixels


def test_scene_scales_for_the_metre_physics(real_data):
    """px per metre at each ETH/UCY image centre: zara and univ have diagonal homographies, eth a perspective one."""
    from bnsp_pyro.data.eth_ucy import scene_info

    assert scene_info("crowds_zara01").px_per_m == pytest.approx(43.22, abs=0.01)
    assert scene_info("students001").px_per_m == pytest.approx(42.64, abs=0.01)
    assert 17.0 < scene_info("biwi_eth").px_per_m < 28.0  # 17-28 px/m across eth's image
    win = load_split("eth_ucy:zara1", "val")
    grid = grid_for_scenes(win.scenes)
    ppm = grid.scale(win.scene_idx)
    assert ppm.shape == (len(win),) and torch.equal(ppm, torch.tensor([win.scenes[int(i)].px_per_m
                                                                        for i in win.scene_idx], dtype=torch.float32))


# ---------------------------------------------------------------- bad input
def _write(tmp_path, text, name="t.txt"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


GOOD = "".join(f"{10 * k}\t{a}\t{k * 0.4:.2f}\t{a:.1f}\n" for k in range(22) for a in (1, 2))


@pytest.mark.parametrize("text,fragment", [
    ("", "file is empty"),
    ("1 2 3\n", "expected 4 columns"),
    ("10 1 a 2\n10 2 1 2\n", "non-numeric value 'a'"),
    ("10 1 nan 2\n10 2 1 2\n", "NaN or infinite"),
    ("10 1 inf 2\n10 2 1 2\n", "NaN or infinite"),
    ("10 1 1 2\n10 1 3 2\n10 2 1 1\n", "duplicated row for frame 10 agent 1"),
    ("20 1 1 2\n10 1 3 2\n", "not sorted"),
    ("10 1.5 1 2\n10 2 1 2\n", "must be integers"),
    ("10 1 1 2\n20 1 1 2\n", "at least two"),
])
def test_bad_tracks(tmp_path, text, fragment):
    p = _write(tmp_path, text)
    with pytest.raises(DataError, match=fragment) as err:
        read_tracks(p)
    assert str(p) in str(err.value) and "\n" not in str(err.value)


def test_bad_frame_step(tmp_path):
    p = _write(tmp_path, "10 1 1 2\n10 2 1 1\n25 1 1 2\n25 2 1 1\n")
    with pytest.raises(DataError, match="not a multiple of the declared step 10"):
        read_tracks(p, frame_step=10)
    assert read_tracks(p).frame_step == 15  # inferred when not declared


def test_missing_file_and_dir(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        read_tracks(tmp_path / "nope.txt")
    with pytest.raises(DataError, match="no such file or folder"):
        load_split(str(tmp_path / "nope.txt"), "train")
    with pytest.raises(DataError, match="no train/ subfolder"):
        load_split(str(tmp_path), "train")


@pytest.mark.parametrize("H,fragment", [("1 0\n0 1\n", "must be 3x3"), ("1 0 0\n0 1 0\n0 0 0\n", "singular"),
                                        ("1 0 0\n2 0 0\n0 0 1\n", "singular")])
def test_bad_homography(tmp_path, H, fragment):
    p = _write(tmp_path, H, "H.txt")
    with pytest.raises(DataError, match=fragment):
        Homography.from_file(str(p))


def test_unknown_specs():
    with pytest.raises(DataError, match="unknown experiment"):
        load_split("eth_ucy:mars", "test")
    with pytest.raises(DataError, match="unknown split"):
        load_split("synthetic", "holdout")


def test_user_csv_with_header_and_homography(tmp_path):
    rows = ["frame,agent_id,x,y"] + [f"{5 * k},{a},{k * 0.5:.3f},{a * 1.5:.3f}" for k in range(120) for a in (7, 9, 11)]
    p = _write(tmp_path, "\n".join(rows) + "\n", "mine.csv")
    (tmp_path / "mine_H.txt").write_text("0.05 0 0\n0 0.05 0\n0 0 1\n")
    tr = load_split(str(p), "train")
    assert tr.scenes[0].px_per_m == pytest.approx(20.0)  # 1 / 0.05 m per px
    assert len(tr) == 84 - 19 and tr.num_scored == 3 * len(tr)  # 84 train frames of 120
    # model units are pixels: world / 0.05
    a = tr.world[0, 0, 3]
    assert torch.allclose(tr.pos[0, 0, 3], a / 0.05, atol=1e-3)
    te = load_split(str(p), "test")
    assert len(te) == 24 - 19 and int(te.frames.min()) >= 5 * 96


def test_windows_do_not_span_a_gap_in_user_frames(tmp_path):
    # 60 frames at step 10 with frame 300 missing: 59 unique frames, 40 Social-GAN windows; 11 of them lie
    # in frames 0..290 and 10 in 310..590, the other 19 would treat the 20-frame gap as one 0.4 s step.
    frames = [f for f in range(0, 600, 10) if f != 300]
    tr = tracks_from_arrays("gap", np.repeat(frames, 2), np.tile([1, 2], len(frames)),
                            np.stack([np.repeat(frames, 2) / 100.0, np.tile([0.0, 1.0], len(frames))], 1))
    info = SceneInfo("gap", Scale(40.0))
    assert len(make_windows(tr, info)) == 40  # the protocol ETH/UCY keep
    w = make_windows(tr, info, contiguous=True)
    assert len(w) == 21
    assert ((w.frames[:, -1] - w.frames[:, 0]) == 190).all()
    # through the user-file loader (a folder with train/ val/ test/ so that no time split cuts the file)
    for split in ("train", "val", "test"):
        (tmp_path / split).mkdir()
        _write(tmp_path / split, "".join(f"{f} {a} {f / 100:.2f} {a}\n" for f in frames for a in (1, 2)),
               f"s_{split}.txt")
    assert len(load_split(str(tmp_path), "test")) == 21
    short = [f for f in range(0, 300, 10) if f != 150]  # 29 frames: no gap-free 20-frame stretch
    p = _write(tmp_path, "".join(f"{f} {a} {f / 100:.2f} {a}\n" for f in short for a in (1, 2)), "short.txt")
    with pytest.raises(DataError, match=r"do not span gaps: 1 gap\(s\) in the frame ids of short.txt"):
        load_split(str(p), "train")


def test_user_folder(tmp_path):
    for split in ("train", "val", "test"):
        (tmp_path / split).mkdir()
        _write(tmp_path / split, GOOD, f"scene_{split}.txt")
    w = load_split(str(tmp_path), "val")
    assert len(w) == 3 and w.scenes[0].name == "scene_val"
    assert isinstance(w.scenes[0].transform, Scale)


def test_one_pedestrian_user_file_error(tmp_path):
    p = _write(tmp_path, "".join(f"{10 * k} 1 {k} 0\n" for k in range(30)))
    with pytest.raises(DataError, match="at least two"):
        load_split(str(p), "train")


def test_cli_bad_input_one_line(tmp_path):
    p = _write(tmp_path, "10 1 nan 2\n10 2 1 2\n")
    out = subprocess.run([sys.executable, "-m", "inference.baselines", "--model", "cv", "--data", str(p),
                          "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert out.returncode != 0
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "NaN or infinite" in lines[0] and str(p) in lines[0], out.stderr


def test_user_pixel_data_scale_from_scene_json(tmp_path):
    rows = [f"{10 * k}\t{a}\t{30 * k:.1f}\t{40.0 * a:.1f}" for k in range(40) for a in (1, 2)]
    p = _write(tmp_path, "\n".join(rows) + "\n", "cam.txt")
    (tmp_path / "scene.json").write_text('{"unit": "px", "px_per_m": 25}')
    assert load_split(str(p), "train").scenes[0].px_per_m == 25.0
    (tmp_path / "scene.json").write_text('{"unit": "px", "px_per_m": -3}')
    with pytest.raises(DataError, match="px_per_m must be a positive number"):
        load_split(str(p), "train")
    (tmp_path / "scene.json").write_text('{"unit": "m", "px_per_m": 25}')
    with pytest.raises(DataError, match="px_per_m is for pixel data"):
        load_split(str(p), "train")
