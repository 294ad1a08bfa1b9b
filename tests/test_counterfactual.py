"""Counterfactual explanations (inference.counterfactual): common random numbers, removals, attribution.

An untrained BNSP with the default networks on synthetic windows: the properties below hold for any weights.
"""
from __future__ import annotations

import dataclasses

import pyro
import pytest
import torch

from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.data.synthetic import synthetic_split
from bnsp_pyro.obstacles import grid_for_scenes
from inference.counterfactual import (ENVIRONMENT, counterfactual, draw_noise, faithfulness, neighbour_forces,
                                      rollout_copies, window_px_per_m)
from bnsp_pyro.physics import PhysicsConfig
from models.bnsp import BNSP, BNSPConfig

K = 4
CHOSEN = {"goal_gain": 1.0, "velocity_steps": 1}
pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")


@pytest.fixture(scope="module")
def scene():
    """A model whose collision net pushes (k_col at its prior mean, 1 m/s^2), and a crowded synthetic test window."""
    pyro.set_rng_seed(0)
    model = BNSP().eval()
    win = synthetic_split("test")
    grid = grid_for_scenes(win.scenes, model.cfg.physics)
    w = int(torch.argmax(win.rolled.sum(1)))
    one = win.index([w])
    assert one.num_agents >= 4
    goals = one.pos[:, :, -1].expand(K, 1, one.num_agents, 2).clone()  # true endpoints: fixed goals
    return model, win, grid, w, one, goals


def test_copies_of_the_factual_scene_are_identical_and_seeded(scene):
    model, _, grid, _, one, goals = scene
    noise = draw_noise(K, one.num_agents, model.cfg.cvae.z_dim, seed=3)
    px, _ = rollout_copies(model, one, grid, goals, [None, None, None], noise, CHOSEN)
    assert px.shape == (K, 3, one.num_agents, 12, 2)
    assert torch.equal(px[:, 0], px[:, 1]) and torch.equal(px[:, 0], px[:, 2])  # common random numbers
    again, _ = rollout_copies(model, one, grid, goals, [None], noise, CHOSEN)
    assert torch.equal(again[:, 0], px[:, 0])
    other, _ = rollout_copies(model, one, grid, goals, [None], draw_noise(K, one.num_agents, 16, seed=4), CHOSEN)
    assert not torch.equal(other[:, 0], px[:, 0])


def test_removing_an_agent_nobody_feels_changes_nobody(scene):
    """An agent moved far from the crowd is nobody's neighbour: removing it leaves every forecast unchanged,
    sample for sample; removing a near neighbour changes hers."""
    model, _, grid, _, one, goals = scene
    far = one.num_agents - 1
    pos = one.pos.clone()
    pos[0, far] += 5000.0
    moved = type(one)(**{**one.__dict__, "pos": pos})
    g = goals.clone()
    g[:, 0, far] += 5000.0
    noise = draw_noise(K, one.num_agents, model.cfg.cvae.z_dim, seed=0)
    px, rec = rollout_copies(model, moved, grid, g, [None, far], noise, CHOSEN)
    forces = neighbour_forces(rec, window_px_per_m(grid, moved))
    assert (forces[..., far] == 0).all()  # nobody's neighbour
    keep = [a for a in range(one.num_agents) if a != far]
    assert torch.equal(px[:, 0, keep], px[:, 1, keep])
    # a neighbour that does push: the agent with the largest force on agent 0
    j = int(forces[:, :, 0].abs().mean((0, 1)).argmax())
    assert j != 0 and float(forces[:, :, 0, j].abs().mean()) > 0
    px2, _ = rollout_copies(model, moved, grid, g, [None, j], noise, CHOSEN)
    assert not torch.equal(px2[:, 0, 0], px2[:, 1, 0])


def test_pair_forces_add_up_to_the_recorded_collision_force(scene):
    """sum_j f_ij r_ij / |r_ij| over the attributed pair forces is the rollout's own F_col, every sample and step.

    At the paper's current distance (``anticipation_s`` 0), where the direction is the positions' own; the
    anticipated case is the same record (``col_decay``), checked against the physics in tests/test_physics.py."""
    _, _, grid, _, one, goals = scene
    pyro.set_rng_seed(0)
    model = BNSP(BNSPConfig(physics=dataclasses.replace(PhysicsConfig(), anticipation_s=0.0))).eval()
    noise = draw_noise(K, one.num_agents, model.cfg.cvae.z_dim, seed=1)
    px, rec = rollout_copies(model, one, grid, goals, [None], noise, CHOSEN)
    f = neighbour_forces(rec, window_px_per_m(grid, one))  # [K, F, A, A]
    A = one.num_agents
    before = torch.cat([one.pos[0, :, H_OBS - 1].expand(K, 1, A, 2), px[:, 0, :, :-1].transpose(1, 2)], 1)
    r = before[:, :, :, None] - before[:, :, None, :]  # [K, F, A, A, 2]
    unit = r / r.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    total = (f[..., None] * unit).sum(-2)  # [K, F, A, 2]
    recorded = torch.stack([x[:, 0] for x in rec["F_col"]], 1)  # [K, F, A, 2]
    valid = one.rolled[0]
    torch.testing.assert_close(total[:, :, valid], recorded[:, :, valid], atol=1e-3, rtol=1e-3)
    assert float(recorded[:, :, valid].abs().max()) > 0.1  # there is a collision force to check


def test_counterfactual_of_one_pedestrian(scene):
    model, win, grid, w, one, goals = scene
    cf = counterfactual(model, win, grid, w, 0, goals, CHOSEN, seed=0)
    assert cf.factual.shape == (K, 12, 2) and cf.counterfactual.shape == (K, 12, 2)
    assert cf.removed in one.agent_id[0].tolist() and cf.removed != int(one.agent_id[0, 0])
    assert cf.shift > 0 and cf.attribution is not None and cf.attribution_band[0] <= cf.attribution_band[1]
    assert cf.removed_history.shape == (H_OBS, 2)
    env = counterfactual(model, win, grid, w, 0, goals, CHOSEN, remove=ENVIRONMENT, seed=0)
    assert env.removed == ENVIRONMENT and env.attribution is None
    assert torch.equal(env.factual, cf.factual)  # the same factual samples
    with pytest.raises(ValueError, match="not the agent herself"):
        counterfactual(model, win, grid, w, 0, goals, CHOSEN, remove=0)


def test_environment_removal_zeroes_the_obstacle_force(scene):
    model, _, grid, _, one, goals = scene
    noise = draw_noise(K, one.num_agents, model.cfg.cvae.z_dim, seed=2)
    _, rec = rollout_copies(model, one, grid, goals, [None], noise, CHOSEN, environment=False)
    assert all(float(x.abs().max()) == 0 for x in rec["F_env"])


def test_faithfulness_counts_every_scored_agent(scene):
    model, win, grid, _, _, _ = scene
    sub = win.index(torch.arange(3))
    goals = sub.pos[:, :, -1].expand(K, *sub.pos.shape[:2], 2).clone()
    res = faithfulness(model, sub, grid, goals, CHOSEN, seed=0)
    assert res["agents"] + res["agents_without_two_neighbours"] == int(sub.scored.sum())
    if res["agents"]:
        assert 0.0 <= res["top_moves_more"] <= 1.0 and res["shift_top"] >= 0 and res["shift_random"] >= 0
