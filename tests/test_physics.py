"""Physics (eqs. f_att, repulsion, f_env, bnsde) against closed forms and invariances; obstacle grid."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from bnsp_pyro.obstacles import build_obstacle_grid, lookup, obstacle_points
from bnsp_pyro.physics import (DEFAULT_PX_PER_M, PhysicsConfig, collision_directions, environment_direction, gather_neighbours,
                               goal_direction, neighbours, step, total_force)

# The reference neighbour rule (range and field of view only, no personal space); the potential at the current distance
CFG = PhysicsConfig(approaching_only=False, contact_radius_m=0.0, anticipation_s=0.0)
R_COL_PX = CFG.r_col_m * DEFAULT_PX_PER_M  # the default scale, px
SUM = PhysicsConfig(env_reduce="sum")
BOX = PhysicsConfig(env_reduce="mean")  # the reference's obstacle box ahead (the default is the disc all around)
FAST = settings(max_examples=25, deadline=None)


def rot(theta: float) -> torch.Tensor:
    c, s = math.cos(theta), math.sin(theta)
    return torch.tensor([[c, -s], [s, c]])


def forces(pos, vel, goal, k_goal, k_col, k_env, obs, obs_mask, valid, cfg=CFG):
    idx, mask = neighbours(pos, vel, valid, cfg)
    kc = k_col.expand(idx.shape)
    f = total_force(k_goal, goal_direction(pos, vel, goal, 3, cfg.dt), kc,
                    collision_directions(pos, idx, mask, R_COL_PX), k_env,
                    environment_direction(pos, vel, obs, obs_mask, cfg))
    return f, idx, mask


# ---- closed forms ------------------------------------------------------------------------------
def test_pair_forces_equal_and_opposite_with_closed_form():
    pos = torch.tensor([[0.0, 0.0], [30.0, 40.0]])  # distance 50 px
    vel = torch.tensor([[3.0, 4.0], [-3.0, -4.0]])  # facing each other
    idx, mask = neighbours(pos, vel, torch.ones(2, dtype=torch.bool), CFG)
    assert idx.tolist() == [[1], [0]] and mask.all()
    d = collision_directions(pos, idx, mask, R_COL_PX)[:, 0]  # [2, 2]
    torch.testing.assert_close(d[0], -d[1])
    expect = math.exp(-50.0 / R_COL_PX) * torch.tensor([-0.6, -0.8])  # r = p_0 - p_1, unit * decay
    torch.testing.assert_close(d[0], expect)


def test_collision_is_negative_gradient_of_potential():
    pos = torch.tensor([[1.0, 2.0], [20.0, -7.0]], requires_grad=True)
    r = pos[0] - pos[1]
    energy = R_COL_PX * torch.exp(-r.norm() / R_COL_PX)
    (grad,) = torch.autograd.grad(energy, pos)
    idx = torch.tensor([[1], [0]])
    d = collision_directions(pos.detach(), idx, torch.ones(2, 1, dtype=torch.bool), R_COL_PX)
    torch.testing.assert_close(d[0, 0], -grad[0])


def test_no_neighbour_beyond_radius_or_outside_fov():
    pos = torch.tensor([[0.0, 0.0], [101.0, 0.0], [-50.0, 0.0], [50.0, 50.0], [50.0, 20.0]])
    vel = torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    idx, mask = neighbours(pos, vel, torch.ones(5, dtype=torch.bool), CFG)
    got = set(idx[0][mask[0]].tolist())
    # 101 px: beyond radius; behind: outside fov; (50, 50) at 45 deg < 60: inside; (50, 20) inside
    assert got == {3, 4}
    assert idx[0, 0].item() == 4  # nearest first
    # a standing agent (v = 0) sees all directions
    assert set(idx[2][mask[2]].tolist()) == {0}  # (50, 20) is 102 px away
    # masked slots point at the agent itself
    assert (idx[0][~mask[0]] == 0).all()


def test_approaching_rule_keeps_closing_pairs_only():
    """Default rule: j must also be closing in on i, (v_i - v_j) . (p_j - p_i) > 0."""
    cfg = PhysicsConfig(contact_radius_m=0.0)
    assert PhysicsConfig().approaching_only
    pos = torch.tensor([[0.0, 0.0], [30.0, 0.0], [30.0, 10.0], [20.0, -5.0]])
    # 0 walks +x; 1 walks away faster (opening); 2 comes towards 0 (closing); 3 stands ahead (closing, 0 walks on)
    vel = torch.tensor([[40.0, 0.0], [60.0, 0.0], [-40.0, 0.0], [0.0, 0.0]])
    idx, mask = neighbours(pos, vel, torch.ones(4, dtype=torch.bool), cfg)
    assert set(idx[0][mask[0]].tolist()) == {2, 3}
    ref, rmask = neighbours(pos, vel, torch.ones(4, dtype=torch.bool), CFG)
    assert set(ref[0][rmask[0]].tolist()) == {1, 2, 3}


def test_personal_space_counts_anyone_close_in_any_direction():
    """Within contact_radius_m (0.5 m) a neighbour counts behind, beside and walking away; beyond it the rule applies."""
    cfg = PhysicsConfig()
    s = DEFAULT_PX_PER_M
    # 0 walks +x; 1 beside at 0.4 m walking alongside (not closing, outside the field of view); 2 behind at 0.45 m;
    # 3 beside at 0.6 m walking alongside (outside personal space); 4 ahead at 1 m walking away faster
    pos = torch.tensor([[0.0, 0.0], [0.0, 0.4], [-0.45, 0.0], [0.0, -0.6], [1.0, 0.0]]) * s
    vel = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.5, 0.0]]) * s
    idx, mask = neighbours(pos, vel, torch.ones(5, dtype=torch.bool), cfg, px_per_m=s)
    assert set(idx[0][mask[0]].tolist()) == {1, 2}
    assert idx[0, 0].item() == 1  # nearest first
    idx0, mask0 = neighbours(pos, vel, torch.ones(5, dtype=torch.bool), PhysicsConfig(contact_radius_m=0.0), px_per_m=s)
    assert not mask0[0].any()


def test_anticipated_repulsion_acts_at_the_closest_approach():
    """Two walkers on crossing courses are pushed apart along their displacement at the closest approach (within
    anticipation_s); one walking away (closest approach now) feels the current-distance force; a pair on course for
    the same spot is pushed along its current displacement."""
    s, r_col = DEFAULT_PX_PER_M, 0.3 * DEFAULT_PX_PER_M
    # 1 comes head-on 2 m ahead, offset 0.2 m to the left; relative speed 2 m/s: closest approach in 1 s, 0.2 m apart
    pos = torch.tensor([[0.0, 0.0], [2.0, 0.2]]) * s
    vel = torch.tensor([[1.0, 0.0], [-1.0, 0.0]]) * s
    idx, mask = torch.tensor([[1], [0]]), torch.ones(2, 1, dtype=torch.bool)
    d = collision_directions(pos, idx, mask, r_col, vel=vel, anticipation=1.0)[:, 0]
    torch.testing.assert_close(d[0], math.exp(-0.2 / 0.3) * torch.tensor([0.0, -1.0]))  # sideways, to the right
    torch.testing.assert_close(d[0], -d[1])
    now = collision_directions(pos, idx, mask, r_col)[:, 0]
    assert float(now[0].norm()) < 0.01 < float(d[0].norm())  # at 2 m the current-distance force is ~0
    half = collision_directions(pos, idx, mask, r_col, vel=vel, anticipation=0.5)[:, 0]  # tau clamped at 0.5 s
    torch.testing.assert_close(half[0], math.exp(-math.hypot(1.0, 0.2) / 0.3) * torch.tensor([-1.0, -0.2])
                               / math.hypot(1.0, 0.2))
    apart = torch.tensor([[1.0, 0.0], [1.5, 0.0]]) * s  # 1 ahead and faster: opening, tau = 0
    torch.testing.assert_close(collision_directions(pos, idx, mask, r_col, vel=apart, anticipation=1.0),
                               collision_directions(pos, idx, mask, r_col))
    line = torch.tensor([[0.0, 0.0], [2.0, 0.0]]) * s  # exactly head-on: the closest approach is the same spot
    d = collision_directions(line, idx, mask, r_col, vel=vel, anticipation=1.0)[:, 0]
    torch.testing.assert_close(d, collision_directions(line, idx, mask, r_col)[:, 0])
    with pytest.raises(ValueError, match="velocities"):
        collision_directions(pos, idx, mask, r_col, anticipation=1.0)


def test_anticipated_repulsion_has_finite_gradients():
    pos = torch.tensor([[0.0, 0.0], [80.0, 8.0], [0.0, 0.0], [40.0, 40.0]], requires_grad=True)
    vel = torch.tensor([[40.0, 0.0], [-40.0, 0.0], [0.0, 0.0], [0.0, 0.0]], requires_grad=True)
    idx = torch.tensor([[1, 2], [0, 3], [0, 1], [1, 2]])
    mask = torch.tensor([[True, True], [True, False], [True, True], [True, True]])
    out = collision_directions(pos, idx, mask, 12.0, vel=vel, anticipation=1.0).sum()
    gp, gv = torch.autograd.grad(out, (pos, vel))
    assert torch.isfinite(gp).all() and torch.isfinite(gv).all()


def test_collision_physics_is_the_same_in_metres_at_any_scale():
    """The same scene in metres, drawn at 20 and at 45 px per metre, feels the same force in m/s^2, and the
    neighbour range is 2 m at both."""
    cfg = PhysicsConfig()
    pos_m = torch.tensor([[0.0, 0.0], [0.6, 0.2], [1.9, 0.0], [2.1, 0.0]])
    vel_m = torch.tensor([[1.2, 0.0], [-1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]])
    valid = torch.ones(4, dtype=torch.bool)
    forces = []
    for s in (20.0, 45.0):
        idx, mask = neighbours(pos_m * s, vel_m * s, valid, cfg, px_per_m=s)
        assert set(idx[0][mask[0]].tolist()) == {1, 2}  # 2.1 m is out of range
        c = collision_directions(pos_m * s, idx, mask, cfg.r_col_m * s)
        f = total_force(torch.zeros(4), torch.zeros(4, 2), torch.full(idx.shape, 1.5), c, 0.0, torch.zeros(4, 2),
                        px_per_m=s)
        forces.append(f / s)  # m/s^2
    torch.testing.assert_close(forces[0], forces[1])
    ahead = [collision_directions(pos_m * s, idx, mask, cfg.r_col_m * s, vel=vel_m * s,
                                  anticipation=cfg.anticipation_s) for s in (20.0, 45.0)]
    torch.testing.assert_close(ahead[0], ahead[1])  # the anticipated directions are unitless too
    d = 0.6 ** 2 + 0.2 ** 2
    expect = -1.5 * math.exp(-math.sqrt(d) / cfg.r_col_m) * torch.tensor([0.6, 0.2]) / math.sqrt(d)
    expect += -1.5 * math.exp(-1.9 / cfg.r_col_m) * torch.tensor([1.0, 0.0])
    torch.testing.assert_close(forces[0][0], expect)


def test_padding_agents_have_and_are_no_neighbours():
    pos = torch.tensor([[0.0, 0.0], [10.0, 0.0], [5.0, 0.0]])
    vel = torch.zeros(3, 2)
    valid = torch.tensor([True, True, False])
    idx, mask = neighbours(pos, vel, valid, CFG)
    assert not mask[2].any()
    assert (idx[mask] != 2).all()


def test_max_neighbours_and_slot_count():
    pos = torch.stack([torch.arange(40.0), torch.zeros(40)], -1)
    idx, mask = neighbours(pos, torch.zeros(40, 2), torch.ones(40, dtype=torch.bool), CFG)
    assert idx.shape == (40, CFG.max_neighbours) and mask[0].sum() == CFG.max_neighbours
    idx1, mask1 = neighbours(pos[:1], torch.zeros(1, 2), torch.ones(1, dtype=torch.bool), CFG)
    assert idx1.shape == (1, 1) and not mask1.any()


def test_goal_force_along_goal_direction_with_expected_magnitude():
    pos, vel, goal = torch.tensor([[10.0, 20.0]]), torch.zeros(1, 2), torch.tensor([[70.0, 100.0]])
    g = goal_direction(pos, vel, goal, 5, 0.4)
    torch.testing.assert_close(g, torch.tensor([[60.0, 80.0]]) / 2.0)  # |.| = 100 px / (5 * 0.4 s)
    steps = torch.tensor([2.0])
    torch.testing.assert_close(goal_direction(pos, torch.ones(1, 2), goal, steps, 0.4),
                               torch.tensor([[60.0, 80.0]]) / 0.8 - 1.0)


def test_zero_noise_rollout_matches_hand_computation():
    dt = 0.4
    p, v = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 0.0]])
    goal, k = torch.tensor([[10.0, 0.0]]), torch.tensor([2.0])
    # step 1 (T - t = 2): g = 10 / 0.8 - 1 = 11.5; F = 23; v = 1 + 9.2 = 10.2; p = 4.08
    f = k[:, None] * goal_direction(p, v, goal, 2, dt)
    p, v, p_bar = step(p, v, f, dt)
    torch.testing.assert_close(p, torch.tensor([[4.08, 0.0]]))
    torch.testing.assert_close(v, torch.tensor([[10.2, 0.0]]))
    torch.testing.assert_close(p_bar, p)
    # step 2 (T - t = 1): g = 5.92 / 0.4 - 10.2 = 4.6; F = 9.2; v = 13.88; p = 4.08 + 5.552
    f = k[:, None] * goal_direction(p, v, goal, 1, dt)
    res = torch.tensor([[0.5, -0.25]])
    p, v, p_bar = step(p, v, f, dt, res)
    torch.testing.assert_close(v, torch.tensor([[13.88, 0.0]]))
    torch.testing.assert_close(p_bar, torch.tensor([[9.632, 0.0]]))
    torch.testing.assert_close(p, p_bar + res)


def test_environment_box_ahead_and_centroid_rule():
    pos, vel = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 1.0]])
    pts = torch.tensor([[[10.0, 20.0], [30.0, 20.0], [-5.0, 5.0], [60.0, 10.0]]])  # 2 in the box
    m = torch.ones(1, 4, dtype=torch.bool)
    out = environment_direction(pos, vel, pts, m, BOX)
    c = torch.tensor([20.0, 20.0])
    torch.testing.assert_close(out[0], -c / c.square().sum())
    out_sum = environment_direction(pos, vel, pts, m, SUM)
    q = pts[0, :2]
    torch.testing.assert_close(out_sum[0], (-q / q.square().sum(-1, keepdim=True)).sum(0))
    # standing still or nothing ahead: no force
    assert environment_direction(pos, torch.zeros(1, 2), pts, m, BOX).abs().max() == 0
    assert environment_direction(pos, -vel, pts, m, BOX).abs().max() == 0
    # one velocity component zero: a 1-px line along the other axis
    line = environment_direction(pos, torch.tensor([[0.0, 2.0]]), torch.tensor([[[0.3, 25.0]]]),
                                 torch.ones(1, 1, dtype=torch.bool), BOX)
    assert line[0, 1] < 0


def test_environment_disc_closed_form_in_metres():
    """The disc: one point within ``env_range_m`` acts while she moves towards it, with
    ``F = k_env (p - q)_m / |p - q|_m^2`` m/s^2; not while she moves away or stands; a point beyond the range does
    not act; ``|p - q|`` is floored at ``env_min_dist_m``."""
    cfg = PhysicsConfig()
    assert cfg.env_reduce == "disc"
    one = torch.ones(1, 1, dtype=torch.bool)
    for ppm in (20.0, 45.0):
        pos = torch.zeros(1, 2)
        q_m = torch.tensor([0.6, -0.3])  # 0.67 m away, inside 1.1 m
        pts = torch.stack([q_m * ppm, torch.tensor([1.2, 0.0]) * ppm])[None]  # the second is 1.2 m away
        m = torch.ones(1, 2, dtype=torch.bool)
        towards = environment_direction(pos, torch.tensor([[1.0, 0.0]]) * ppm, pts, m, cfg, px_per_m=ppm)
        torch.testing.assert_close(towards[0] / ppm, -q_m / q_m.square().sum())  # m/s^2 per unit k_env (m^2/s^2)
        for vel in (torch.tensor([[-1.0, 0.0]]), torch.tensor([[1.0, 2.0]]), torch.zeros(1, 2)):  # away, along, still
            assert environment_direction(pos, vel * ppm, pts, m, cfg, px_per_m=ppm).abs().max() == 0
        close = environment_direction(pos, torch.tensor([[1.0, 0.0]]), torch.tensor([[[0.1 * ppm, 0.0]]]), one, cfg,
                                      px_per_m=ppm)
        torch.testing.assert_close(close[0] / ppm, torch.tensor([-0.1 / 0.2 ** 2, 0.0]))  # floored at 0.2 m


def test_environment_disc_pushes_off_a_wall_from_any_side():
    """A straight wall (obstacle half-plane y > 0, points every 2 px): someone heading into it is pushed straight
    back, harder nearer the wall; someone just inside it, heading deeper, is pushed back out; walking along it, away
    from it or standing, nobody is pushed; in the middle of a corridor the two walls cancel."""
    cfg, ppm = PhysicsConfig(), 40.0
    xs, ys = torch.meshgrid(torch.arange(-100.0, 101.0, 2.0), torch.arange(1.0, 101.0, 2.0), indexing="ij")
    wall = torch.stack([xs.flatten(), ys.flatten()], -1)  # y in (0, 100]
    m = torch.ones(1, wall.shape[0], dtype=torch.bool)

    def env(y, heading, pts=wall, mask=m):
        return environment_direction(torch.tensor([[0.0, y]]), torch.tensor([heading]) * 50, pts[None], mask, cfg, ppm)[0]
    for y in (-10.0, -30.0, 10.0):  # 0.25 m and 0.75 m before the wall, 0.25 m inside it
        for heading in ((0.0, 1.0), (0.6, 0.8), (-0.6, 0.8)):  # into the wall, straight or at an angle
            out = env(y, heading)
            assert out[1] < 0 and abs(float(out[0])) < 1e-3 * abs(float(out[1]))
        for heading in ((1.0, 0.0), (0.0, -1.0), (0.0, 0.0)):  # along, away, standing
            assert env(y, heading).abs().max() == 0
    assert env(-10.0, (0.0, 1.0))[1] < env(-30.0, (0.0, 1.0))[1] < 0  # stronger nearer the wall
    corridor = torch.cat([wall, wall * torch.tensor([1.0, -1.0]) - torch.tensor([0.0, 60.0])])  # y > 0 and y < -60
    mid = env(-30.0, (1.0, 0.01), corridor, torch.ones(1, corridor.shape[0], dtype=torch.bool))
    assert mid.abs().max() < 1e-3


def test_gradients_finite_with_masked_self_slots():
    pos = torch.tensor([[0.0, 0.0], [500.0, 0.0]], requires_grad=True)
    vel = torch.tensor([[1.0, 0.0], [1.0, 0.0]])
    idx, mask = neighbours(pos, vel, torch.ones(2, dtype=torch.bool), CFG)
    assert not mask.any()
    out = collision_directions(pos, idx, mask, R_COL_PX).sum()
    (g,) = torch.autograd.grad(out, pos)
    assert torch.isfinite(g).all() and g.abs().max() == 0


def test_agents_standing_on_one_spot_push_nowhere_and_have_finite_gradients():
    # a track annotated twice: two standing agents at the same position are each other's neighbours
    pos = torch.tensor([[10.0, 20.0], [10.0, 20.0], [40.0, 20.0]], requires_grad=True)
    vel = torch.zeros(3, 2)
    idx, mask = neighbours(pos, vel, torch.ones(3, dtype=torch.bool), CFG)
    assert idx[0, 0] == 1 and mask[0, 0]  # standing: every direction counts, nearest first
    d = collision_directions(pos, idx, mask, R_COL_PX)
    assert d[0, 0].abs().max() == 0 and d[1, 0].abs().max() == 0  # no direction, no force
    torch.testing.assert_close(d[0, 1], math.exp(-30.0 / R_COL_PX) * torch.tensor([-1.0, 0.0]))  # others as before
    (g,) = torch.autograd.grad((d * torch.randn_like(d)).sum(), pos)
    assert torch.isfinite(g).all() and g.abs().max() < 1.0  # was 1 / eps = 1e6 per unit force


# ---- properties ----------------------------------------------------------------------------------
coords = st.floats(-150.0, 150.0, allow_nan=False, width=32)


def scene(seed: int, A: int = 6, K: int = 30):
    g = torch.Generator().manual_seed(seed)
    pos = torch.rand(A, 2, generator=g) * 200 - 100
    vel = torch.randn(A, 2, generator=g) * 40
    goal = torch.rand(A, 2, generator=g) * 400 - 200
    obs = (pos[:, None] + torch.rand(A, K, 2, generator=g) * 120 - 60)
    obs_mask = torch.rand(A, K, generator=g) > 0.2
    valid = torch.rand(A, generator=g) > 0.15
    k_goal = 1 + 0.1 * torch.randn(A, generator=g)
    k_col = 50 + 10 * torch.randn(A, 1, generator=g)
    return pos, vel, goal, k_goal, k_col, obs, obs_mask, valid


@FAST
@given(st.integers(0, 10_000), coords, coords)
def test_translation_invariance(seed, dx, dy):
    pos, vel, goal, kg, kc, obs, om, valid = scene(seed)
    shift = torch.tensor([dx, dy])
    f0, i0, m0 = forces(pos, vel, goal, kg, kc, 65.0, obs, om, valid, SUM)
    f1, i1, m1 = forces(pos + shift, vel, goal + shift, kg, kc, 65.0, obs + shift, om, valid, SUM)
    assert torch.equal(m0, m1)
    torch.testing.assert_close(f0, f1, atol=2e-3, rtol=1e-3)


@FAST
@given(st.integers(0, 10_000), st.integers(0, 3))
def test_rotation_equivariance(seed, quarter):
    # Quarter turns with the default obstacle disc (the reference's axis-aligned box would be exact under them too);
    # goal and collision forces are equivariant under any rotation (checked with 0.7 rad below).
    pos, vel, goal, kg, kc, obs, om, valid = scene(seed)
    R = rot(quarter * math.pi / 2).round()
    f0, _, _ = forces(pos, vel, goal, kg, kc, 65.0, obs, om, valid)
    f1, _, _ = forces(pos @ R.T, vel @ R.T, goal @ R.T, kg, kc, 65.0, obs @ R.T, om, valid)
    torch.testing.assert_close(f0 @ R.T, f1, atol=1e-3, rtol=1e-4)
    R = rot(0.7)
    f0, _, _ = forces(pos, vel, goal, kg, kc, 0.0, obs, om, valid)
    f1, _, _ = forces(pos @ R.T, vel @ R.T, goal @ R.T, kg, kc, 0.0, obs @ R.T, om, valid)
    torch.testing.assert_close(f0 @ R.T, f1, atol=1e-3, rtol=1e-4)


@FAST
@given(st.integers(0, 10_000), st.permutations(list(range(6))))
def test_agent_permutation(seed, perm):
    pos, vel, goal, kg, kc, obs, om, valid = scene(seed)
    p = torch.tensor(perm)
    f0, _, _ = forces(pos, vel, goal, kg, kc, 65.0, obs, om, valid)
    f1, _, _ = forces(pos[p], vel[p], goal[p], kg[p], kc[p], 65.0, obs[p], om[p], valid[p])
    torch.testing.assert_close(f0[p], f1, atol=1e-4, rtol=1e-5)


@FAST
@given(st.integers(0, 10_000))
def test_masked_dummy_neighbour_changes_nothing(seed):
    pos, vel, goal, kg, kc, obs, om, valid = scene(seed)
    f0, _, _ = forces(pos, vel, goal, kg, kc, 65.0, obs, om, valid)
    pos2 = torch.cat([pos, pos[:1] + 1.0])  # a padding agent right next to agent 0
    vel2, goal2 = torch.cat([vel, vel[:1]]), torch.cat([goal, goal[:1]])
    f1, _, _ = forces(pos2, vel2, goal2, torch.cat([kg, kg[:1]]), torch.cat([kc, kc[:1]]), 65.0,
                      torch.cat([obs, obs[:1]]), torch.cat([om, om[:1]]), torch.cat([valid, torch.tensor([False])]))
    torch.testing.assert_close(f0, f1[:-1])
    # a masked obstacle point changes nothing either
    om2 = torch.cat([om, torch.zeros(om.shape[0], 1, dtype=torch.bool)], 1)
    obs2 = torch.cat([obs, pos[:, None] + 3.0], 1)
    f2, _, _ = forces(pos, vel, goal, kg, kc, 65.0, obs2, om2, valid)
    torch.testing.assert_close(f0, f2)


@FAST
@given(st.integers(0, 10_000))
def test_batched_equals_one_by_one(seed):
    scenes = [scene(seed + i) for i in range(3)]
    batched = [torch.stack(x) for x in zip(*scenes)]
    fb, ib, mb = forces(*batched[:5], 65.0, *batched[5:])
    for i, sc in enumerate(scenes):
        f, idx, m = forces(*sc[:5], 65.0, *sc[5:])
        torch.testing.assert_close(fb[i], f)
        assert torch.equal(mb[i], m) and torch.equal(ib[i][m], idx[m])


def test_gather_neighbours_broadcasts_leading_dims():
    x = torch.arange(12.0).reshape(2, 3, 2)  # [S=2, A=3, 2]
    idx = torch.tensor([[1, 2], [0, 0], [2, 1]])  # [A, N] shared across S
    out = gather_neighbours(x, idx)
    assert out.shape == (2, 3, 2, 2)
    torch.testing.assert_close(out[1, 2, 0], x[1, 2])
    torch.testing.assert_close(out[0, 0, 1], x[0, 2])


# ---- obstacles -------------------------------------------------------------------------------------
def test_obstacle_points_blocks_keep_thin_walls():
    walk = np.ones((40, 60), np.uint8)
    walk[10:30, 20] = 0  # 1-px wall, thinner than the block
    pts = obstacle_points(walk, spacing=8)
    assert pts.dtype == np.float32 and pts.shape[1] == 2 and len(pts) >= 3
    assert np.all(pts[:, 0] == 20) and pts[:, 1].min() >= 10 and pts[:, 1].max() <= 29
    assert len(obstacle_points(np.ones((5, 5), np.uint8))) == 0
    full = obstacle_points(1 - walk, spacing=1)  # every obstacle pixel = every walkable pixel of walk
    assert len(full) == int(walk.sum())
    border = obstacle_points(np.pad(np.zeros((6, 6), np.uint8), 2, constant_values=1), 1, boundary_only=True)
    assert len(border) == 20  # the ring of a 6x6 block


@pytest.mark.parametrize("reduce", ["disc", "mean", "sum"])
def test_obstacle_grid_lookup_equals_brute_force(reduce):
    cfg = PhysicsConfig(env_reduce=reduce)
    rng = np.random.default_rng(0)
    scenes = [rng.uniform([0, 0], [300, 200], size=(400, 2)).astype(np.float32),
              np.zeros((0, 2), np.float32),
              rng.uniform([-50, 100], [100, 150], size=(150, 2)).astype(np.float32)]
    grid = build_obstacle_grid(scenes, cfg, cell=10.0)
    assert grid.exact
    scene_idx = torch.tensor([0, 2, 1, 0, 2])
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(3, 5, 40, 2, generator=g) * torch.tensor([500.0, 400.0]) - 100  # [S, W, A, 2]
    vel = torch.randn(3, 5, 40, 2, generator=g) * 30
    vel[0, :, :5, 0] = 0.0  # exercise the zero-component line
    pts, mask = lookup(grid, scene_idx, pos)
    assert pts.shape == (3, 5, 40, grid.K, 2) and mask.shape == (3, 5, 40, grid.K)
    assert not mask[:, 2].any()
    # in float64: the disc's centroids of many points round differently in float32 when summed in another order
    pos, vel = pos.double(), vel.double()
    fast = environment_direction(pos, vel, pts.double(), mask, cfg)
    o = max(len(s) for s in scenes)
    allp = torch.zeros(len(scenes), o, 2)
    allm = torch.zeros(len(scenes), o, dtype=torch.bool)
    for i, s in enumerate(scenes):
        allp[i, :len(s)] = torch.from_numpy(s)
        allm[i, :len(s)] = True
    bp = allp[scene_idx][None, :, None].expand(3, 5, 40, o, 2)
    bm = allm[scene_idx][None, :, None].expand(3, 5, 40, o)
    brute = environment_direction(pos, vel, bp.double(), bm, cfg)
    assert (brute.norm(dim=-1) > 0).sum() > 20  # the test exercises the force
    torch.testing.assert_close(fast, brute, atol=1e-6, rtol=1e-5)


def test_obstacle_grid_truncated_K_and_device_move():
    rng = np.random.default_rng(3)
    grid = build_obstacle_grid([rng.uniform(0, 100, size=(300, 2))], cell=10.0, K=8)
    assert grid.K == 8 and not grid.exact
    moved = grid.to("cpu")
    assert moved.points.device.type == "cpu" and moved.cell == grid.cell


def test_no_stray_cpu_tensors_on_another_device():
    # The meta device runs shape logic only; any CPU tensor created inside a function would raise.
    d = "meta"
    pos = torch.empty(3, 4, 6, 2, device=d)
    vel = torch.empty_like(pos)
    idx, mask = neighbours(pos, vel, torch.ones(3, 4, 6, dtype=torch.bool, device=d), CFG)
    c = collision_directions(pos, idx, mask, R_COL_PX)
    g = goal_direction(pos, vel, pos, torch.ones(3, 4, 6, device=d), CFG.dt)
    grid = build_obstacle_grid([np.random.default_rng(0).uniform(0, 100, (50, 2))]).to(d)
    pts, m = lookup(grid, torch.zeros(4, dtype=torch.long, device=d), pos)
    e = environment_direction(pos, vel, pts, m, CFG)
    f = total_force(torch.empty(3, 4, 6, device=d), g, torch.empty(idx.shape, device=d), c, 65.0, e)
    p, v, pb = step(pos, vel, f, CFG.dt, torch.empty_like(pos))
    assert p.device.type == d and p.dtype == torch.float32 and idx.shape == (3, 4, 6, 5)


@pytest.mark.parametrize("cfg", [CFG, BOX], ids=["disc", "box"])
def test_sparse_environment_direction_equals_the_dense_lookup(cfg):
    """``environment_direction_at`` (real candidates only) = ``environment_direction`` on ``lookup``'s
    padded candidate lists: values and gradients, on a scene with obstacles, agents moving every way, at each
    scene's own px per metre."""
    from bnsp_pyro.obstacles import build_obstacle_grid, environment_direction_at, lookup

    g = torch.Generator().manual_seed(3)
    wall = torch.stack([torch.linspace(0, 300, 61), torch.full((61,), 150.0)], -1)  # a wall at y = 150
    pillar = torch.tensor([[80.0, 60.0], [84.0, 60.0], [80.0, 64.0], [84.0, 64.0]])
    grid = build_obstacle_grid([torch.cat([wall, pillar]).numpy(), np.zeros((0, 2))], cfg, px_per_m=[30.0, 50.0])
    pos = (torch.rand(4, 2, 7, 2, generator=g) * 300).requires_grad_()  # [K, W, A, 2]
    vel = torch.randn(4, 2, 7, 2, generator=g) * 40
    vel[0, 0, 0] = 0.0  # standing: no force
    vel[0, 0, 1, 0] = 0.0  # moving along one axis only
    scene_idx = torch.tensor([0, 1])  # the second scene has no obstacles
    pts, m = lookup(grid, scene_idx, pos)
    dense = environment_direction(pos, vel, pts, m, cfg, px_per_m=torch.tensor([[30.0], [50.0]]))
    sparse = environment_direction_at(grid, scene_idx, pos, vel, cfg)
    assert (dense.abs().sum(-1) > 0).sum() >= 3 and not sparse[:, 1].any()
    torch.testing.assert_close(sparse, dense, rtol=1e-6, atol=1e-9)
    gd = torch.autograd.grad(dense.square().sum(), pos)[0]
    gs = torch.autograd.grad(sparse.square().sum(), pos)[0]
    torch.testing.assert_close(gs, gd, rtol=1e-6, atol=1e-12)


def test_environment_direction_with_valid_mask_zeroes_padding_only():
    """``valid`` drops the padding agents (0 there, nothing computed); real agents keep their values,
    in the sparse path and the dense one."""
    from bnsp_pyro.obstacles import build_obstacle_grid, environment_direction_at

    g = torch.Generator().manual_seed(4)
    wall = torch.stack([torch.linspace(0, 300, 61), torch.full((61,), 150.0)], -1)
    grid = build_obstacle_grid([wall.numpy()], CFG)
    pos = torch.rand(3, 1, 9, 2, generator=g) * 300
    vel = torch.randn(3, 1, 9, 2, generator=g) * 40
    valid = torch.rand(1, 9, generator=g) > 0.4
    scene_idx = torch.tensor([0])
    for cfg in (CFG, BOX, SUM):
        full = environment_direction_at(grid, scene_idx, pos, vel, cfg)
        masked = environment_direction_at(grid, scene_idx, pos, vel, cfg, valid)
        assert (full[:, valid].abs().sum(-1) > 0).any() and (full[:, ~valid].abs().sum(-1) > 0).any()
        assert torch.equal(masked[:, valid], full[:, valid])
        assert not masked[:, ~valid].any()
