"""Goal sampler (phase 0): site shapes, a short fit, sampling under a forecast policy, goal reduction, no peeking at
the future, the layers."""
from __future__ import annotations

import ast
import dataclasses
from pathlib import Path
from types import SimpleNamespace

import pyro
import pytest
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO

from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.goal_reduction import (DECOLLIDE_ITERS, DECOLLIDE_NEIGHBOURS, DECOLLIDE_PX, KMEANS_ITERS,
                                      KMEDIANS_ITERS, decollide, kmeans, reduce_candidates)
from inference.goals import model_goals, sample_goals
from inference.phase0 import goal_batches
from inference.policy import ForecastPolicy
from models import sites as S
from models.goal_sampler import FORECAST_BUFFERS, GOAL_Z, GoalBatch, GoalSampler, GoalSamplerConfig

SMALL = GoalSamplerConfig(hist_hidden=(32,), feat_dim=16, enc_hidden=(32,), dec_hidden=(32,), z_dim=4)
POLICY = ForecastPolicy(num_candidates=200)  # the default goal fields with fewer candidates
F = 12  # future steps: the goal is p^{H-1} + F v for the constant-velocity toy
REPO = Path(__file__).resolve().parents[1]


def toy(W=16, A=4, seed=0):
    """Constant-velocity agents (px): goal = last observed position + F * last step."""
    g = torch.Generator().manual_seed(seed)
    start = torch.rand(W, A, 1, 2, generator=g) * 400
    step = (torch.rand(W, A, 1, 2, generator=g) - 0.5) * 20
    pos = start + step * torch.arange(H_OBS + F).view(1, 1, -1, 1)  # [W, A, T, 2]
    valid = torch.rand(W, A, generator=g) > 0.2
    valid[:, 0] = True
    return pos, valid


def policy(**kw) -> ForecastPolicy:
    return dataclasses.replace(POLICY, **kw)


def raw(k: int, **kw) -> ForecastPolicy:
    """K raw draws per agent (no reduction: ``num_candidates <= K``)."""
    return policy(num_candidates=k, **kw)


def means(gs, hist, valid):
    """One goal per agent at z = 0: the decoder means, free of draw order (a scale ForecastPolicy refuses)."""
    p = SimpleNamespace(latent_scale=0.0, num_candidates=1, reducer="kmeans", order_by_bearing=True, decollide=True)
    return sample_goals(gs, hist, valid, 1, p)


def gen(seed):
    return torch.Generator().manual_seed(seed)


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


def test_the_module_holds_learned_parameters_only_and_the_layers_hold():
    """No forecast-time choice is module state or a config field, and nothing below ``inference`` imports it."""
    gs = GoalSampler(SMALL)
    assert not set(FORECAST_BUFFERS) & set(gs.state_dict())
    fields = {f.name for f in dataclasses.fields(GoalSamplerConfig)}
    assert not fields & {"latent_scale", "latent_scales", "num_candidates", "cluster", "kmeans_iters", "reducer",
                         "reducers", "kmedians_iters", "order_by_bearing", "decollide", "decollide_px",
                         "decollide_neighbours", "decollide_iters"}
    for rel, banned in (("models/goal_sampler.py", ("inference",)),
                        ("bnsp_pyro/goal_reduction.py", ("inference", "models")),
                        ("bnsp_pyro/goal_features.py", ("inference", "models"))):
        tree = ast.parse((REPO / rel).read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module]
        assert not [m for m in names if m.split(".")[0] in banned], (rel, names)


def test_svi_learns_constant_velocity_and_sample_centres_on_it():
    torch.manual_seed(0)
    pyro.set_rng_seed(0)
    pyro.clear_param_store()
    pos, valid = toy()
    hist, _, goal = goal_batches(SimpleNamespace(pos=pos, scored=valid))
    gs = GoalSampler(GoalSamplerConfig(hist_hidden=(64,), feat_dim=32, enc_hidden=(32,), dec_hidden=(64,),
                                       z_dim=2, sigma_goal_px=5.0))
    batch = GoalBatch(hist, valid, goal)
    svi = SVI(gs.model, gs.guide, pyro.optim.Adam({"lr": 3e-3}), Trace_ELBO())
    first = sum(svi.evaluate_loss(batch) for _ in range(5)) / 5
    for _ in range(400):
        svi.step(batch)
    last = sum(svi.evaluate_loss(batch) for _ in range(5)) / 5
    assert last < first
    g = sample_goals(gs, hist, valid, 20, POLICY, generator=gen(1))  # [K, W, A, 2]
    err = (g.mean(0) - goal).norm(dim=-1)[valid]
    travel = (goal - hist[:, :, -1]).norm(dim=-1)[valid]
    assert err.mean() < 0.2 * travel.mean(), (err.mean(), travel.mean())


def test_sample_shape_finite_and_padding():
    pos, valid = toy(W=5, A=3)
    gs = GoalSampler(SMALL)
    for p in (POLICY, raw(7)):
        out = sample_goals(gs, pos[:, :, :H_OBS], valid, 7, p)
        assert out.shape == (7, 5, 3, 2) and torch.isfinite(out).all()
    # Agents that are not valid get their last observed position.
    assert torch.equal(out[:, ~valid], pos[:, :, H_OBS - 1][~valid].expand(7, -1, -1))


def test_kmeans_distinct_and_deterministic():
    x = torch.randn(6, 300, 2, generator=gen(0)) * 10
    a = kmeans(x, 20, 10, gen(3))
    b = kmeans(x, 20, 10, gen(3))
    assert a.shape == (6, 20, 2) and torch.equal(a, b)
    d = torch.cdist(a, a) + torch.eye(20) * 1e9
    assert (d.min(-1).values > 1e-4).all()  # K distinct centres per batch row
    assert torch.equal(reduce_candidates(x, 20, "kmeans", gen(3)), kmeans(x, 20, KMEANS_ITERS, gen(3)))
    assert torch.equal(reduce_candidates(x, 20, "kmedians", gen(3)),
                       kmeans(x, 20, KMEANS_ITERS, gen(3), median_iters=KMEDIANS_ITERS))
    gs = GoalSampler(SMALL)
    pos, valid = toy(W=4, A=3)
    s1 = sample_goals(gs, pos[:, :, :H_OBS], valid, 20, POLICY, generator=gen(5))
    s2 = sample_goals(gs, pos[:, :, :H_OBS], valid, 20, POLICY, generator=gen(5))
    assert torch.equal(s1, s2)
    cent = s1.permute(1, 2, 0, 3)[valid]  # [B, K, 2]
    assert ((torch.cdist(cent, cent) + torch.eye(20) * 1e9).min(-1).values > 1e-6).all()


def test_sampler_never_reads_the_future():
    pos, valid = toy(W=4, A=3)
    poisoned = pos.clone()
    poisoned[:, :, H_OBS:] = float("nan")
    hist, v, _ = goal_batches(SimpleNamespace(pos=poisoned, scored=valid))
    gs = GoalSampler(SMALL)
    out = sample_goals(gs, hist, v, 10, POLICY, generator=gen(0))
    clean = sample_goals(gs, pos[:, :, :H_OBS], valid, 10, POLICY, generator=gen(0))
    assert torch.isfinite(out).all() and torch.equal(out, clean)


@pytest.mark.parametrize("rotate", [False, True])
def test_translation_invariance(rotate):
    pos, valid = toy(W=3, A=2)
    gs = GoalSampler(dataclasses.replace(SMALL, rotate=rotate))
    shift = torch.tensor([123.0, -45.0])
    a = sample_goals(gs, pos[:, :, :H_OBS], valid, 5, raw(5), generator=gen(0))
    b = sample_goals(gs, pos[:, :, :H_OBS] + shift, valid, 5, raw(5), generator=gen(0))
    torch.testing.assert_close(b[:, valid], a[:, valid] + shift, atol=1e-3, rtol=0)


def test_model_goals_runs_one_generator_through_its_calls():
    """``model_goals`` draws from the observed history with the policy's fields; its one seeded generator runs on
    through successive chunks, as the test forecast draws them."""
    from bnsp_pyro.data import load_split
    from inference.goals import observed_history

    win = load_split("synthetic", "val").index(slice(0, 6))
    gs = GoalSampler(SMALL)
    fn = model_goals(gs, POLICY, seed=4)
    a, b = fn(win.index(slice(0, 3)), 5), fn(win.index(slice(3, 6)), 5)
    g = gen(4)
    for part, got in ((win.index(slice(0, 3)), a), (win.index(slice(3, 6)), b)):
        hist, rolled = observed_history(part)
        assert torch.equal(got, sample_goals(gs, hist, rolled, 5, POLICY, generator=g))
    assert not torch.equal(model_goals(gs, policy(latent_scale=0.5), seed=4)(win.index(slice(0, 3)), 5), a)


def test_phase0_trains_checkpoints_resumes_and_scores_latent_scales(tmp_path):
    """Phase 0 returns the best validation weights, frozen, in a checkpoint without forecast-time buffers; resuming a
    finished phase changes nothing; :func:`latent_scale_scores` at scale 1 is phase 0's own validation score."""
    from bnsp_pyro.data import load_split
    from inference.fit import Checkpoint
    from inference.phase0 import latent_scale_scores, train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    ckpt = Checkpoint(tmp_path / "ckpt.pt", GoalSampler(SMALL))
    kw = dict(steps=6, batch_size=64, lr=1e-3, seed=0, log=lambda *a: None, progress=False, eval_every=3,
              val_agents=100, val_candidates=50)
    gs, st = train_goal_sampler(train, val, SMALL, ckpt=ckpt, **kw)
    assert st["step"] == 6 and st["done"]
    assert (tmp_path / "ckpt.pt").exists() and not any(p.requires_grad for p in gs.parameters())
    saved = torch.load(tmp_path / "ckpt.pt", map_location="cpu", weights_only=True)["model"]
    assert not set(FORECAST_BUFFERS) & set(saved)
    scores = latent_scale_scores(gs, val, (0.5, 1.0), seed=0, val_agents=100, val_candidates=50)
    assert list(scores) == [0.5, 1.0] and scores[1.0] == st["best_score"]
    ens = GoalSampler(SMALL, members=2)  # the whole ensemble is scored: a second member changes the scores
    ens.load_member_states([gs.member_states()[0], GoalSampler(SMALL).state_dict()])
    both = latent_scale_scores(ens, val, (0.5, 1.0), seed=0, val_agents=100, val_candidates=50)
    assert both != scores and both == latent_scale_scores(ens, val, (0.5, 1.0), seed=0, val_agents=100,
                                                          val_candidates=50)
    med = latent_scale_scores(gs, val, (1.0,), seed=0, val_agents=100, val_candidates=50, reducer="kmedians")
    assert med[1.0] != scores[1.0]  # the reducer is the caller's (the policy passes the forecast's)
    again = Checkpoint(tmp_path / "ckpt.pt", GoalSampler(SMALL))  # resume: the phase is already done
    gs2, st2 = train_goal_sampler(train, val, SMALL, ckpt=again, **kw)
    assert st2["best_step"] == st["best_step"]
    for (k, x), y in zip(gs.state_dict().items(), gs2.state_dict().values()):
        assert torch.equal(x, y), k


def test_goals_ordered_by_bearing_in_the_heading_frame():
    """Each agent's K goals come sorted by bearing from its own heading (the joint-sample coupling), and the
    ordering is a permutation: the same set of goals as unordered sampling."""
    from bnsp_pyro.goal_features import heading_frame

    pos, valid = toy(W=4, A=3)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SMALL)
    a = sample_goals(gs, hist, valid, 9, policy(num_candidates=100, decollide=False), generator=gen(2))
    b = sample_goals(gs, hist, valid, 9, policy(num_candidates=100, decollide=False, order_by_bearing=False),
                     generator=gen(2))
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
    g = gen(0)
    centres = torch.randn(8, 5, 2, generator=g) * 50
    heavy = torch.distributions.StudentT(1.5).sample((8, 400, 2)) * 4  # long-tailed clusters
    pts = centres[:, torch.randint(5, (400,), generator=g)] + heavy  # [8, 400, 2]

    def summed(c):
        return torch.cdist(pts, c).min(-1).values.sum(-1)  # [8]

    km = kmeans(pts, 5, 10, gen(1))
    kmed = kmeans(pts, 5, 10, gen(1), median_iters=10)
    assert (summed(kmed) <= summed(km) + 1e-3).all() and (summed(kmed) < summed(km) - 1e-3).any()


def test_the_reducer_is_the_policys_and_older_checkpoints_with_forecast_buffers_load(tmp_path):
    """A checkpoint that kept ``latent_scale`` / ``use_kmedians`` as buffers loads (those two keys are dropped: they
    are not weights) and samples exactly as one without them; any other unexpected key still fails. The reducer
    comes from the policy, and an unknown one is refused."""
    from bnsp_pyro.errors import DataError
    from inference.goals import load_goal_sampler

    pos, valid = toy(W=4, A=3)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SMALL)
    state = {**gs.state_dict(), "latent_scale": torch.tensor(0.8), "use_kmedians": torch.tensor(True)}
    old = GoalSampler(SMALL)
    old.load_state_dict(state)
    a = sample_goals(old, hist, valid, 6, policy(reducer="kmeans"), generator=gen(4))
    assert torch.equal(a, sample_goals(gs, hist, valid, 6, policy(reducer="kmeans"), generator=gen(4)))
    assert not torch.equal(a, sample_goals(old, hist, valid, 6, policy(reducer="kmedians"), generator=gen(4)))
    with pytest.raises(RuntimeError, match="Unexpected"):
        GoalSampler(SMALL).load_state_dict({**gs.state_dict(), "something_else": torch.tensor(1.0)})
    torch.save({"model": state}, tmp_path / "goal_sampler.pt")  # a run directory written with the buffers
    loaded = load_goal_sampler(tmp_path, dataclasses.replace(SMALL, members=1))
    assert torch.equal(sample_goals(loaded, hist, valid, 6, policy(reducer="kmeans"), generator=gen(4)), a)
    bad = SimpleNamespace(**{**POLICY.__dict__, "reducer": "kmeans++"})
    with pytest.raises(ValueError, match="reducer"):
        sample_goals(gs, hist, valid, 6, bad)
    with pytest.raises(DataError, match="reducer"):
        ForecastPolicy(reducer="median")


def test_random_draws_use_the_generators_device_then_move():
    """``--device cuda`` plumbing: CUDA refuses a CPU generator in ``torch.randn(..., device="cuda")``, so the
    sampler draws on the generator's device and moves the numbers (checked here with the meta device and a
    spy; the meta device itself accepts any generator). A seeded CPU generator gives the same numbers as
    plain ``torch.randn``, and k-means on another device keeps its tensors there."""
    from bnsp_pyro.goal_features import draw

    seen = []

    def spy(*args, generator, device):
        seen.append(torch.device(device))
        return torch.randn(*args, generator=generator, device=device)

    out = draw(spy, (3, 2), generator=gen(0), device="meta")
    assert seen == [torch.device("cpu")] and out.device.type == "meta" and out.shape == (3, 2)
    a = draw(torch.randn, (5,), generator=gen(1), device="cpu")
    torch.testing.assert_close(a, torch.randn(5, generator=gen(1)))
    c = kmeans(torch.randn(4, 50, 2).to("meta"), 3, 2, gen(0), median_iters=2)
    assert c.device.type == "meta" and c.shape == (4, 3, 2)


SOCIAL = dataclasses.replace(SMALL, social_neighbours=3, nbr_hidden=(16,))


def test_neighbour_offsets_known_answer_absent_agents_and_chunks(monkeypatch):
    """Agents on a line at x = 0, 1, 3, 10 (last frame; each moved +1 in x over the last step): agent 0's
    nearest are 1, 2, 3 in that order; an agent that is not present is never a neighbour, nor is the agent
    itself; unused slots are masked and zero. Blocks of windows give the same answer as one pass."""
    import bnsp_pyro.goal_features as gf

    x = torch.tensor([0.0, 1.0, 3.0, 10.0])
    hist = torch.zeros(1, 4, H_OBS, 2)
    hist[..., 0] = x.view(1, 4, 1) + torch.arange(H_OBS).float() - (H_OBS - 1)  # ends at x at frame H-1
    present = torch.tensor([[True, True, True, True]])
    off, mask = gf.neighbour_offsets(hist, present, 3)
    assert off.shape == (1, 4, 3, 2, 2) and mask.all()
    torch.testing.assert_close(off[0, 0, :, 1, 0], torch.tensor([1.0, 3.0, 10.0]))  # at frame H-1
    torch.testing.assert_close(off[0, 0, :, 0, 0], torch.tensor([0.0, 2.0, 9.0]))  # at frame H-2
    torch.testing.assert_close(off[0, 3, :, 1, 0], torch.tensor([-7.0, -9.0, -10.0]))
    present[0, 1] = False
    off, mask = gf.neighbour_offsets(hist, present, 3)
    assert mask[0, 0].tolist() == [True, True, False] and (off[0, 0, 2] == 0).all()
    torch.testing.assert_close(off[0, 0, :2, 1, 0], torch.tensor([3.0, 10.0]))
    assert not mask[0, 1].any()  # the absent agent's own slots too (it is not scored at prediction)
    off5, mask5 = gf.neighbour_offsets(hist, present, 5)  # more slots than other agents
    assert off5.shape == (1, 4, 5, 2, 2) and mask5.sum().item() == 3 * 2
    pos, valid = toy(W=9, A=5)
    full = gf.neighbour_offsets(pos[:, :, :H_OBS], valid, 3)
    monkeypatch.setattr(gf, "NBR_CHUNK_WINDOWS", 2)
    blocks = gf.neighbour_offsets(pos[:, :, :H_OBS], valid, 3)
    assert torch.equal(full[0], blocks[0]) and torch.equal(full[1], blocks[1])


def test_social_sampler_is_rotation_equivariant_and_reads_only_present_neighbours():
    """Rotating and shifting the whole scene rotates and shifts every agent's goals (the neighbour code is
    taken in each agent's heading frame); permuting the agents permutes the goals; the goals depend on the
    present neighbours and not on an absent agent's (padding) positions."""
    torch.manual_seed(0)
    pos, valid = toy(W=3, A=4, seed=1)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SOCIAL)
    a = sample_goals(gs, hist, valid, 6, raw(6), generator=gen(0))
    th = torch.tensor(0.7)
    Rm = torch.stack([torch.stack([th.cos(), -th.sin()]), torch.stack([th.sin(), th.cos()])])
    shift = torch.tensor([50.0, -20.0])
    b = sample_goals(gs, hist @ Rm.T + shift, valid, 6, raw(6), generator=gen(0))
    torch.testing.assert_close(b[:, valid], (a @ Rm.T + shift)[:, valid], atol=1e-3, rtol=0)
    perm = torch.tensor([2, 0, 3, 1])
    a0 = means(gs, hist, valid)
    p0 = means(gs, hist[:, perm], valid[:, perm])
    torch.testing.assert_close(p0, a0[:, :, perm], atol=1e-4, rtol=0)
    w = int((valid.sum(1) >= 2).nonzero()[0])  # a window with two present agents i, j
    i, j = valid[w].nonzero().squeeze(-1)[:2].tolist()
    moved = hist.clone()
    moved[w, j] += 40.0
    c0 = means(gs, moved, valid)
    assert (c0[0, w, i] - a0[0, w, i]).abs().max() > 1e-3  # i's goal moved with its neighbour
    absent = (~valid).nonzero()[0].tolist()
    ghost = hist.clone()
    ghost[absent[0], absent[1]] = 1e4  # an absent agent's (padding) positions
    torch.testing.assert_close(means(gs, ghost, valid)[:, valid], a0[:, valid])
    with pytest.raises(ValueError, match="neighbour"):
        gs.encode(hist)


def test_social_sampler_trains():
    from bnsp_pyro.data import load_split
    from inference.phase0 import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    gs, st = train_goal_sampler(train, val, SOCIAL, steps=4, batch_size=64, seed=0, log=lambda *a: None,
                                progress=False, eval_every=2, val_agents=100, val_candidates=50)
    assert st["step"] == 4 and hasattr(gs, "nbr_enc")


def _line_cost_bruteforce(goals, last, valid, pair_px, m, steps=4000):
    """J of :func:`bnsp_pyro.goal_reduction.decollide` from densely sampled straight paths (an independent
    computation: positions at many s in [1/F, 1], the minimum distance taken over them)."""
    from bnsp_pyro.goal_features import nearest_agents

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
    g = gen(3)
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


def test_policy_decollides_by_default_without_changing_any_agents_goals():
    """``ForecastPolicy.decollide`` (on by default) only re-orders the bearing-ordered goals, with the fixed
    decollide settings; ``decollide=False`` overrides the policy."""
    pos, valid = toy(W=6, A=6, seed=4)
    hist = pos[:, :, :H_OBS]
    gs = GoalSampler(SMALL)
    assert ForecastPolicy().decollide
    a = sample_goals(gs, hist, valid, 8, policy(num_candidates=100), generator=gen(1))
    b = sample_goals(gs, hist, valid, 8, policy(num_candidates=100, decollide=False), generator=gen(1))
    c = sample_goals(gs, hist, valid, 8, policy(num_candidates=100), generator=gen(1), decollide=False)
    expected, _ = decollide(b, hist[:, :, -1], valid, DECOLLIDE_PX, DECOLLIDE_NEIGHBOURS, DECOLLIDE_ITERS)
    assert torch.equal(a, expected) and torch.equal(b, c)
    torch.testing.assert_close(a[:, valid].sort(0).values, b[:, valid].sort(0).values)


def _two_clouds() -> GoalSampler:
    """Two members: the second's goals lie about 50 L = 5000 px from the agent, the first's near it."""
    near, far = GoalSampler.from_seeds(SMALL, [0]), GoalSampler.from_seeds(SMALL, [1])
    with torch.no_grad():
        far.dec[-1].bias += 50.0
    ens = GoalSampler(SMALL, members=2)
    ens.load_member_states([near.state_dict(), far.state_dict()])
    return ens


def test_seed_ensemble_pools_every_members_candidates():
    """A seed ensemble (``members`` > 1): every member draws ``num_candidates`` in one batched pass and the reducer
    sees them all; without a reducer the k-th raw draw is member k mod S's."""
    p = policy(order_by_bearing=False, decollide=False, num_candidates=100)
    pos, valid = toy(W=4, A=3)
    hist, last = pos[:, :, :H_OBS], pos[:, :, H_OBS - 1]
    ens = _two_clouds()
    dist = lambda g: (g - last).norm(dim=-1)[:, valid]  # noqa: E731  [K, N]
    assert (dist(sample_goals(ens.select([0]), hist, valid, 2, p)) < 2000).all()  # one member: every goal near
    pooled = dist(sample_goals(ens, hist, valid, 2, p, generator=gen(1))).sort(0).values
    assert (pooled[0] < 2000).all() and (pooled[1] > 2000).all()  # one centre per member's cloud
    rawd = dist(sample_goals(ens, hist, valid, 4, dataclasses.replace(p, num_candidates=4)))
    assert (rawd[0::2] < 2000).all() and (rawd[1::2] > 2000).all()  # draw k from member k mod 2
    ens.double()
    assert ens.dec[-1].bias.dtype == torch.float64


def test_batched_candidates_are_each_members_own_shapes_seeds_and_independence():
    """The batched draw: [b, S, n, 2]; member s's candidates are exactly what member s alone draws from the same z
    (so no member reads another's weights), and the same generator state gives the same candidates."""
    from bnsp_pyro.goal_features import neighbour_offsets, to_px

    pos, valid = toy(W=3, A=4)
    nb, nm = neighbour_offsets(pos[:, :, :H_OBS], valid, SMALL.social_neighbours)
    hist, nb, nm = pos[:, :, :H_OBS][valid], nb[valid], nm[valid]  # [b, H, 2], [b, M, 2, 2], [b, M]
    ens = _two_clouds()
    g, origin, R = ens.candidates(hist, nb, nm, 7, generator=gen(3))
    assert g.shape == (hist.shape[0], 2, 7, 2) and origin.shape == (hist.shape[0], 2) and R.shape[-2:] == (2, 2)
    assert torch.equal(g, ens.candidates(hist, nb, nm, 7, generator=gen(3))[0])  # seeded: reproducible
    assert not torch.equal(g, ens.candidates(hist, nb, nm, 7, generator=gen(4))[0])
    z = torch.randn(2, 7, hist.shape[0], SMALL.z_dim, generator=gen(3))  # the draw candidates() makes
    for s in range(2):
        one = ens.select([s])
        c, o, r = one.encode(hist[None], nb[None], nm[None])
        y = one.decode(z[s:s + 1], c[:, None])  # [1, n, b, 2]
        alone = to_px(y[0], o[0], r[0], SMALL.length_scale_px).transpose(0, 1)  # [b, n, 2]
        torch.testing.assert_close(g[:, s], alone)
    other = _two_clouds()
    with torch.no_grad():
        for prm in other.parameters():
            prm[1].add_(torch.randn_like(prm[1]))  # change member 1 only
    g2 = other.candidates(hist, nb, nm, 7, generator=gen(3))[0]
    assert torch.equal(g2[:, 0], g[:, 0]) and not torch.equal(g2[:, 1], g[:, 1])


def _tiny_phase0(seeds, **over):
    from bnsp_pyro.data import load_split
    from inference.phase0 import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    kw = dict(steps=4, batch_size=64, lr=1e-2, seed=0, log=lambda *a: None, progress=False, eval_every=2,
              val_agents=100, val_candidates=50, seeds=seeds)
    kw.update(over)
    return train_goal_sampler(train, val, SMALL, **kw)


def test_ensemble_training_one_batched_model_shapes_independence_and_seeds():
    """Phase 0 trains S members as one model: the site shapes carry the members plate; each member's weights are
    the same whatever the other members are (its own seed, batches and gradient); the same seeds give the same
    ensemble; and its first member is initialised as one sampler built from that seed."""
    from inference.phase0 import PACK_PER_ROW

    a, st = _tiny_phase0((0, 1))
    assert a.num_members == 2 and a.log_sigma_excess.shape == (2,) and st["step"] == 4
    assert not any(p.requires_grad for p in a.parameters())
    b, _ = _tiny_phase0((0, 1))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))  # seeded
    # Member 1 from another seed: member 0 must not notice (validated once, at the end: the kept step is the
    # pooled ensemble's best, which both members share).
    a, _ = _tiny_phase0((0, 1), eval_every=4)
    c, _ = _tiny_phase0((0, 7), eval_every=4)
    for k, x in a.state_dict().items():
        torch.testing.assert_close(x[0], c.state_dict()[k][0], rtol=0, atol=1e-6, msg=k)
    assert any(not torch.allclose(x[1], c.state_dict()[k][1]) for k, x in a.state_dict().items())
    init = GoalSampler.from_seeds(SMALL, (0, 1)).member_states()[0]
    torch.manual_seed(0)
    assert all(torch.equal(init[k], v) for k, v in GoalSampler(SMALL).state_dict().items())
    # The batch and the sites: [S, W, A, ...] with the members plate at dim -4.
    pos, valid = toy(W=2, A=PACK_PER_ROW)
    ens = GoalSampler(SMALL, members=3)
    batch = GoalBatch(pos[None, :, :, :H_OBS].expand(3, -1, -1, -1, -1), valid.expand(3, -1, -1),
                      pos[None, :, :, -1].expand(3, -1, -1, -1), num_windows=20)
    guide_tr = poutine.trace(ens.guide).get_trace(batch)
    model_tr = poutine.trace(poutine.replay(ens.model, trace=guide_tr)).get_trace(batch)
    shapes = {n: tuple(x["fn"].batch_shape) for n, x in model_tr.nodes.items() if x["type"] == "sample"
              and n in (GOAL_Z, S.GOAL)}
    assert shapes == {GOAL_Z: (3, 2, PACK_PER_ROW, 1), S.GOAL: (3, 2, PACK_PER_ROW, 1)}
    # one member's loss has no gradient in another member's weights
    lp = model_tr.nodes[S.GOAL]["fn"].log_prob(model_tr.nodes[S.GOAL]["value"])[0].sum()
    grads = torch.autograd.grad(lp, [ens.dec[-1].weight], allow_unused=True)[0]
    assert grads[0].abs().sum() > 0 and grads[1:].abs().sum() == 0


def test_load_goal_sampler_reads_the_whole_ensemble_from_one_file(tmp_path):
    """A run's goal sampler is one file holding every member; a file for another ensemble size or another config
    is a one-line ``DataError`` naming the file."""
    from bnsp_pyro.errors import DataError
    from inference.goals import GOAL_SAMPLER_FILE, load_goal_sampler

    cfg = dataclasses.replace(SMALL, members=3)
    torch.save({"model": GoalSampler(cfg, members=3).state_dict()}, tmp_path / GOAL_SAMPLER_FILE)
    gs = load_goal_sampler(tmp_path, cfg)
    assert gs.num_members == 3 and not any(p.requires_grad for p in gs.parameters())
    with pytest.raises(DataError, match=f"{GOAL_SAMPLER_FILE}: its parameters do not fit .* 1 member"):
        load_goal_sampler(tmp_path, dataclasses.replace(SMALL, members=1))
    torch.save({"model": GoalSampler(SOCIAL, members=3).state_dict()}, tmp_path / GOAL_SAMPLER_FILE)
    with pytest.raises(DataError, match=f"{GOAL_SAMPLER_FILE}: its parameters do not fit"):
        load_goal_sampler(tmp_path, cfg)


def test_goals_key_follows_the_policys_goal_fields(tmp_path):
    """The cached test goals are keyed on the goal fields of the policy (not on the gain or velocity window)."""
    from bnsp_pyro.data import load_split
    from inference.goals import GOAL_SAMPLER_FILE, goals_key

    win = load_split("synthetic", "val").index(slice(0, 2))
    cfg = dataclasses.replace(SMALL, members=1)
    torch.save({"model": GoalSampler(cfg).state_dict()}, tmp_path / GOAL_SAMPLER_FILE)

    def key(**kw):
        return goals_key(tmp_path, win, cfg, policy(**kw), 20, 0, 32)

    assert key()["policy"] == {"latent_scale": 1.0, "num_candidates": 200, "reducer": "kmedians",
                               "order_by_bearing": True, "decollide": True}
    for kw in ({"latent_scale": 0.8}, {"num_candidates": 300}, {"reducer": "kmeans"}, {"order_by_bearing": False},
               {"decollide": False}):
        assert key(**kw) != key()
    assert key(goal_gains={1: 1.5}) == key()


def test_scale_augmentation_scales_offsets_about_the_last_observed_position():
    """``scale_about_last``: a constant-velocity walker scaled by s is the constant-velocity walker at s times the
    speed from the same last position (history, endpoint and neighbour offsets all times s)."""
    from bnsp_pyro.goal_features import neighbour_offsets, scale_about_last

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


def test_scale_augmented_phase0_trains_reproducibly_and_differs_from_unaugmented():
    from bnsp_pyro.data import load_split
    from inference.phase0 import train_goal_sampler

    win = load_split("synthetic", "val")
    train, val = win.index(slice(0, 40)), win.index(slice(40, 60))
    kw = dict(steps=4, batch_size=64, lr=1e-2, seed=0, log=lambda *a: None, progress=False, eval_every=2,
              val_agents=100, val_candidates=50)
    aug = dataclasses.replace(SMALL, scale_augment=0.69)
    plain = dataclasses.replace(SMALL, scale_augment=0.0)
    a, _ = train_goal_sampler(train, val, aug, **kw)
    b, _ = train_goal_sampler(train, val, aug, **kw)
    c, _ = train_goal_sampler(train, val, plain, **kw)
    for (k, x), y, z in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
        assert torch.equal(x, y), k  # the augmentation draws from its own seeded generator per step
    assert any(not torch.equal(x, z) for x, z in zip(a.state_dict().values(), c.state_dict().values()))
