"""The synthetic crowd: deterministic by seed, windows, empirical speed and coefficient statistics."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.data.synthetic import (TRUE_PARAMETERS, SyntheticConfig, plaza_mask, simulate,
                                      simulate_record, split_config, synthetic_split)

SMALL = SyntheticConfig(seed=7, duration_s=40.0)


@pytest.fixture(scope="module")
def record():
    return simulate_record(SMALL)


def test_deterministic_by_seed(record):
    again = simulate_record(SMALL)
    assert np.array_equal(record.agent_id, again.agent_id)
    assert np.array_equal(record.xy_px, again.xy_px)
    other = simulate_record(replace(SMALL, seed=8))
    assert other.xy_px.shape != record.xy_px.shape or not np.allclose(other.xy_px, record.xy_px)


def test_empirical_speed_and_coefficients(record):
    ppm = SMALL.px_per_m
    speed = np.median(record.speed_px) / ppm
    assert 1.0 < speed < 1.45  # preferred 1.2-1.4 m/s, slowed a little by interactions
    kg, kc = record.k_goal, record.k_col
    assert abs(kg.mean() - TRUE_PARAMETERS["k_goal"]["mean"]) < 4 * kg.std() / np.sqrt(kg.size) + 1e-3
    assert abs(kg.std() / TRUE_PARAMETERS["k_goal"]["sd"] - 1) < 0.1
    assert kc.size > 100
    assert abs(kc.mean() - TRUE_PARAMETERS["k_col"]["mean"]) < 4 * kc.std() / np.sqrt(kc.size)
    assert abs(kc.std() / TRUE_PARAMETERS["k_col"]["sd"] - 1) < 0.15
    # agents almost never stand inside obstacles
    walk = record.walkable
    ij = np.clip(np.round(record.xy_px).astype(int), 0, walk.shape[0] - 1)
    assert walk[ij[:, 1], ij[:, 0]].mean() > 0.98


def test_simulate_packages_tracks_and_scene():
    tracks, info = simulate(SMALL, "val")
    assert tracks.name == info.name == "synthetic_val" and tracks.frame_step == 10 and tracks.unit == "m"
    assert info.unit == "m" and info.collision_radius == 0.2 and info.walkable.dtype == np.uint8
    assert info.obstacles.dtype == np.float32 and len(info.obstacles) > 0
    np.testing.assert_allclose(info.transform.to_model(tracks.xy[:3]), tracks.xy[:3] * SMALL.px_per_m)
    assert tracks.xy.min() > -2 and tracks.xy.max() < SMALL.plaza_m + 2
    assert plaza_mask(SMALL).mean() > 0.9


def test_split_windows():
    w = synthetic_split("val")
    assert len(w) > 0 and w.num_scored > 100 and w.scenes[0].name == "synthetic_val"
    assert w.pos.shape[-2:] == (20, 2) and w.rolled.any(1).all()
    # model units are px: typical step length ~ 1.3 m/s * 0.4 s * 40 px/m ~ 21 px
    steps = (w.pos[:, :, 1:H_OBS] - w.pos[:, :, :H_OBS - 1]).norm(dim=-1)[w.scored]
    assert 15 < steps.median() < 25
    assert split_config("train").seed != split_config("test").seed
    with pytest.raises(ValueError):
        split_config("dev")


def test_recovery_crowd_follows_the_models_goal_form_exactly():
    """On the recovery crowd (countdown goal form, no position noise), with the simulator's destinations
    and arrival steps as goals, the model's goal force reproduces the simulated step: with the true
    k_goal and no other force or noise the one-step prediction equals the simulation."""
    from dataclasses import replace

    from bnsp_pyro import physics
    from bnsp_pyro.data.batch import DT, H_OBS
    from bnsp_pyro.data.synthetic import RECOVERY, destination_goals, simulate, simulate_record, split_config
    from bnsp_pyro.data.windows import make_windows

    # goal force only, constant k_goal: k_col = k_env = 0, no noise
    cfg = replace(split_config("train", RECOVERY), k_goal_sd=0.0, k_col_mean=0.0, k_col_sd=0.0, k_col_family="normal", k_env=0.0,
                  accel_noise_sd=0.0, duration_s=40.0)
    rec = simulate_record(cfg)
    tracks, info = simulate(cfg)
    win = make_windows(tracks, info)
    goal, steps = destination_goals(win, rec)
    assert goal.shape == win.pos.shape[:2] + (2,) and (steps >= 1).all()
    p, v = win.pos[:, :, H_OBS - 1], (win.pos[:, :, H_OBS - 1] - win.pos[:, :, H_OBS - 2]) / DT
    force = cfg.k_goal_mean * physics.goal_direction(p, v, goal, steps, DT)
    p1, _, _ = physics.step(p, v, force, DT)
    ok = win.scored
    torch.testing.assert_close(p1[ok], win.pos[:, :, H_OBS][ok], atol=2e-3, rtol=0)
    # destinations are the simulated ones, and every agent walks towards its own
    assert np.isfinite(rec.dest_px).all() and rec.arrive_step.shape[0] == rec.dest_px.shape[0]
    d_before = (goal - win.pos[:, :, 0]).norm(dim=-1)[ok]
    d_after = (goal - win.pos[:, :, -1]).norm(dim=-1)[ok]
    assert (d_after < d_before).float().mean() > 0.95
