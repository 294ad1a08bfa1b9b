"""Goal sampler (phase 0): site shapes, a short fit, sampling shapes, k-means, no peeking at the future."""
from __future__ import annotations

import pyro
import pytest
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO

from bnsp_pyro.data.batch import H_OBS
from models import sites as S
from models.goal_sampler import GOAL_Z, GoalBatch, GoalSampler, GoalSamplerConfig, goal_batches, kmeans

SMALL = GoalSamplerConfig(hist_hidden=(32,), feat_dim=16, enc_hidden=(32,), dec_hidden=(32,), z_dim=4,
                          num_candidates=200)
F = 12  # future steps: the goal is p^{H-1} + F v for the constant-velocity toy


def toy(W=16, A=4, seed=0):
    """Constant-velocity agents (px): goal = last observed position + F * last step."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(W, A, 1, 2, generator=g) * 400
    step = (torch.rand(W, A, 1, 2, generator=g) - 0.5) * 20
    pos = start + step * torch.arange(H_OBS + F).view(1, 1, -1, 1)  # [W, A, T, 2]
    valid = torch.rand(W, A, generator=g) > 0.2
    valid[:, 0] = True
    return pos, valid


def site_shapes(trace):
    return {n: (tuple(s["fn"].batch_shape), tuple(s["fn"].event_shape), s["is_observed"])
            for n, s in trace.nodes.items() if s["type"] == "sample" and n not in (S.WINDOWS_PLATE, S.AGENTS_PLATE)}


def test_model_guide_sites_and_shapes():
    pos, valid = toy(W=3, A=5)
    gs = GoalSampler(SMALL)
    batch = GoalBatch(pos[:, :, :H_OBS], valid, pos[:, :, -1], num_windows=30)
    guide_tr = poutine.trace(gs.guide).get_trace(batch)
    model_tr = poutine.trace(poutine.replay(gs.model, trace=guide_tr)).get_trace(batch)
    assert site_shapes(guide_tr) == {GOAL_Z: ((3, 5, 1), (4,), False)}
    assert site_shapes(model_tr) == {GOAL_Z: ((3, 5, 1), (4,), False), S.GOAL: ((3, 5, 1), (2,), True)}
    assert model_tr.nodes[S.WINDOWS_PLATE]["fn"].size == 30
    assert S.GOAL == "goal" and GOAL_Z == "goal_z"
    # Without a goal the model samples it (prediction mode), same shapes.
    free = poutine.trace(gs.model).get_trace(pos[:, :, :H_OBS], valid)
    assert not free.nodes[S.GOAL]["is_observed"] and free.nodes[S.GOAL]["value"].shape == (3, 5, 1, 2)


def test_svi_learns_constant_velocity_and_sample_centres_on_it():
    torch.manual_seed(0)
    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    pos, valid = toy()
    hist, _, goal = goal_batches(type("W", (), {"pos": pos, "scored": valid})())
    gs = GoalSampler(GoalSamplerConfig(hist_hidden=(64,), feat_dim=32, enc_hidden=(32,), dec_hidden=(64,),
                                       z_dim=2, sigma_goal_px=5.0))
    batch = GoalBatch(hist, valid, goal)
    svi = SVI(gs.model, gs.guide, pyro.optim.Adam({"lr": 3e-3}), Trace_ELBO())
    first = sum(svi.evaluate_loss(batch) for _ in range(5)) / 5
    for _ in range(400):
        svi.step(batch)
    last = sum(svi.evaluate_loss(batch) for _ in range(5)) / 5
    assert last < first
    g = gs.sample(hist, valid, 20, num_candidates=200, generator=torch.Generator().manual_seed(1))  # [K, W, A, 2]
    err = (g.mean(0) - goal).norm(dim=-1)[valid]
    travel = (goal - hist[:, :, -1]).norm(dim=-1)[valid]
    assert err.mean() < 0.2 * travel.mean(), (err.mean(), travel.mean())


def test_sample_shape_finite_and_padding():
    pos, valid = toy(W=5, A=3)
    gs = GoalSampler(SMALL)
    for cluster in (True, False):
        out = gs.sample(pos[:, :, :H_OBS], valid, 7, cluster=cluster)
        assert out.shape == (7, 5, 3, 2) and torch.isfinite(out).all()
    # Agents that are not valid get their last observed position.
    assert torch.equal(out[:, ~valid], pos[:, :, H_OBS - 1][~valid].expand(7, -1, -1))


def test_kmeans_distinct_and_deterministic():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(6, 300, 2, generator=g) * 10
    a = kmeans(x, 20, 10, torch.Generator().manual_seed(3))
    b = kmeans(x, 20, 10, torch.Generator().manual_seed(3))
    assert a.shape == (6, 20, 2) and torch.equal(a, b)
    d = torch.cdist(a, a) + torch.eye(20) * 1e9
    assert (d.min(-1).values > 1e-4).all()  # K distinct centres per batch row
    gs = GoalSampler(SMALL)
    pos, valid = toy(W=4, A=3)
    s1 = gs.sample(pos[:, :, :H_OBS], valid, 20, generator=torch.Generator().manual_seed(5))
    s2 = gs.sample(pos[:, :, :H_OBS], valid, 20, generator=torch.Generator().manual_seed(5))
    assert torch.equal(s1, s2)
    cent = s1.permute(1, 2, 0, 3)[valid]  # [B, K, 2]
    assert ((torch.cdist(cent, cent) + torch.eye(20) * 1e9).min(-1).values > 1e-6).all()


def test_sampler_never_reads_the_future():
    pos, valid = toy(W=4, A=3)
    poisoned = pos.clone()
    poisoned[:, :, H_OBS:] = float("nan")
    hist, v, _ = goal_batches(type("W", (), {"pos": poisoned, "scored": valid})())
    gs = GoalSampler(SMALL)
    out = gs.sample(hist, v, 10, generator=torch.Generator().manual_seed(0))
    clean = gs.sample(pos[:, :, :H_OBS], valid, 10, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out).all() and torch.equal(out, clean)


@pytest.mark.parametrize("rotate", [False, True])
def test_translation_invariance(rotate):
    pos, valid = toy(W=3, A=2)
    gs = GoalSampler(GoalSamplerConfig(**{**SMALL.__dict__, "rotate": rotate}))
    shift = torch.tensor([123.0, -45.0])
    a = gs.sample(pos[:, :, :H_OBS], valid, 5, cluster=False, generator=torch.Generator().manual_seed(0))
    b = gs.sample(pos[:, :, :H_OBS] + shift, valid, 5, cluster=False, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b[:, valid], a[:, valid] + shift, atol=1e-3, rtol=0)


def test_train_goal_sampler_phase0_checkpoint(tmp_path):
    from bnsp_pyro.data import load_split
    from inference.fit import Checkpoint
    from models.goal_sampler import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    ckpt = Checkpoint(tmp_path / "ckpt.pt", GoalSampler(SMALL))
    kw = dict(steps=6, batch_size=64, lr=1e-3, seed=0, log=lambda *a: None, progress=False, eval_every=3,
              val_agents=100, val_candidates=50)
    gs, st = train_goal_sampler(train, val, SMALL, ckpt=ckpt, **kw)
    assert st["step"] == 6 and st["done"]
    assert (torch.tensor(SMALL.latent_scales) == gs.latent_scale).any()  # exact, in the buffer's float32
    assert (tmp_path / "ckpt.pt").exists() and not any(p.requires_grad for p in gs.parameters())
    # The reducer is the one with the smaller validation score, and the checkpoint keeps it.
    assert set(st["reducer_scores"]) == set(SMALL.reducers)
    assert gs.reducer == min(st["reducer_scores"], key=st["reducer_scores"].get)
    again = Checkpoint(tmp_path / "ckpt.pt", GoalSampler(SMALL))  # resume: the phase is already done
    assert float(again.module.latent_scale) == float(gs.latent_scale)
    assert again.module.reducer == gs.reducer
    _, st2 = train_goal_sampler(train, val, SMALL, ckpt=again, **kw)
    assert st2["best_step"] == st["best_step"]


def test_goals_ordered_by_bearing_in_the_heading_frame():
    """Each agent's K goals come sorted by bearing from its own heading (the joint-sample coupling), and the
    ordering is a permutation: the same set of goals as unordered sampling."""
    from models.goal_sampler import heading_frame

    pos, valid = toy(W=4, A=3)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(GoalSamplerConfig(**{**SMALL.__dict__, "decollide": False}))
    off = GoalSampler(GoalSamplerConfig(**{**SMALL.__dict__, "order_by_bearing": False, "decollide": False}))
    off.load_state_dict(gs.state_dict())
    a = gs.sample(hist, valid, 9, num_candidates=100, generator=torch.Generator().manual_seed(2))
    b = off.sample(hist, valid, 9, num_candidates=100, generator=torch.Generator().manual_seed(2))
    o, R = heading_frame(hist, SMALL.min_heading_px)
    local = torch.einsum("waij,kwaj->kwai", R, a - o)
    ang = torch.atan2(local[..., 1], local[..., 0])[:, valid]  # [K, B]
    assert (ang[1:] >= ang[:-1]).all()
    assert not torch.equal(a, b)  # unordered k-means centres are not sorted by chance
    torch.testing.assert_close(a[:, valid].sort(0).values, b[:, valid].sort(0).values)


def test_kmedians_finds_the_geometric_median_and_lowers_the_summed_distance():
    """k = 1 has known answers: k-means returns the mean, k-medians the geometric median. For k > 1 the
    k-medians iterations never raise the summed distance to the nearest centre (what best-of-K FDE
    averages) above k-means' own."""
    x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]]])  # collinear: the median is the middle point
    torch.testing.assert_close(kmeans(x, 1, 5), torch.tensor([[[11 / 3, 0.0]]]))
    torch.testing.assert_close(kmeans(x, 1, 5, median_iters=200), torch.tensor([[[1.0, 0.0]]]), atol=1e-2, rtol=0)
    g = torch.Generator().manual_seed(0)
    centres = torch.randn(8, 5, 2, generator=g) * 50
    heavy = torch.distributions.StudentT(1.5).sample((8, 400, 2)) * 4  # long-tailed clusters
    pts = centres[:, torch.randint(5, (400,), generator=g)] + heavy  # [8, 400, 2]

    def summed(c):
        return torch.cdist(pts, c).min(-1).values.sum(-1)  # [8]

    km = kmeans(pts, 5, 10, torch.Generator().manual_seed(1))
    kmed = kmeans(pts, 5, 10, torch.Generator().manual_seed(1), median_iters=10)
    assert (summed(kmed) <= summed(km) + 1e-3).all() and (summed(kmed) < summed(km) - 1e-3).any()


def test_reducer_buffer_saved_loaded_and_older_checkpoints_mean_kmeans():
    pos, valid = toy(W=4, A=3)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SMALL)
    assert gs.reducer == "kmedians"  # the config's initial reducer
    gs.use_kmedians.fill_(False)
    other = GoalSampler(SMALL)
    other.load_state_dict(gs.state_dict())
    assert other.reducer == "kmeans"
    state = {k: v for k, v in gs.state_dict().items() if k != "use_kmedians"}  # saved before the reducer existed
    old = GoalSampler(SMALL)
    old.load_state_dict(state)
    assert old.reducer == "kmeans"
    gen = lambda: torch.Generator().manual_seed(4)  # noqa: E731
    a = old.sample(hist, valid, 6, generator=gen())
    torch.testing.assert_close(a, old.sample(hist, valid, 6, generator=gen(), reducer="kmeans"))
    assert not torch.equal(a, old.sample(hist, valid, 6, generator=gen(), reducer="kmedians"))
    with pytest.raises(ValueError, match="reducer"):
        old.sample(hist, valid, 6, reducer="kmeans++")
    with pytest.raises(ValueError, match="reducer"):
        GoalSampler(GoalSamplerConfig(reducer="median"))


def test_random_draws_use_the_generators_device_then_move():
    """``--device cuda`` plumbing: CUDA refuses a CPU generator in ``torch.randn(..., device="cuda")``, so the
    sampler draws on the generator's device and moves the numbers (checked here with the meta device and a
    spy; the meta device itself accepts any generator). A seeded CPU generator gives the same numbers as
    plain ``torch.randn``, and k-means on another device keeps its tensors there."""
    from models.goal_sampler import _random

    seen = []

    def spy(*args, generator, device):
        seen.append(torch.device(device))
        return torch.randn(*args, generator=generator, device=device)

    out = _random(spy, (3, 2), generator=torch.Generator().manual_seed(0), device="meta")
    assert seen == [torch.device("cpu")] and out.device.type == "meta" and out.shape == (3, 2)
    a = _random(torch.randn, (5,), generator=torch.Generator().manual_seed(1), device="cpu")
    torch.testing.assert_close(a, torch.randn(5, generator=torch.Generator().manual_seed(1)))
    c = kmeans(torch.randn(4, 50, 2).to("meta"), 3, 2, torch.Generator().manual_seed(0), median_iters=2)
    assert c.device.type == "meta" and c.shape == (4, 3, 2)


SOCIAL = GoalSamplerConfig(**{**SMALL.__dict__, "social_neighbours": 3, "nbr_hidden": (16,)})


def test_neighbour_offsets_known_answer_absent_agents_and_chunks(monkeypatch):
    """Agents on a line at x = 0, 1, 3, 10 (last frame; each moved +1 in x over the last step): agent 0's
    nearest are 1, 2, 3 in that order; an agent that is not present is never a neighbour, nor is the agent
    itself; unused slots are masked and zero. Blocks of windows give the same answer as one pass."""
    import models.goal_sampler as mg

    x = torch.tensor([0.0, 1.0, 3.0, 10.0])
    hist = torch.zeros(1, 4, H_OBS, 2)
    hist[..., 0] = x.view(1, 4, 1) + torch.arange(H_OBS).float() - (H_OBS - 1)  # ends at x at frame H-1
    present = torch.tensor([[True, True, True, True]])
    off, mask = mg.neighbour_offsets(hist, present, 3)
    assert off.shape == (1, 4, 3, 2, 2) and mask.all()
    torch.testing.assert_close(off[0, 0, :, 1, 0], torch.tensor([1.0, 3.0, 10.0]))  # at frame H-1
    torch.testing.assert_close(off[0, 0, :, 0, 0], torch.tensor([0.0, 2.0, 9.0]))  # at frame H-2
    torch.testing.assert_close(off[0, 3, :, 1, 0], torch.tensor([-7.0, -9.0, -10.0]))
    present[0, 1] = False
    off, mask = mg.neighbour_offsets(hist, present, 3)
    assert mask[0, 0].tolist() == [True, True, False] and (off[0, 0, 2] == 0).all()
    torch.testing.assert_close(off[0, 0, :2, 1, 0], torch.tensor([3.0, 10.0]))
    assert not mask[0, 1].any()  # the absent agent's own slots too (it is not scored at prediction)
    off5, mask5 = mg.neighbour_offsets(hist, present, 5)  # more slots than other agents
    assert off5.shape == (1, 4, 5, 2, 2) and mask5.sum().item() == 3 * 2
    pos, valid = toy(W=9, A=5)
    full = mg.neighbour_offsets(pos[:, :, :H_OBS], valid, 3)
    monkeypatch.setattr(mg, "_NBR_CHUNK_WINDOWS", 2)
    blocks = mg.neighbour_offsets(pos[:, :, :H_OBS], valid, 3)
    assert torch.equal(full[0], blocks[0]) and torch.equal(full[1], blocks[1])


def test_social_sampler_is_rotation_equivariant_and_reads_only_present_neighbours():
    """Rotating and shifting the whole scene rotates and shifts every agent's goals (the neighbour code is
    taken in each agent's heading frame); permuting the agents permutes the goals; the goals depend on the
    present neighbours and not on an absent agent's (padding) positions."""
    torch.manual_seed(0)
    pos, valid = toy(W=3, A=4, seed=1)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SOCIAL)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    a = gs.sample(hist, valid, 6, cluster=False, generator=gen())
    th = torch.tensor(0.7)
    Rm = torch.stack([torch.stack([th.cos(), -th.sin()]), torch.stack([th.sin(), th.cos()])])
    shift = torch.tensor([50.0, -20.0])
    b = gs.sample(hist @ Rm.T + shift, valid, 6, cluster=False, generator=gen())
    torch.testing.assert_close(b[:, valid], (a @ Rm.T + shift)[:, valid], atol=1e-3, rtol=0)
    perm = torch.tensor([2, 0, 3, 1])  # z = 0 (latent_scale 0): the decoder means, free of draw order
    a0 = gs.sample(hist, valid, 1, cluster=False, latent_scale=0.0)
    p0 = gs.sample(hist[:, perm], valid[:, perm], 1, cluster=False, latent_scale=0.0)
    torch.testing.assert_close(p0, a0[:, :, perm], atol=1e-4, rtol=0)
    w = int((valid.sum(1) >= 2).nonzero()[0])  # a window with two present agents i, j
    i, j = valid[w].nonzero().squeeze(-1)[:2].tolist()
    moved = hist.clone()
    moved[w, j] += 40.0
    c0 = gs.sample(moved, valid, 1, cluster=False, latent_scale=0.0)
    assert (c0[0, w, i] - a0[0, w, i]).abs().max() > 1e-3  # i's goal moved with its neighbour
    absent = (~valid).nonzero()[0].tolist()
    ghost = hist.clone()
    ghost[absent[0], absent[1]] = 1e4  # an absent agent's (padding) positions
    torch.testing.assert_close(gs.sample(ghost, valid, 1, cluster=False, latent_scale=0.0)[:, valid],
                               a0[:, valid])
    with pytest.raises(ValueError, match="neighbour"):
        gs.encode(hist)


def test_social_sampler_trains_and_older_configs_mean_history_only(tmp_path):
    import dataclasses

    from bnsp_pyro.data import load_split
    from inference.config import from_dict, to_dict, TrainConfig
    from models.goal_sampler import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    gs, st = train_goal_sampler(train, val, SOCIAL, steps=4, batch_size=64, seed=0, log=lambda *a: None,
                                progress=False, eval_every=2, val_agents=100, val_candidates=50)
    assert st["step"] == 4 and hasattr(gs, "nbr_enc")
    d = to_dict(TrainConfig())
    del d["goal"]["social_neighbours"]  # a run saved before the neighbour code existed
    assert from_dict(d).goal.social_neighbours == 0
    del d["goal"]["members"]  # saved before seed ensembles existed: one sampler, whatever today's default
    assert from_dict(d).goal.members == 1
    assert TrainConfig().goal.scale_augment > 0 and from_dict(d).goal.scale_augment > 0
    del d["goal"]["scale_augment"]  # saved before scale augmentation existed: trained without it
    assert from_dict(d).goal.scale_augment == 0.0
    assert from_dict({"goal": {"z_dim": 8}}).goal.scale_augment == TrainConfig().goal.scale_augment
    # a user's config naming only some goal fields keeps the default neighbour code
    assert from_dict({"goal": {"members": 2}}).goal == dataclasses.replace(TrainConfig().goal, members=2)


def _line_cost_bruteforce(goals, last, valid, pair_px, m, steps=4000):
    """J of :func:`models.goal_sampler.decollide` from densely sampled straight paths (an independent
    computation: positions at many s in [1/F, 1], the minimum distance taken over them)."""
    from models.goal_sampler import nearest_agents

    s = torch.linspace(1.0 / F, 1.0, steps)
    paths = last[None, :, :, None] + (goals - last[None])[..., None, :] * s[:, None]  # [K, W, A, S, 2]
    idx, mask = nearest_agents(last, valid, m)
    w = torch.arange(last.shape[0])[:, None, None]
    other = paths[:, w, idx]  # [K, W, A, M, S, 2]
    dmin = (paths[:, :, :, None] - other).norm(dim=-1).amin(-1)  # [K, W, A, M]
    edge = mask & valid[..., None]
    return float((torch.relu(1 - dmin / pair_px) * edge).sum())


def test_decollide_known_answer_uncrosses_two_walkers():
    """Two walkers 40 px apart, each with one straight and one veering goal: the first-order slots make
    one pair of paths cross (cost 1 per direction); one swap makes both joint samples parallel."""
    from bnsp_pyro.metrics import collision_rate
    from models.goal_sampler import decollide

    goals = torch.tensor([[[[100.0, 80.0], [100.0, 40.0]]], [[[100.0, 0.0], [100.0, 120.0]]]])  # [K=2, 1, 2, 2]
    last = torch.tensor([[[0.0, 0.0], [0.0, 40.0]]])
    valid = torch.ones(1, 2, dtype=torch.bool)
    out, info = decollide(goals, last, valid, pair_px=20.0)
    assert info["cost_before"] == pytest.approx(2.0) and info["cost_after"] == 0.0
    # the result: both agents go straight together in one sample and veer up together in the other
    assert {tuple(out[k, 0, :, 1].tolist()) for k in range(2)} == {(0.0, 40.0), (80.0, 120.0)}
    s = torch.arange(1, F + 1) / F
    lines = last[None, :, :, None] + (out - last[None])[..., None, :] * s[:, None]  # [K, 1, 2, F, 2]
    before = last[None, :, :, None] + (goals - last[None])[..., None, :] * s[:, None]
    assert collision_rate(before, valid, 5.0)["rate"] == 0.5
    assert collision_rate(lines, valid, 5.0)["rate"] == 0.0


def test_decollide_permutes_each_agents_goals_and_lowers_the_conflict_cost():
    """On a random crowd: every agent keeps its own K goals (so no per-agent metric can change), absent
    agents are untouched, the cost J falls at every iteration, and J agrees with a brute-force one."""
    from models.goal_sampler import decollide

    g = torch.Generator().manual_seed(3)
    W, A, K = 6, 9, 7
    last = torch.rand(W, A, 2, generator=g) * 200
    goals = last[None] + torch.randn(K, W, A, 2, generator=g) * 60
    valid = torch.rand(W, A, generator=g) > 0.25
    out, info = decollide(goals, last, valid, pair_px=20.0, m=4)
    key = lambda x: (x[..., 0] * 1e4 + x[..., 1]).sort(0).values  # noqa: E731  (a per-agent multiset key)
    torch.testing.assert_close(key(out), key(goals))
    assert torch.equal(out[:, ~valid], goals[:, ~valid])
    costs = info["costs"]
    assert len(costs) >= 3 and all(b < a for a, b in zip(costs, costs[1:]))
    assert info["cost_after"] < 0.8 * info["cost_before"]
    assert _line_cost_bruteforce(goals, last, valid, 20.0, 4) == pytest.approx(info["cost_before"], rel=1e-3)
    assert _line_cost_bruteforce(out, last, valid, 20.0, 4) == pytest.approx(info["cost_after"], rel=1e-3)


def test_sampler_decollides_by_default_without_changing_any_agents_goals():
    """``GoalSamplerConfig.decollide`` (on by default) only re-orders the bearing-ordered goals."""
    from models.goal_sampler import decollide

    pos, valid = toy(W=6, A=6, seed=4)
    hist = pos[:, :, :H_OBS]
    on = GoalSampler(SMALL)
    assert SMALL.decollide
    off = GoalSampler(GoalSamplerConfig(**{**SMALL.__dict__, "decollide": False}))
    off.load_state_dict(on.state_dict())
    a = on.sample(hist, valid, 8, num_candidates=100, generator=torch.Generator().manual_seed(1))
    b = off.sample(hist, valid, 8, num_candidates=100, generator=torch.Generator().manual_seed(1))
    expected, _ = decollide(b, hist[:, :, -1], valid, SMALL.decollide_px, SMALL.decollide_neighbours,
                            SMALL.decollide_iters)
    assert torch.equal(a, expected)
    torch.testing.assert_close(a[:, valid].sort(0).values, b[:, valid].sort(0).values)


def test_seed_ensemble_pools_every_members_candidates():
    """``GoalSampler.pool`` (``GoalSamplerConfig.members`` > 1): every member draws ``num_candidates`` and the
    reducer sees them all; without a reducer the k-th raw draw is member k mod S's; the first member's state
    dict is unchanged by the pool, and moving the sampler moves the members."""
    import dataclasses

    cfg = dataclasses.replace(SMALL, order_by_bearing=False, decollide=False, num_candidates=100)
    pos, valid = toy(W=4, A=3)
    hist, last = pos[:, :, :H_OBS], pos[:, :, H_OBS - 1]
    torch.manual_seed(0)
    near, far = GoalSampler(cfg), GoalSampler(cfg)
    with torch.no_grad():
        far.dec[-1].bias += 50.0  # this member's goals lie about 50 L = 5000 px from the agent
    keys = set(near.state_dict())
    near.pool = [far]
    assert set(near.state_dict()) == keys
    dist = lambda g: (g - last).norm(dim=-1)[:, valid]  # noqa: E731  [K, N]
    alone = GoalSampler(cfg)
    alone.load_state_dict(near.state_dict())
    assert (dist(alone.sample(hist, valid, 2)) < 2000).all()  # one member: every goal near
    pooled = dist(near.sample(hist, valid, 2, generator=torch.Generator().manual_seed(1))).sort(0).values
    assert (pooled[0] < 2000).all() and (pooled[1] > 2000).all()  # one centre per member's cloud
    raw = dist(near.sample(hist, valid, 4, cluster=False))
    assert (raw[0::2] < 2000).all() and (raw[1::2] > 2000).all()  # draw k from member k mod 2
    near.double()
    assert far.dec[-1].bias.dtype == torch.float64


def test_load_goal_sampler_needs_every_member(tmp_path):
    """A run whose config asks for a seed ensemble loads every member file, and one missing is a one-line
    ``DataError`` naming the file."""
    import dataclasses

    from bnsp_pyro.errors import DataError
    from inference.goals import GOAL_SAMPLER_FILE, load_goal_sampler, member_file

    cfg = dataclasses.replace(SMALL, members=3)
    for m in (0, 1):
        torch.save({"model": GoalSampler(cfg).state_dict()}, tmp_path / member_file(m))
    assert member_file(0) == GOAL_SAMPLER_FILE
    with pytest.raises(DataError, match="goal_sampler_m2.pt: missing"):
        load_goal_sampler(tmp_path, cfg)
    torch.save({"model": GoalSampler(cfg).state_dict()}, tmp_path / member_file(2))
    gs = load_goal_sampler(tmp_path, cfg)
    assert len(gs.pool) == 2 and not any(p.requires_grad for m in (gs, *gs.pool) for p in m.parameters())
    assert len(load_goal_sampler(tmp_path, dataclasses.replace(SMALL, members=1)).pool) == 0


def test_scale_augmentation_scales_offsets_about_the_last_observed_position():
    """``scale_about_last``: a constant-velocity walker scaled by s is the constant-velocity walker at s times the
    speed from the same last position (history, endpoint and neighbour offsets all times s)."""
    from models.goal_sampler import neighbour_offsets, scale_about_last

    pos, valid = toy(W=3, A=4)
    hist, goal = pos[:, :, :H_OBS], pos[:, :, -1]
    nbr, mask = neighbour_offsets(hist, valid, 3)
    s = torch.tensor([0.5, 1.0, 2.0])[:, None].expand(3, 4)
    h2, g2, n2 = scale_about_last(hist, goal, nbr, s)
    o = hist[:, :, -1]
    assert torch.equal(h2[:, :, -1], o)
    step = (hist[:, :, -1] - hist[:, :, -2]) * s[..., None]
    px = dict(atol=1e-3, rtol=1e-5)  # float32 positions of a few hundred px
    torch.testing.assert_close(h2[:, :, 1:] - h2[:, :, :-1], step[:, :, None].expand(-1, -1, H_OBS - 1, -1), **px)
    torch.testing.assert_close(g2, o + F * step, **px)  # still the constant-velocity endpoint, at the new speed
    torch.testing.assert_close(n2, nbr * s[..., None, None, None])
    torch.testing.assert_close(scale_about_last(hist, goal, None, torch.ones(3, 4))[1], goal)
    assert scale_about_last(hist, goal, None, s)[2] is None


def test_scale_augmented_phase0_trains_reproducibly_and_differs_from_unaugmented(tmp_path):
    import dataclasses

    from bnsp_pyro.data import load_split
    from models.goal_sampler import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    kw = dict(steps=4, batch_size=64, lr=1e-2, seed=0, log=lambda *a: None, progress=False, eval_every=2,
              val_agents=100, val_candidates=50)
    aug = dataclasses.replace(SMALL, scale_augment=0.69)
    a, _ = train_goal_sampler(train, val, aug, **kw)
    b, _ = train_goal_sampler(train, val, aug, **kw)
    c, _ = train_goal_sampler(train, val, SMALL, **kw)
    for (k, x), y, z in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
        assert torch.equal(x, y), k  # the augmentation draws from its own seeded generator per step
    assert any(not torch.equal(x, z) for x, z in zip(a.state_dict().values(), c.state_dict().values()))
