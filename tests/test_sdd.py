"""SDD loaders against the real files in $BNSP_DATA/sdd (README sections 6-9).

Without the data these tests skip, except under CI (env CI set), where they fail.
"""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from bnsp_pyro.data import sdd
from bnsp_pyro.data.batch import H_OBS, T_WIN
from bnsp_pyro.data.paths import data_root
from bnsp_pyro.errors import DataError

TRAIN_BLOCKS = {
    "bookstore_0": 805, "bookstore_1": 544, "bookstore_2": 423, "bookstore_3": 423, "coupa_3": 639,
    "deathCircle_0": 648, "deathCircle_1": 783, "deathCircle_2": 16, "deathCircle_3": 443, "deathCircle_4": 6,
    "gates_0": 109, "gates_1": 268, "gates_3": 322, "gates_4": 73, "gates_5": 34, "gates_6": 20, "gates_7": 24,
    "gates_8": 93, "hyang_4": 76, "hyang_5": 398, "hyang_6": 327, "hyang_7": 45, "hyang_9": 1, "nexus_0": 131,
    "nexus_1": 675, "nexus_2": 491, "nexus_3": 75, "nexus_4": 63, "nexus_7": 344, "nexus_8": 360, "nexus_9": 326,
}  # README section 9


@pytest.fixture(scope="module")
def sdd_data():
    root = data_root() / "sdd"
    if not root.is_dir():
        msg = f"SDD data not found at {root} (set BNSP_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="module")
def csv(sdd_data):
    return sdd.read_trajnet_test_csv()


def test_scene_scale_from_the_yaml(sdd_data):
    scales = sdd.read_scales()
    info = sdd.scene_info("coupa_0", maps=False)
    assert info.px_per_m == pytest.approx(1.0 / scales["coupa_0"]) and 30.0 < info.px_per_m < 45.0
    with pytest.raises(DataError, match="no scale for SDD video"):
        sdd.scene_info("nowhere_9", maps=False)


@pytest.fixture(scope="module")
def test_windows(sdd_data):
    return sdd.load_trajnet_test(maps=False)


def _lookup(scene, track, frames, xy):
    """(scene, track, frame) -> position dict over every annotated CSV/sample row."""
    s = np.repeat(scene, T_WIN)
    t = np.repeat(track, T_WIN)
    return dict(zip(zip(s.tolist(), t.tolist(), frames.reshape(-1).tolist()), map(tuple, xy.reshape(-1, 2))))


# ---- NSP ---------------------------------------------------------------------------------------------
def test_nsp_test_samples_with_ynet_goals(sdd_data):
    s = sdd.load_nsp("test")
    assert len(s) == 2123 and s.traj.shape == (2123, 20, 2) and s.traj.dtype == np.float32
    assert s.ynet_goals.shape == (2123, 20, 2) and s.ynet_goals.dtype == np.float32
    assert len(s.scene_names) == 16 and "nexus_5" not in s.scene_names
    assert np.array_equal(s.sample_idx, np.arange(2123))
    # goals are aligned: the best of 20 lands near the true end point (Y-net min-FDE is ~10 px)
    best = np.linalg.norm(s.ynet_goals - s.traj[:, None, -1], axis=-1).min(1)
    assert np.median(best) < 20
    w = sdd.load_split("nsp", "test", maps=False)
    assert w.pos.shape == (2123, 1, T_WIN, 2) and w.num_scored == 2123 and bool(w.mask.all())
    assert torch.equal(w.pos[:, 0], torch.as_tensor(s.traj)) and torch.equal(w.world, w.pos)
    assert w.scene_names()[:1] == ["coupa_0"] and w.scenes[0].unit == "px"
    assert w.scenes[0].collision_radius == 7.5 and w.scenes[0].image.endswith("coupa_0.jpg")
    assert np.array_equal(sdd.ynet_goals(), s.ynet_goals)
    # a single-agent batch works with the generic views
    sub = w.index([0, 5, 7])
    assert sub.last_velocity().shape == (3, 1, 2) and sub.obstacles()[0].shape[0] == 3


def test_nsp_train_and_seeded_val(sdd_data):
    s = sdd.load_nsp("train")
    assert len(s) == 6438 and len(s.scene_names) == 27 and s.ynet_goals is None
    tr, va = sdd.load_split("nsp", "train", maps=False), sdd.load_split("nsp", "val", maps=False)
    assert len(tr) + len(va) == 6438 and len(va) == 644
    ids_tr, ids_va = set(tr.agent_id[:, 0].tolist()), set(va.agent_id[:, 0].tolist())
    assert not ids_tr & ids_va and ids_tr | ids_va == set(range(6438))
    assert torch.equal(va.agent_id, sdd.load_split("sdd:nsp", "val", maps=False).agent_id)  # deterministic


# ---- Y-net TrajNet test --------------------------------------------------------------------------------
def test_trajnet_test_every_sample_scored_once(csv, test_windows):
    scene, meta, track, frames, xy = csv
    w = test_windows
    assert scene.size == 2829 and np.unique(scene).size == 17
    assert w.num_scored == 2829 and len(w.scenes) == 17
    wi, ai = torch.nonzero(w.scored, as_tuple=True)
    names = np.asarray(w.scene_names())[wi.numpy()]
    keys = set(zip(names.tolist(), w.agent_id[wi, ai].tolist()))
    assert len(keys) == 2829 and keys == set(zip(scene.tolist(), track.tolist()))
    # scored agents are annotated on all 20 of the window's frames, equal to their CSV rows
    assert bool(w.mask[wi, ai].all())
    look = _lookup(scene, track, frames, xy)
    fr = w.frames[wi].numpy()
    got = w.pos[wi, ai].numpy().reshape(-1, 2)
    want = np.array([look[k] for k in zip(np.repeat(names, T_WIN).tolist(),
                                           np.repeat(w.agent_id[wi, ai].numpy(), T_WIN).tolist(),
                                           fr.reshape(-1).tolist())])
    np.testing.assert_allclose(got, want, atol=1e-3)


def test_trajnet_test_neighbours_consistent(csv, test_windows):
    scene, meta, track, frames, xy = csv
    w = test_windows
    assert bool((w.frames[:, 1:] - w.frames[:, :-1] == sdd.FRAME_STEP).all())
    # every rolled agent is annotated at the last observed frame; padding is empty
    assert bool(w.mask[..., H_OBS - 1][w.rolled].all()) and not bool(w.mask[~w.rolled].any())
    nb = w.rolled & ~w.scored
    assert int(nb.sum()) > 0 and not bool(w.mask[nb].all(-1).any())  # neighbours are never complete
    wi, ai, ti = torch.nonzero(w.mask & nb[..., None], as_tuple=True)
    names = np.asarray(w.scene_names())[wi.numpy()]
    look = _lookup(scene, track, frames, xy)
    want = np.array([look[k] for k in zip(names.tolist(), w.agent_id[wi, ai].tolist(),
                                           w.frames[wi, ti].tolist())])
    np.testing.assert_allclose(w.pos[wi, ai, ti].numpy(), want, atol=1e-3)
    # and each neighbour's annotated frames are exactly its CSV frames inside the window
    own = {(s, t): set(f) for s, t, f in zip(scene.tolist(), track.tolist(), frames.tolist())}
    wn, an = torch.nonzero(nb, as_tuple=True)
    win_names = w.scene_names()
    for k in range(0, wn.numel(), max(wn.numel() // 500, 1)):  # a sample of ~500 neighbours
        win, a = int(wn[k]), int(an[k])
        inside = set(w.frames[win].tolist()) & own[(win_names[win], int(w.agent_id[win, a]))]
        assert inside == set(w.frames[win][w.mask[win, a]].tolist())


def test_trajnet_test_files_convert_to_csv_pixels(sdd_data, csv):
    """README s. 9: TrajNet Test (metres) -> pixels reproduces Y-net's CSV within 0.03 px, except hyang_1."""
    scene, meta, track, frames, xy = csv
    look = _lookup(scene, track, frames, xy)
    scales = sdd.read_scales()
    files = sorted((sdd_data / "trajnet_meters" / "Test" / "stanford").glob("*.txt"))
    assert len(files) == 17
    for f in files:
        fr, tid, xy_m = sdd.read_trajnet_test_observed(f)
        want = np.array([look[(f.stem, t, k)] for t, k in zip(tid.tolist(), fr.tolist())])
        err = np.abs(sdd.metres_to_pixels(xy_m, scales[f.stem]) - want).max()
        if f.stem == "hyang_1":
            assert err > 100  # the yaml's hyang video1 scale is not what TrajNet used ...
            fixed = np.abs(sdd.metres_to_pixels(xy_m, sdd.HYANG_1_TRAJNET_SCALE) - want).max()
            assert fixed < 0.03  # ... it used hyang video2's
        else:
            assert err < 0.03, f.stem


# ---- TrajNet train -------------------------------------------------------------------------------------
def test_scales_yaml_mapping(sdd_data):
    s = sdd.read_scales()
    assert s["coupa_3"] == pytest.approx(0.025524906) and s["hyang_1"] == pytest.approx(0.0453136)
    assert s["nexus_11"] == pytest.approx(0.043766154) and s["quad_3"] == pytest.approx(0.044396842)
    assert set(TRAIN_BLOCKS) <= set(s)


def test_trajnet_train_conversion_and_time_split(sdd_data):
    scene, track, frames, xy = sdd.read_trajnet_train()
    assert scene.size == 8985 and frames.shape == (8985, 20) and xy.shape == (8985, 20, 2)
    names, counts = np.unique(scene, return_counts=True)
    assert dict(zip(names.tolist(), counts.tolist())) == TRAIN_BLOCKS
    assert xy.min() > -50 and xy.max() < 2100  # inside the reference images, give or take
    allw = sdd.load_trajnet_train("all", maps=False)
    assert allw.num_scored == 8985
    tr = sdd.load_trajnet_train("train", maps=False)
    va = sdd.load_trajnet_train("val", maps=False)
    assert tr.num_scored + va.num_scored == 8985 and 0.08 * 8985 < va.num_scored < 0.2 * 8985

    def keys(w):
        wi, ai = torch.nonzero(w.rolled, as_tuple=True)
        return set(zip(np.asarray(w.scene_names())[wi.numpy()].tolist(), w.agent_id[wi, ai].tolist()))

    assert not keys(tr) & keys(va)  # not even a neighbour crosses the split
    # val windows start late in their file
    val = sdd.train_val_mask(scene, frames, sdd.VAL_FRACTION)
    for n in ("bookstore_0", "nexus_2"):
        sel = scene == n
        assert frames[sel & val, 0].min() > frames[sel & ~val, 0].max() - 1
    assert torch.equal(sdd.load_split("", "val", maps=False).agent_id, va.agent_id)


# ---- maps and errors -----------------------------------------------------------------------------------
def test_walkable_classes():
    m = np.array([[1, 2, 3], [4, 5, 1]], np.uint8)
    assert sdd.walkable_from_mask(m).tolist() == [[1, 1, 0], [0, 0, 1]]


def test_scene_info_with_maps(sdd_data):
    pytest.importorskip("bnsp_pyro.obstacles")
    info = sdd.scene_info("quad_0")
    mask = sdd.read_semantic_mask("quad_0")
    assert info.walkable.shape == mask.shape and info.obstacles.ndim == 2 and info.obstacles.shape[0] > 0
    assert info.image.endswith("quad_0.jpg")


def test_missing_files_raise_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("BNSP_DATA", str(tmp_path))
    with pytest.raises(DataError, match="SDD data folder not found"):
        sdd.load_nsp("test")
    (tmp_path / "sdd").mkdir()
    for call, name in [(lambda: sdd.load_nsp("test"), "test.pickle"),
                       (lambda: sdd.load_trajnet_test(maps=False), "test_trajnet.csv"),
                       (lambda: sdd.read_scales(), "estimated_scales.yaml"),
                       (lambda: sdd.load_trajnet_train(maps=False), "Train/stanford")]:
        with pytest.raises(DataError, match=name) as err:
            call()
        assert "\n" not in str(err.value)
    with pytest.raises(DataError, match="unknown SDD spec"):
        sdd.load_split("foo", "test")


def test_malformed_train_file(tmp_path):
    p = tmp_path / "bad_0.txt"
    p.write_text("0 1 0.0 0.0\n12 1 0.1 0.0\n")
    with pytest.raises(DataError, match="multiple of the 20-row block"):
        sdd.read_trajnet_train_file(p)
