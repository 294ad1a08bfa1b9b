"""Metrics against hand-computed answers."""
from __future__ import annotations

import math

import pytest
import torch

from bnsp_pyro import metrics
from bnsp_pyro.metrics import ade_fde, collision_rate


def _along_x(errors):
    """[N, K, F, 2] predictions whose error to a zero truth is ``errors`` [N, K, F] along x."""
    e = torch.tensor(errors, dtype=torch.float32)
    return torch.stack([e, torch.zeros_like(e)], -1)


def test_best_of_k_minimises_ade_and_fde_separately():
    # agent 0: k0 errors (0, 3) -> ADE 1.5 FDE 3; k1 errors (2, 2) -> ADE 2 FDE 2
    # agent 1: k0 errors (1, 1) -> ADE 1 FDE 1;   k1 errors (4, 0) -> ADE 2 FDE 0
    pred = _along_x([[[0, 3], [2, 2]], [[1, 1], [4, 0]]])  # [N=2, K=2, F=2, 2]
    gt = torch.zeros(2, 2, 2)
    m = ade_fde(pred, gt)
    assert m["ade_per_agent"].tolist() == [1.5, 1.0]
    assert m["fde_per_agent"].tolist() == [2.0, 0.0]  # not 3 and 1: FDE picks its own best sample
    assert m["best_ade_k"].tolist() == [0, 0] and m["best_fde_k"].tolist() == [1, 1]
    assert float(m["ade"]) == pytest.approx(1.25) and float(m["fde"]) == pytest.approx(1.0)
    assert float(m["ade_mean"]) == pytest.approx((1.75 + 1.5) / 2)
    assert float(m["fde_mean"]) == pytest.approx((2.5 + 0.5) / 2)
    assert m["ade_mean_per_agent"].shape == (2,)


def test_ade_fde_is_euclidean_and_k1_mean_equals_best():
    pred = torch.tensor([[[[3.0, 4.0], [6.0, 8.0]]]])  # [1, 1, 2, 2]
    gt = torch.zeros(1, 2, 2)
    m = ade_fde(pred, gt)
    assert float(m["ade"]) == pytest.approx(7.5) and float(m["fde"]) == pytest.approx(10.0)
    assert float(m["ade_mean"]) == float(m["ade"]) and float(m["fde_mean"]) == float(m["fde"])


def test_ade_fde_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="expected"):
        ade_fde(torch.zeros(3, 2, 12, 2), torch.zeros(4, 12, 2))


def _hand_windows():
    """3 windows, 4 agent slots, F = 3 steps; radius 0.2 -> collision below 0.4."""
    far = 100.0
    traj = torch.full((3, 4, 3, 2), far)
    for a in range(4):
        traj[:, a, :, 1] = 10.0 * a  # padding default: agents far apart
    # window 0: a0 static at 0; a1 passes at 0.3 from it at step 1 only; a2 far away -> 1 of 3 pairs
    traj[0, 0] = 0.0
    traj[0, 1] = torch.tensor([[5.0, 0.0], [0.3, 0.0], [5.0, 0.0]])
    traj[0, 2] = torch.tensor([[20.0, 0.0]] * 3)
    traj[0, 3] = 0.0  # padding sitting on a0: must not count
    # window 1: a single valid agent -> no pairs, excluded from the mean
    traj[1, 0] = 0.0
    traj[1, 1] = 0.0  # padding
    # window 2: two agents exactly 0.4 apart (= 2r, not below it) -> no collision
    traj[2, 0] = 0.0
    traj[2, 1] = torch.tensor([[0.4, 0.0]] * 3)
    valid = torch.tensor([[1, 1, 1, 0], [1, 0, 0, 0], [1, 1, 0, 0]], dtype=torch.bool)
    return traj, valid


def test_collision_rate_hand_built_windows():
    traj, valid = _hand_windows()
    c = collision_rate(traj, valid, radius=0.2)
    assert c["pairs"].tolist() == [3, 0, 1]
    assert c["collisions"].tolist() == [1, 0, 0]
    pw = c["per_window"]
    assert pw[0].item() == pytest.approx(1 / 3) and math.isnan(pw[1].item()) and pw[2].item() == 0.0
    assert c["num_windows"] == 2
    assert float(c["rate"]) == pytest.approx((1 / 3 + 0.0) / 2)
    # a larger radius makes window 2's pair collide
    assert collision_rate(traj, valid, radius=0.25)["collisions"].tolist() == [1, 0, 1]


def test_collision_rate_of_the_pairs_apart_at_the_start_leaves_out_those_already_overlapping():
    """With the first step as the last observation every pair starts apart (window 2's exactly 2 r apart, which
    counts as apart) and the rates are the plain ones. Made to start on top of a0, window 0's colliding pair (0, 1)
    is left out and the window's two other pairs remain. A split whose every pair starts overlapping has no rate."""
    traj, valid = _hand_windows()
    start = traj[:, :, 0].clone()  # [W, A, 2]
    c = collision_rate(traj, valid, radius=0.2, start=start)
    assert c["pairs"].tolist() == [3, 0, 1] and c["collisions"].tolist() == [1, 0, 0]
    assert float(c["rate"]) == pytest.approx(float(collision_rate(traj, valid, radius=0.2)["rate"]))
    start[0, 1] = start[0, 0]  # pair (0, 1) already overlapping at the start
    c = collision_rate(traj, valid, 0.2, start=start)
    assert c["pairs"].tolist() == [2, 0, 1] and c["collisions"].tolist() == [0, 0, 0]
    assert c["num_windows"] == 2 and float(c["rate"]) == 0.0
    c = collision_rate(traj, valid, 0.2, start=torch.zeros(3, 4, 2))
    assert c["num_windows"] == 0 and math.isnan(float(c["rate"]))
    with pytest.raises(ValueError, match="start"):
        collision_rate(traj, valid, 0.2, start=torch.zeros(3, 2))


def test_collision_rate_leading_sample_dims():
    traj, valid = _hand_windows()
    apart = traj.clone()
    apart[0, 1, 1] = torch.tensor([5.0, 0.0])  # sample 1: nobody collides
    both = torch.stack([traj, apart])  # [K=2, W, A, F, 2]
    c = collision_rate(both, valid, 0.2)
    assert c["per_window"].shape == (2, 3) and c["collisions"][:, 0].tolist() == [1, 0]
    assert float(c["rate"]) == pytest.approx((1 / 3 + 0 + 0 + 0) / 4)


def test_collision_rate_no_pairs_is_nan():
    c = collision_rate(torch.zeros(2, 3, 4, 2), torch.tensor([[1, 0, 0], [0, 0, 0]], dtype=torch.bool), 0.2)
    assert c["num_windows"] == 0 and math.isnan(float(c["rate"]))


def test_collision_rate_chunked_equals_brute_force(monkeypatch):
    g = torch.Generator().manual_seed(0)
    traj = torch.rand(3, 5, 6, 4, 2, generator=g) * 3  # [K, W, A, F, 2]
    valid = torch.rand(5, 6, generator=g) > 0.3
    d = (traj[:, :, :, None] - traj[:, :, None]).norm(dim=-1)  # [K, W, A, A, F]
    hit = (d < 0.8).any(-1) & valid[:, :, None] & valid[:, None, :]
    hit = hit & torch.ones(6, 6, dtype=torch.bool).triu(1)
    want = hit.sum((-1, -2))  # [K, W]
    monkeypatch.setattr(metrics, "_CHUNK_ELEMS", 40)  # force many small chunks
    c = collision_rate(traj, valid, 0.4)
    assert torch.equal(c["collisions"], want)


def test_cluster_bootstrap_se_is_the_standard_error_and_resamples_whole_windows():
    """Known answers: for independent rows the bootstrap standard error of a mean is sd / sqrt(N); rows that
    share a window move together, so copying every row twice into its window leaves the standard error of
    the windows, not one sqrt(2) smaller; seeded; fewer than two windows give NaN."""
    import numpy as np

    g = np.random.default_rng(0)
    x = g.normal(size=(400, 2)) * np.array([1.0, 3.0])
    se = metrics.cluster_bootstrap_se(x, None, reps=4000)
    expect = x.std(0, ddof=1) / np.sqrt(400)
    np.testing.assert_allclose(se, expect, rtol=0.08)
    twice = metrics.cluster_bootstrap_se(np.repeat(x, 2, 0), np.repeat(np.arange(400), 2), reps=4000)
    np.testing.assert_allclose(twice, expect, rtol=0.08)
    as_rows = metrics.cluster_bootstrap_se(np.repeat(x, 2, 0), None, reps=4000)  # wrongly independent rows
    np.testing.assert_allclose(as_rows, expect / np.sqrt(2), rtol=0.08)
    np.testing.assert_array_equal(metrics.cluster_bootstrap_se(x[:, 0], None, reps=500),
                                  metrics.cluster_bootstrap_se(x[:, 0], None, reps=500))
    assert metrics.cluster_bootstrap_se(x[:, 0], None).shape == ()
    # windows of unequal size: the agent-weighted mean, whose replicates use each drawn window's rows
    y = np.array([0.0, 0.0, 0.0, 10.0])
    se_y = metrics.cluster_bootstrap_se(y, np.array([0, 0, 0, 1]), reps=4000)
    # two windows (3 rows of 0, 1 row of 10): replicate means 0 (p 1/4), 2.5 (p 1/2) or 10 (p 1/4)
    vals, p = np.array([0.0, 2.5, 10.0]), np.array([0.25, 0.5, 0.25])
    assert abs(float(se_y) - np.sqrt((p * (vals - (p * vals).sum()) ** 2).sum())) < 0.25
    assert np.isnan(metrics.cluster_bootstrap_se(y, np.zeros(4, dtype=int)))
