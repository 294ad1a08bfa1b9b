"""predictions.npz: exact keys, dtypes and shapes; round trip; bad files; the from_windows helper."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from bnsp_pyro.data.batch import SceneInfo
from bnsp_pyro.data.tracks import tracks_from_arrays
from bnsp_pyro.data.transforms import Scale
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.errors import DataError
from bnsp_pyro.predictions import KEYS, from_windows, load_predictions, model_to_world, save_predictions

META = {"units": "m", "goals": "model", "neighbours": "predicted", "selection": "best-of-k", "run_id": "test"}


def _arrays(n=5, k=3, seed=0):
    g = np.random.default_rng(seed)
    return {"pred": g.normal(size=(n, k, 12, 2)), "obs": g.normal(size=(n, 8, 2)), "gt": g.normal(size=(n, 12, 2)),
            "scene": ["biwi_eth"] * 3 + ["students001"] * (n - 3), "frame": np.arange(n) * 10,
            "agent_id": np.arange(n) + 100}


def test_round_trip_exact_layout(tmp_path):
    a = _arrays()
    path = save_predictions(tmp_path / "run" / "predictions.npz", **a, meta=META)
    assert os.listdir(path.parent) == ["predictions.npz"]  # no temporary file left behind
    with np.load(path, allow_pickle=False) as z:  # what an outside checker sees
        assert sorted(z.files) == sorted(KEYS)
        assert z["pred"].dtype == np.float32 and z["pred"].shape == (5, 3, 12, 2)
        assert z["obs"].dtype == np.float32 and z["obs"].shape == (5, 8, 2)
        assert z["gt"].dtype == np.float32 and z["gt"].shape == (5, 12, 2)
        assert z["scene"].dtype.kind == "U" and z["scene"].shape == (5,)
        assert z["frame"].dtype == np.int64 and z["agent_id"].dtype == np.int64
        assert z["meta"].dtype.kind == "U" and z["meta"].shape == ()
        meta = json.loads(str(z["meta"]))
    assert meta["K"] == 3 and meta["units"] == "m" and meta["goals"] == "model"
    p = load_predictions(path)
    np.testing.assert_array_equal(p.pred, a["pred"].astype(np.float32))
    np.testing.assert_array_equal(p.gt, a["gt"].astype(np.float32))
    assert p.scene.tolist() == a["scene"] and p.frame.tolist() == a["frame"].tolist()
    assert p.agent_id.tolist() == a["agent_id"].tolist() and p.meta == meta
    assert len(p) == 5 and p.num_samples == 3 and not p.is_oracle()


def test_save_accepts_tensors_and_flags_oracle(tmp_path):
    a = {k: torch.as_tensor(v) if not isinstance(v, list) else v for k, v in _arrays().items()}
    path = save_predictions(tmp_path / "p.npz", **a, meta=dict(META, goals="oracle"))
    assert load_predictions(path).is_oracle()


@pytest.mark.parametrize("bad_meta, match", [
    ({k: v for k, v in META.items() if k != "selection"}, "lacks"),
    (dict(META, goals="magic"), "goals"),
    (dict(META, K=7), "K"),
])
def test_save_rejects_bad_meta(tmp_path, bad_meta, match):
    with pytest.raises(ValueError, match=match):
        save_predictions(tmp_path / "p.npz", **_arrays(), meta=bad_meta)


def test_save_rejects_bad_shapes(tmp_path):
    a = _arrays()
    a["gt"] = a["gt"][:, :8]
    with pytest.raises(ValueError, match="'gt' has shape"):
        save_predictions(tmp_path / "p.npz", **a, meta=META)
    assert not os.listdir(tmp_path)


def _raw(path, **over):
    a = _arrays()
    arr = {"pred": a["pred"].astype(np.float32), "obs": a["obs"].astype(np.float32),
           "gt": a["gt"].astype(np.float32), "scene": np.array(a["scene"]), "frame": a["frame"].astype(np.int64),
           "agent_id": a["agent_id"].astype(np.int64), "meta": np.array(json.dumps(dict(META, K=3)))}
    arr.update(over)
    arr = {k: v for k, v in arr.items() if v is not None}
    np.savez(path, **arr)
    return path


@pytest.mark.parametrize("over, match", [
    ({"gt": None}, "missing keys"),
    ({"extra": np.zeros(3)}, "unexpected keys"),
    ({"pred": np.zeros((5, 3, 12, 2))}, "'pred' has dtype float64"),
    ({"frame": np.zeros(5, np.int32)}, "'frame' has dtype int32"),
    ({"obs": np.zeros((5, 7, 2), np.float32)}, "'obs' has shape"),
    ({"pred": np.zeros((5, 3, 8, 2), np.float32)}, "'pred' has shape"),
    ({"pred": np.full((5, 3, 12, 2), np.nan, np.float32)}, "NaN"),
    ({"scene": np.array(["a"] * 5, dtype=object)}, "not a predictions .npz"),
    ({"meta": np.array("{not json")}, "not valid JSON"),
    ({"meta": np.array(json.dumps(dict(META, K=4)))}, "meta K = 4"),
])
def test_bad_npz_gives_one_line_data_error(tmp_path, over, match):
    path = _raw(tmp_path / "bad.npz", **over)
    with pytest.raises(DataError, match=match) as err:
        load_predictions(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and "\n" not in msg


@pytest.mark.parametrize("content", [b"hello, not an archive\n", b"PK\x03\x04 truncated zip"])
def test_not_an_npz(tmp_path, content):
    path = tmp_path / "predictions.npz"
    path.write_bytes(content)
    with pytest.raises(DataError, match="predictions.npz"):
        load_predictions(path)


def test_missing_file_and_npy(tmp_path):
    with pytest.raises(DataError, match="no such file"):
        load_predictions(tmp_path / "nope.npz")
    np.save(tmp_path / "x.npy", np.zeros(3))
    with pytest.raises(DataError, match="single .npy"):
        load_predictions(tmp_path / "x.npy")


def _windows():
    """20 frames (step 10) of 3 walkers (ids 7, 8, 9) plus id 5, who leaves at frame 150 (not scored)."""
    t = np.arange(20)
    rows = []
    for aid, (x0, vx) in {7: (0.0, 0.5), 8: (1.0, -0.2), 9: (3.0, 0.1)}.items():
        rows += [(10 * s, aid, x0 + vx * s, 0.1 * aid) for s in t]
    rows += [(10 * s, 5, -2.0, 0.3 * s) for s in t[:16]]
    f, a, x, y = map(np.array, zip(*rows))
    tracks = tracks_from_arrays("toy", f + 100, a, np.stack([x, y], 1), frame_step=10)
    return make_windows(tracks, SceneInfo("toy", Scale(40.0)))


def test_from_windows_selects_scored_agents(tmp_path):
    w = _windows()
    assert len(w) == 1 and w.num_scored == 3 and int(w.rolled.sum()) == 4
    K = 2
    pred = w.world[:, :, None, 8:] + torch.arange(K, dtype=torch.float32)[:, None, None]  # [W, A, K, F, 2]
    arr = from_windows(w, pred)
    assert arr["pred"].shape == (3, K, 12, 2) and arr["obs"].shape == (3, 8, 2)
    assert sorted(arr["agent_id"].tolist()) == [7, 8, 9]
    assert arr["frame"].tolist() == [100] * 3 and arr["scene"] == ["toy"] * 3
    torch.testing.assert_close(arr["pred"][:, 0], arr["gt"])
    # the [K, W, A, F, 2] layout gives the same rows
    arr2 = from_windows(w, pred.permute(2, 0, 1, 3, 4))
    torch.testing.assert_close(arr2["pred"], arr["pred"])
    # a [W, A, F, 2] prediction is K = 1
    assert from_windows(w, w.world[:, :, 8:])["pred"].shape == (3, 1, 12, 2)
    with pytest.raises(ValueError, match="neither"):
        from_windows(w, torch.zeros(3, 3, 2, 12, 2))
    p = load_predictions(save_predictions(tmp_path / "p.npz", **arr, meta=META))
    np.testing.assert_allclose(p.obs, w.world[w.scored][:, :8].numpy())


def test_model_to_world_inverts_the_scene_transform():
    w = _windows()
    fut_px = w.pos[:, :, None, 8:].expand(-1, -1, 3, -1, -1)  # [W, A, K, F, 2] model units
    world = model_to_world(w, fut_px)
    torch.testing.assert_close(world[:, :, 0], w.world[:, :, 8:], atol=1e-5, rtol=0)
    kwa = model_to_world(w, fut_px.permute(2, 0, 1, 3, 4), window_dim=1)
    torch.testing.assert_close(kwa.permute(1, 2, 0, 3, 4), world)


def test_evaluate_reports_calibration_of_a_known_gaussian_predictive(tmp_path):
    """The truth and the K samples come from the same Gaussian: coverage equals the nominal level within
    sampling error, the KDE NLL is near the Gaussian's entropy, and K = 1 gives NaN (not a number)."""
    from inference.evaluate import evaluate_predictions

    g = np.random.default_rng(3)
    n, k = 400, 200
    centre = g.normal(size=(n, 1, 12, 2)) * 5
    a = {"pred": centre + g.normal(size=(n, k, 12, 2)), "obs": g.normal(size=(n, 8, 2)),
         "gt": centre[:, 0] + g.normal(size=(n, 12, 2)), "scene": ["a"] * (n // 2) + ["b"] * (n // 2),
         "frame": np.arange(n) * 10, "agent_id": np.arange(n)}
    r = evaluate_predictions(load_predictions(save_predictions(tmp_path / "p.npz", **a, meta=META)))
    se = np.sqrt(0.05 * 0.95 / (n * 12)) * 3  # ~3 sd of the 95% coverage estimate (steps correlate little here)
    for row in [*r["scenes"], r["all"]]:
        for q in (50, 80, 95):
            assert abs(row[f"cov{q}"] - q / 100) < max(se, 0.02) * (2 if row["scene"] != "all" else 1), (row, q)
    entropy = np.log(2 * np.pi * np.e)  # 2-D standard normal, nats
    assert abs(r["all"]["nll_kde"] - entropy) < 0.15
    # an overconfident predictive (samples 3x too narrow) under-covers
    b = dict(a, pred=centre + g.normal(size=(n, k, 12, 2)) / 3)
    r = evaluate_predictions(load_predictions(save_predictions(tmp_path / "q.npz", **b, meta=META)))
    assert r["all"]["cov95"] < 0.5
    one = dict(a, pred=a["pred"][:, :1])
    r = evaluate_predictions(load_predictions(save_predictions(tmp_path / "k1.npz", **one, meta=META)))
    assert np.isnan(r["all"]["cov95"]) and np.isnan(r["all"]["nll_kde"])


def test_collision_rate_and_cov95_carry_the_binomial_standard_error_of_their_blocks(tmp_path):
    """400 consecutive windows of two agents, 20 blocks of 20 windows (one window span each). In a quarter of the
    blocks the two walk on top of each other in every sample (window rate 1, else 0), and in 40% of them both truths
    lie at their samples' mean (covered, else far outside). Windows of one block share their outcome, as overlapping
    windows share their people, so the standard errors are the binomial ones over the blocks, sqrt(f (1 - f) / 20)
    (to within the bootstrap's noise), not sqrt(f (1 - f) / 400) as if every window were independent."""
    from inference.evaluate import block_ids, evaluate_predictions

    g = np.random.default_rng(3)
    G, K, B = 400, 8, 20
    blk = np.arange(G) // (G // B)
    collide, covered = blk % 4 == 0, blk % 5 < 2
    base = np.cumsum(np.full((G, 12, 2), 0.4), 1)  # [G, F, 2] a straight walk
    second = base + np.where(collide, 0.0, 5.0)[:, None, None]  # on top of the first, or 5 m away
    walks = np.stack([base, second], 1)  # [G, 2, F, 2]
    pred = walks[:, :, None] + g.normal(0, 0.01, (G, 2, K, 12, 2))  # [G, 2, K, F, 2] (discs of 0.2 m overlap)
    centre = pred.mean(2)
    gt = np.where(covered[:, None, None, None], centre, centre + 50.0)
    a = {"pred": pred.reshape(2 * G, K, 12, 2), "obs": np.zeros((2 * G, 8, 2)), "gt": gt.reshape(2 * G, 12, 2),
         "scene": ["biwi_eth"] * (2 * G), "frame": np.repeat(np.arange(G) * 10, 2), "agent_id": np.tile([1, 2], G)}
    pa = load_predictions(save_predictions(tmp_path / "c.npz", **a, meta=META))
    np.testing.assert_array_equal(block_ids(pa), np.repeat(blk, 2))  # frame step 10: blocks of 200 frames
    r = evaluate_predictions(pa)["all"]
    assert r["collision"] == pytest.approx(0.25) and r["cov95"] == pytest.approx(0.4)
    assert r["collision_se"] == pytest.approx(np.sqrt(0.25 * 0.75 / B), rel=0.1)
    assert r["cov95_se"] == pytest.approx(np.sqrt(0.4 * 0.6 / B), rel=0.1)


def test_blocks_are_per_scene_file_and_one_window_span_long(tmp_path):
    """Windows one span (20 steps) apart or more never share a block; those of another scene file never do; rows of
    one window always do; a file without frame ids gives every row its own block."""
    from inference.evaluate import block_ids

    a = _arrays(n=11, k=3)
    a["frame"] = np.array([0, 0, 10, 190, 200, 390, 400, 0, 12, 240, 252])
    a["scene"] = ["biwi_eth"] * 7 + ["coupa_0"] * 4  # frame steps 10 and 12 (the smallest gaps)
    a["agent_id"] = np.arange(11)
    b = block_ids(load_predictions(save_predictions(tmp_path / "b.npz", **a, meta=META)))
    assert b[0] == b[1] == b[2] == b[3] and b[4] == b[5] and len({b[0], b[4], b[6]}) == 3
    assert b[7] == b[8] and b[9] == b[10] and b[8] != b[9] and not {b[7], b[9]} & {b[0], b[4], b[6]}
    a["frame"] = np.full(11, -1)
    nofr = load_predictions(save_predictions(tmp_path / "n.npz", **a, meta=META))
    np.testing.assert_array_equal(block_ids(nofr), np.arange(11))


def test_evaluate_standard_errors_and_the_paired_difference_of_two_forecasts(tmp_path):
    """Each row carries block-bootstrap standard errors; a forecast paired with itself differs by exactly 0
    (whatever the row order of the second file), one whose errors are all 1.5 times as large is worse by
    half the best-of-K ADE, and files of other rows cannot be paired (one-line DataError)."""
    from bnsp_pyro.errors import DataError
    from inference.evaluate import average_over_files, evaluate_predictions, paired_difference

    a = _arrays(n=40, k=4, seed=1)
    a["frame"] = np.repeat(np.arange(10) * 10 + (np.arange(10) >= 5) * 1000, 4)  # 10 windows of 4 agents, 2 blocks
    a["scene"] = ["biwi_eth"] * 40
    pa = load_predictions(save_predictions(tmp_path / "a.npz", **a, meta=META))
    r = evaluate_predictions(pa)
    assert r["all"]["ade_se"] > 0 and r["all"]["fde_se"] > 0
    avg = average_over_files([r, r])
    assert abs(avg["ade_se"] - r["all"]["ade_se"] / np.sqrt(2)) < 1e-12
    perm = np.random.default_rng(0).permutation(40)
    b = {k: (np.asarray(v)[perm] if k != "scene" else [v[i] for i in perm]) for k, v in a.items()}
    pb = load_predictions(save_predictions(tmp_path / "b.npz", **b, meta=META))
    d = paired_difference(pa, pb)
    assert d == {"ade": 0.0, "fde": 0.0, "ade_se": 0.0, "fde_se": 0.0, "agents": 40}
    # every sample of every agent 1.5 times as far from the truth
    worse = dict(a, pred=a["gt"][:, None] + (a["pred"] - a["gt"][:, None]) * 1.5)
    pw = load_predictions(save_predictions(tmp_path / "w.npz", **worse, meta=META))
    d = paired_difference(pw, pa)
    assert d["ade"] > 0 and d["fde"] > 0 and d["ade_se"] > 0
    assert abs(d["ade"] - 0.5 * r["all"]["ade"]) < 1e-6  # the best-of-K ADE scales with the errors
    other = dict(a, agent_id=a["agent_id"] + 1000)
    po = load_predictions(save_predictions(tmp_path / "o.npz", **other, meta=META))
    with pytest.raises(DataError, match="not the same rows"):
        paired_difference(pa, po)
