"""Pyro model/guide pairs (models.bnsp, models.residual) and the checkpoint of inference.fit.

Tiny batches (3 synthetic windows) with the default, paper-sized networks. Torch runs single-threaded
here: on a busy 2-core machine intra-op threading makes the LSTM cells ~100x slower.
"""
from __future__ import annotations

import dataclasses
import math

import pyro
import pytest
import torch
from pyro import poutine
from pyro.infer import SVI, Trace_ELBO

from bnsp_pyro import physics
from bnsp_pyro.data.synthetic import synthetic_split
from bnsp_pyro.nets import k_col_law, underlying_normal
from bnsp_pyro.obstacles import grid_for_scenes
from inference.fit import Checkpoint, save_atomic
from models import sites as S
from models.bnsp import BNSP, BNSPConfig, RolloutBatch, rollout_batch, sample_posterior_predictive, true_goals
from models.residual import residual_guide, residual_model, teacher_forced

F = 12
Z_DIM = 16
STEPS = range(1, F + 1)
LATENTS = {S.K_ENV, *(S.step_site(S.K_GOAL, t) for t in STEPS), *(S.step_site(S.K_COL, t) for t in STEPS)}
Z_SITES = {S.step_site(S.Z_RESIDUAL, t) for t in STEPS}
PLATES = {S.WINDOWS_PLATE, S.AGENTS_PLATE, S.NEIGHBOURS_PLATE}
pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")


@pytest.fixture(scope="module")
def train_split():
    win = synthetic_split("train")
    return win, grid_for_scenes(win.scenes)


@pytest.fixture(scope="module")
def windows(train_split):
    """3 training windows of different agent counts (so the batch has padding agents)."""
    win, grid = train_split
    counts = win.rolled.sum(1)
    big = int(torch.argmax(counts[:40]))
    small = [i for i in range(40) if 2 <= counts[i] < counts[big]][:2]
    sub = win.index(torch.tensor([big, *small]))
    assert (~sub.rolled).any()
    return sub, grid, len(win)


def _batch(windows, **kw) -> RolloutBatch:
    win, grid, n = windows
    return rollout_batch(win, grid, num_windows=n, **kw)


def _sample_sites(tr) -> dict:
    return {name: site for name, site in tr.nodes.items()
            if site["type"] == "sample" and name not in PLATES}


def _params(model: BNSP) -> dict:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def _changed(before: dict, model: BNSP) -> set:
    return {n for n, p in model.named_parameters() if not torch.equal(before[n], p.detach())}


# ---------------------------------------------------------------------------------------- traces
@pytest.mark.parametrize("residual", [False, True])
def test_model_and_guide_trace_the_same_latents_with_documented_shapes(windows, residual):
    pyro.set_rng_seed(0)
    m = BNSP()
    rb = _batch(windows)
    W, A = rb.valid.shape
    N = physics.num_neighbour_slots(A, m.cfg.physics)
    guide_tr = poutine.trace(m.guide).get_trace(rb, residual=residual)
    model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(rb, residual=residual)
    g, mo = _sample_sites(guide_tr), _sample_sites(model_tr)

    # with the residual (forecasting), the guide draws z from the model's prior so that both roll out the
    # same states; phase 2 trains z's amortised guide separately (models.residual)
    assert set(g) == LATENTS | (Z_SITES if residual else set())
    latent_model = {n for n, s in mo.items() if not s["is_observed"]}
    assert latent_model == LATENTS | (Z_SITES if residual else set())
    for name in set(g):  # replay: the model's latents are the guide's draws
        assert torch.equal(mo[name]["value"], g[name]["value"])

    def shape(site):
        return tuple(site["fn"].batch_shape), tuple(site["fn"].event_shape)

    for tr in (g, mo):
        assert shape(tr[S.K_ENV]) == ((), ())
        for t in STEPS:
            assert shape(tr[S.step_site(S.K_GOAL, t)]) == ((W, A, 1), ())
            assert shape(tr[S.step_site(S.K_COL, t)]) == ((W, A, N), ())
            plates = {f.name for f in tr[S.step_site(S.K_COL, t)]["cond_indep_stack"]}
            assert plates == PLATES
    for t in STEPS:
        pos = mo[S.step_site(S.POS, t)]
        assert pos["is_observed"] and shape(pos) == ((W, A, 1), (2,))
        if residual:
            assert shape(mo[S.step_site(S.Z_RESIDUAL, t)]) == ((W, A, 1), (Z_DIM,))
    # the windows plate is subsampled: local terms are scaled by N / B
    assert model_tr.nodes[S.WINDOWS_PLATE]["value"].numel() == W
    assert model_tr.nodes[S.step_site(S.POS, 1)]["scale"] == pytest.approx(windows[2] / W)
    assert model_tr.nodes[S.K_ENV]["scale"] == 1.0  # global
    assert math.isfinite(float(model_tr.log_prob_sum().detach() - guide_tr.log_prob_sum().detach()))


@pytest.mark.parametrize("family", ["lognormal", "normal"])
def test_k_col_sites_follow_the_configured_law(windows, family):
    """Prior and guide of every k_col_t are the configured law; a guide pushed towards attraction attracts under the
    paper's Normal and still only repels under the lognormal."""
    from dataclasses import replace

    from models.bnsp import BNSPConfig, PriorConfig

    pyro.set_rng_seed(0)
    m = BNSP(replace(BNSPConfig(), priors=PriorConfig(k_col_family=family)))
    with torch.no_grad():  # a guide that has learned to attract: a mean 4 prior sds below the prior's
        m.col_net.dec[-1].bias[0] = -4.0
    rb = _batch(windows)
    guide_tr = poutine.trace(m.guide).get_trace(rb)
    model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(rb)
    want = torch.distributions.LogNormal if family == "lognormal" else torch.distributions.Normal
    draws = []
    for tr in (guide_tr, model_tr):
        for t in STEPS:
            site = tr.nodes[S.step_site(S.K_COL, t)]
            law = site["fn"].base_dist
            assert isinstance(law, want), type(law)
            draws.append(site["value"][site["fn"]._mask])
    prior = model_tr.nodes[S.step_site(S.K_COL, 1)]["fn"].base_dist
    assert float(prior.mean.flatten()[0]) == pytest.approx(1.0) and float(prior.stddev.flatten()[0]) == pytest.approx(0.5)
    draws = torch.cat(draws)
    assert draws.numel() > 50
    assert bool((draws > 0).all()) if family == "lognormal" else bool((draws < 0).any())


# ---------------------------------------------------------------------------------------- phase 1
def _group_names(model: BNSP, group: str) -> set:
    ids = {id(p) for p in model.parameter_groups()[group]}
    return {n for n, p in model.named_parameters() if id(p) in ids}


def test_parameter_groups_partition_the_module():
    m = BNSP()
    groups = {g: _group_names(m, g) for g in m.parameter_groups()}
    names = {n for n, _ in m.named_parameters()}
    assert set().union(*groups.values()) == names
    assert sum(map(len, groups.values())) == len(names)
    population = m.cfg.learn_population  # the goal group owns k_goal's population law, the collision group k_col's
    assert groups["goal"] == {n for n in names if n.startswith("goal_net.")} | ({"goal_population"} if population else set())
    assert ("col_population" in groups["collision_env"]) == population
    assert {n for n in names if n.startswith("col_net.")} < groups["collision_env"]
    assert {"log_sigma_env"} < groups["collision_env"]
    # the observation scale is fixed at 1 px (paper) unless learn_sigma_obs
    assert "log_sigma_obs" in (groups["collision_env"] if m.cfg.learn_sigma_obs else groups["fixed"])
    assert {n for n in names if n.startswith("cvae.")} < groups["cvae"]


@pytest.mark.parametrize("group", ["goal", "collision_env"])
def test_phase1_svi_steps_train_only_the_chosen_group(windows, group):
    pyro.set_rng_seed(1)
    pyro.clear_param_store()
    m = BNSP()
    rb = _batch(windows)
    before = _params(m)
    mu_env = float(m.mu_env.detach())
    m.train_only(group)
    svi = SVI(m.model, m.guide, pyro.optim.ClippedAdam({"lr": 1e-3}), loss=Trace_ELBO())
    losses = [svi.step(rb) for _ in range(2)]
    assert all(math.isfinite(x) for x in losses)
    changed = _changed(before, m)
    owned = _group_names(m, group)
    assert changed, f"train_only({group!r}) changed no parameter"
    assert changed <= owned, sorted(changed - owned)
    if group == "collision_env":
        assert float(m.mu_env.detach()) != mu_env
        assert ("log_sigma_obs" in changed) == m.cfg.learn_sigma_obs
        assert any(n.startswith("col_net.") for n in changed)
    else:
        assert float(m.mu_env.detach()) == mu_env


def test_fit_alternation_keeps_the_frozen_group_exactly_fixed(windows, tmp_path):
    """Algorithm 1 alternates: on a goal-network step the collision group must not move at all (Adam
    would keep stepping it on its momentum if a frozen parameter ever reached the optimiser)."""
    from inference.fit import PhaseSpec, fit

    pyro.set_rng_seed(5)
    m = BNSP()
    rb = _batch(windows)
    snaps = []

    def batches(step):
        snaps.append(_params(m))  # the parameters before step `step`
        return rb

    spec = PhaseSpec("phase1", m.model, m.guide, [("goal",), ("collision_env",)], 1e-2, batches,
                     lambda: {"score": 0.0}, num_steps=4, eval_every=100, checkpoint_every=100)
    fit(m, spec, Checkpoint(tmp_path / "c.pt", m), m.train_only, log=lambda *_: None, progress=False)
    snaps.append(_params(m))
    for step in range(4):
        trained = ("goal", "collision_env")[step % 2]
        changed = {n for n in snaps[step] if not torch.equal(snaps[step][n], snaps[step + 1][n])}
        assert changed, step
        assert changed <= _group_names(m, trained), (step, sorted(changed - _group_names(m, trained)))


# ---------------------------------------------------------------------------------------- phase 2
def test_phase2_leaves_every_phase1_parameter_bit_identical(windows):
    pyro.set_rng_seed(2)
    pyro.clear_param_store()
    m = BNSP()
    win, grid, _ = windows
    data = teacher_forced(m, win, grid)
    W, A, _ = data.mask.shape
    assert data.p_bar.shape == (W, A, F, 2) and data.recent.shape == (W, A, F, m.cfg.residual_history + 1, 2)
    assert torch.isfinite(data.residual).all() and not data.residual[~data.mask].any()
    before = _params(m)
    m.train_only("cvae")
    svi = SVI(lambda d: residual_model(m, d), lambda d: residual_guide(m, d),
              pyro.optim.ClippedAdam({"lr": 1e-3}), loss=Trace_ELBO())
    losses = [svi.step(data) for _ in range(3)]
    assert all(math.isfinite(x) for x in losses)
    changed = _changed(before, m)
    cvae = {n for n, _ in m.named_parameters() if n.startswith("cvae.") or n == "log_sigma_residual"}
    assert changed and changed <= cvae
    assert "log_sigma_residual" in changed
    for n, p in m.named_parameters():
        if n not in cvae:
            assert torch.equal(before[n], p.detach()), n


# ---------------------------------------------------------------------------------------- prediction
def test_guide_never_reads_the_future(windows):
    win, grid, n = windows
    goal, _ = true_goals(win)
    poisoned = win.pos.clone()
    poisoned[:, :, 8:] = float("nan")
    win_nan = dataclasses.replace(win, pos=poisoned)
    clean = rollout_batch(win, grid, goal=goal, num_windows=n)
    dirty = rollout_batch(win_nan, grid, goal=goal, num_windows=n)
    assert torch.isnan(dirty.future).any()
    m = BNSP()
    traces = []
    for rb in (clean, dirty):
        pyro.set_rng_seed(3)
        traces.append(poutine.trace(m.guide).get_trace(rb))
    for name in LATENTS:
        assert torch.equal(traces[0].nodes[name]["value"], traces[1].nodes[name]["value"]), name
    K = 3
    pyro.set_rng_seed(4)
    pred = sample_posterior_predictive(m, dirty.with_goal(goal.expand(K, *goal.shape)), residual=True)
    assert torch.isfinite(pred).all()


@pytest.mark.parametrize("residual", [False, True])
def test_posterior_predictive_shape_finite_and_zero_padding(windows, residual):
    win, grid, n = windows
    goal, _ = true_goals(win)
    K = 4
    rb = rollout_batch(win, grid, goal=goal.expand(K, *goal.shape), observe_future=False, num_windows=n)
    pyro.set_rng_seed(5)
    pred, tr = sample_posterior_predictive(BNSP(), rb, residual=residual, return_trace=True)
    W, A = win.rolled.shape
    assert pred.shape == (K, W, A, F, 2)
    assert torch.isfinite(pred).all()
    assert not pred[:, ~win.rolled].any()
    assert pred[:, win.rolled].abs().sum() > 0
    assert tuple(tr.nodes[S.step_site(S.K_GOAL, 1)]["value"].shape) == (K, W, A, 1)
    assert not tr.nodes[S.step_site(S.POS, 1)]["is_observed"]
    if residual:  # forecasting draws z from the inflated prior sigma_latent = 1.3
        z = tr.nodes[S.step_site(S.Z_RESIDUAL, 1)]["fn"]
        assert float(z.base_dist.base_dist.scale.max()) == pytest.approx(1.3)


def test_ground_truth_neighbours_read_the_others_future_only(windows):
    """The paper's oracle setting: agents see the others at their true future positions. The default
    (predicted neighbours) never reads the future; with ground truth, moving the *others'* futures moves
    an agent's forecast, while its *own* true future reaches its own forecast only through the others'."""
    win, grid, n = windows
    m = BNSP(BNSPConfig(physics=physics.PhysicsConfig(approaching_only=False)))  # range + field of view: a neighbour
    goal, _ = true_goals(win)                                                   # moved ahead stays one
    K = 2

    def run(w, gt):
        rb = rollout_batch(w, grid, goal=goal.expand(K, *goal.shape), observe_future=False, num_windows=n,
                           ground_truth_neighbours=gt)
        pyro.set_rng_seed(5)
        return sample_posterior_predictive(m, rb, residual=True, replay_model=True)  # [K, W, A, F, 2]

    # agent a of window 0: the one closest to another at the last observed frame (so it has neighbours)
    last, rolled = win.pos[0, :, 7], win.rolled[0]
    d = (last[:, None] - last[None]).norm(dim=-1) + torch.where(rolled[:, None] & rolled[None], 0.0, 1e9)
    d.fill_diagonal_(1e9)
    a = int(d.min(1).values.argmin())
    others = win.pos.clone()
    rest = [b for b in range(win.num_agents) if b != a]
    ahead = win.pos[0, a, -1] - win.pos[0, a, 7]  # towards its goal
    ahead = 15.0 * ahead / ahead.norm().clamp_min(1e-6)
    others[0, rest, 8:] = win.pos[0, a, 8:] + ahead  # every other agent of window 0 15 px ahead of a, future only
    w_others = dataclasses.replace(win, pos=others)
    own = win.pos.clone()
    own[0, a, 8:] += 10.0  # agent a's own future only
    w_own = dataclasses.replace(win, pos=own)
    base, base_gt = run(win, False), run(win, True)
    torch.testing.assert_close(run(w_others, False), base)
    torch.testing.assert_close(run(w_own, False), base)
    assert not torch.allclose(run(w_others, True)[:, 0, a], base_gt[:, 0, a])
    # Its own true future reaches its forecast only through the others' predictions (an unannotated neighbour is seen
    # where it is forecast, and that forecast saw a at its true positions): not before the third step.
    torch.testing.assert_close(run(w_own, True)[:, 0, a, :2], base_gt[:, 0, a, :2])
    assert not torch.allclose(base_gt[:, 0], base[:, 0])


def test_recorded_force_draws_are_coefficient_times_direction(windows):
    """What posterior.nc stores: each force draw is its coefficient draw times the direction computed
    independently from the state (step 1: the last observed position and velocity)."""
    from bnsp_pyro.obstacles import lookup

    win, grid, n = windows
    m = BNSP()
    goal, steps = true_goals(win)
    K = 3
    rb = rollout_batch(win, grid, goal=goal.expand(K, *goal.shape), observe_future=False, num_windows=n)
    rec = {}
    pyro.set_rng_seed(11)
    sample_posterior_predictive(m, rb, residual=False, record=rec)
    pc = m.cfg.physics
    p, v = rb.hist[..., -1, :], (rb.hist[..., -1, :] - rb.hist[..., -2, :]) / pc.dt
    gdir = physics.goal_direction(p, v, goal, steps, pc.dt)  # [W, A, 2]
    ppm = grid.scale(win.scene_idx)[:, None, None]  # [W, 1, 1] px per metre
    idx, nmask = physics.neighbours(p, v, rb.valid, pc, px_per_m=ppm)
    cdir = physics.collision_directions(p, idx, nmask, physics.radius_px(pc.r_col_m, ppm[..., None]), vel=v,
                                        anticipation=pc.anticipation_s)
    pts, pm = lookup(grid, win.scene_idx, p)
    edir = physics.environment_direction(p, v, pts, pm, pc, ppm[..., 0])
    kg, kc, ke = rec["k_goal"][0], rec["k_col"][0], rec["k_env"][0]  # [K, W, A], [K, W, A, N], [K, 1, 1, 1]
    real = rb.valid
    torch.testing.assert_close(rec["F_goal"][0][:, real], (kg[..., None] * gdir)[:, real])
    torch.testing.assert_close(rec["F_col"][0][:, real], (ppm * (kc[..., None] * cdir * nmask[..., None]).sum(-2))[:, real])
    ke = ke if ke.dim() == 0 else ke.reshape(-1, 1, 1, 1)  # one global draw (shared here) or one per sample
    torch.testing.assert_close(rec["F_env"][0][:, real], (ke * edir).expand(K, *edir.shape)[:, real])
    assert (rec["F_col"][0][:, real].norm(dim=-1) > 0).any()  # the case has active neighbours
    torch.testing.assert_close(rec["col_decay"][0][:, real], cdir.norm(dim=-1).expand(K, *nmask.shape)[:, real])


def _pad_agent(rb: RolloutBatch, offset: float = 30.0) -> RolloutBatch:
    """Append a padding agent (valid False) right next to agent 0 of every window."""
    def cat(x, extra):
        return torch.cat([x, extra], 1)
    return RolloutBatch(
        hist=cat(rb.hist, rb.hist[:, :1] + offset), valid=cat(rb.valid, torch.zeros_like(rb.valid[:, :1])),
        goal=cat(rb.goal, rb.goal[:, :1] + offset), goal_steps=cat(rb.goal_steps, rb.goal_steps[:, :1]),
        scene_idx=rb.scene_idx, grid=rb.grid, future=cat(rb.future, rb.future[:, :1] + offset),
        future_mask=cat(rb.future_mask, rb.future_mask[:, :1]), num_windows=rb.num_windows)


def _pad_values(value: torch.Tensor, name: str, A: int, N: int) -> torch.Tensor:
    """Pad a site value [W, A, ...] to A + 1 agents (and N neighbour slots for k_col) with garbage."""
    if value.dim() == 0:
        return value
    v = torch.cat([value, torch.full_like(value[:, :1], 1e3)], 1)
    if name.startswith(S.K_COL) and v.shape[-1] < N:
        v = torch.cat([v, torch.full((*v.shape[:-1], N - v.shape[-1]), 1e3)], -1)
    return v


def test_masked_dummy_agent_changes_nothing(windows):
    m = BNSP()
    rb = _batch(windows)
    padded = _pad_agent(rb)
    A = padded.valid.shape[1]
    N = physics.num_neighbour_slots(A, m.cfg.physics)
    pyro.set_rng_seed(6)
    guide_tr = poutine.trace(m.guide).get_trace(rb, residual=True)
    model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(rb, residual=True)
    values = {n: s["value"] for n, s in _sample_sites(model_tr).items() if not s["is_observed"]}
    pad_values = {n: _pad_values(v, n, A, N) for n, v in values.items()}

    ref = poutine.condition(m.model, data=values)(rb, residual=True)
    out = poutine.condition(m.model, data=pad_values)(padded, residual=True)
    torch.testing.assert_close(out[:, :-1], ref)
    assert not out[:, -1].any()

    # the guide's distributions of the real agents, given the same draws
    g_ref = poutine.trace(poutine.condition(m.guide, data=values)).get_trace(rb)
    g_pad = poutine.trace(poutine.condition(m.guide, data=pad_values)).get_trace(padded)
    for t in STEPS:
        for site in (S.step_site(S.K_GOAL, t), S.step_site(S.K_COL, t)):
            a, b = g_ref.nodes[site]["fn"].base_dist, g_pad.nodes[site]["fn"].base_dist
            n_ref = a.loc.shape[-1]
            torch.testing.assert_close(b.loc[:, :-1, :n_ref], a.loc)
            torch.testing.assert_close(b.scale[:, :-1, :n_ref], a.scale)


# ---------------------------------------------------------------------------------------- checkpoint
def test_checkpoint_round_trip_and_interrupted_save(tmp_path, monkeypatch):
    path = tmp_path / "run" / "checkpoint.pt"
    torch.manual_seed(7)
    a = BNSP()
    with torch.no_grad():
        a.log_sigma_env.add_(0.5)
        a.log_sigma_obs.add_(torch.linspace(0, 1, F))
    ck = Checkpoint(path, a, extra={"config": {"seed": 7}})
    ck.save("phase1", {"step": 5, "done": False})
    saved = {k: v.clone() for k, v in a.state_dict().items()}
    saved_q_env = (float(a.mu_env.detach()), float(a.sigma_env.detach()))

    b = BNSP()  # other random init
    ck_b = Checkpoint(path, b)
    assert ck_b.phase_state("phase1") == {"step": 5, "done": False}
    assert ck_b.state["extra"] == {"config": {"seed": 7}}
    assert saved.keys() == b.state_dict().keys()
    for k, v in b.state_dict().items():
        assert torch.equal(v, saved[k]), k

    # an interrupted save (partial temporary file, then a crash) leaves the previous checkpoint intact
    with torch.no_grad():
        a.log_sigma_env.add_(1.0)

    def crash(obj, f, *args, **kwargs):
        with open(f, "wb") as fh:
            fh.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt("killed mid-save")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        ck.save("phase1", {"step": 6, "done": False})
    with pytest.raises(KeyboardInterrupt):
        save_atomic({"x": 1}, path)
    monkeypatch.undo()
    c = BNSP()
    assert Checkpoint(path, c).phase_state("phase1")["step"] == 5
    assert (float(c.mu_env.detach()), float(c.sigma_env.detach())) == saved_q_env
    for k, v in c.state_dict().items():
        assert torch.equal(v, saved[k]), k


def test_guide_rollout_equals_the_replayed_model(windows):
    """Forecasting may take the guide's rollout instead of replaying the model: they must agree."""
    from models.bnsp import sample_posterior_predictive

    m = BNSP()
    rb = _batch(windows)
    rb = rb.with_goal(rb.goal.expand(3, *rb.goal.shape)).without_future()
    for residual in (False, True):
        pyro.set_rng_seed(3)
        a, ta = sample_posterior_predictive(m, rb, residual=residual, return_trace=True)
        # replay the same guide draws into the guide-only path
        pyro.set_rng_seed(3)
        b = sample_posterior_predictive(m, rb, residual=residual, replay_model=False)
        torch.testing.assert_close(a, b)


def test_goal_gain_scales_every_k_goal_draw_and_defaults_to_the_trained_model(windows):
    """The forecast-time goal gain c (a field of the batch, chosen by the forecast policy) multiplies each k_goal
    draw by c at the same noise; c = 1 is the trained model, and the model itself holds no such choice."""
    from inference.forecast import forecast

    win, grid, _ = windows
    m = BNSP()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a Goal Network whose k_goal visibly depends on the state (not the init's constant)
        for p in m.goal_net.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    assert not any("gain" in k or "velocity" in k for k in m.state_dict())
    runs = {}
    for c in (1.0, 2.0):
        torch.manual_seed(5)
        runs[c] = forecast(m, win, grid, 3, residual=False, goals="oracle", record=True,
                           goal_gain=c)  # ORACLE goals: test only
    (p1, r1), (p2, r2) = runs[1.0], runs[2.0]
    torch.testing.assert_close(r2["k_goal"][:, :, 0], 2 * r1["k_goal"][:, :, 0])  # first step: same state, 2x
    assert not torch.allclose(p1, p2)  # and the rollout follows the stronger attraction


def test_velocity_steps_start_the_rollout_at_the_mean_velocity_of_the_last_n_observed_steps(windows):
    """``velocity_steps`` n (chosen at forecast time, 1 as trained): the first step's goal force is
    ``k_goal ((p^T - p) / (T dt) - v)`` with ``v = (p^{H-1} - p^{H-1-n}) / (n dt)``; a walker whose last four steps
    are one straight constant-velocity line forecasts the same at n = 1, 2 and 4; n outside 1..7 is refused."""
    from models.bnsp import check_velocity_steps

    m = BNSP()
    rb = _batch(windows).without_future()
    pc, hist, valid = m.cfg.physics, rb.hist, rb.valid
    assert rb.velocity_steps == 1
    firsts = {}
    for n in (1, 2, 4, 7):
        rec = {}
        pyro.set_rng_seed(0)
        with torch.no_grad():
            m.guide(dataclasses.replace(rb, velocity_steps=n), record=rec)
        v = (hist[..., -1, :] - hist[..., -1 - n, :]) / (n * pc.dt)
        want = physics.goal_direction(hist[..., -1, :], v, rb.goal, rb.goal_steps.clamp(min=1.0), pc.dt)
        got = rec["F_goal"][0] / rec["k_goal"][0][..., None]
        torch.testing.assert_close(got[valid], want[valid], rtol=1e-4, atol=1e-3)
        firsts[n] = got[valid]
    assert not torch.allclose(firsts[1], firsts[4])  # the synthetic walkers' last steps are not one straight line

    # Last four steps on one straight line at the last step's velocity: n = 1, 2, 4 give the same rollout.
    d = hist[..., -1, :] - hist[..., -2, :]
    straight = hist.clone()
    for j in range(1, 5):
        straight[..., -1 - j, :] = hist[..., -1, :] - j * d
    rs = dataclasses.replace(rb, hist=straight)
    outs = {}
    for n in (1, 2, 4):
        pyro.set_rng_seed(1)
        with torch.no_grad():
            outs[n] = m.guide(dataclasses.replace(rs, velocity_steps=n))
    torch.testing.assert_close(outs[2], outs[1], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(outs[4], outs[1], rtol=1e-4, atol=1e-3)

    with pytest.raises(ValueError, match="between 1 and 7"):
        m.guide(dataclasses.replace(rb, velocity_steps=8))
    assert check_velocity_steps(7) == 7


def test_goals_drawn_once_equal_the_goal_function_chunk_by_chunk(train_split):
    """svi draws the test goals once (draw_goals) so that BNSP and the goal-line baseline share them; the
    forecast from the drawn tensor equals the forecast that calls the same goal function per chunk."""
    from inference.forecast import draw_goals, forecast, straight_lines_to_goals
    from inference.goals import model_goals
    from inference.policy import ForecastPolicy
    from models.goal_sampler import GoalSampler

    win, grid = train_split
    sub = win.index(torch.arange(10))
    gs = GoalSampler()
    m = BNSP()
    K, chunk = 3, 4
    g = draw_goals(sub, model_goals(gs, ForecastPolicy(num_candidates=K), seed=1), K, chunk=chunk)
    assert g.shape == (K, len(sub), sub.num_agents, 2) and not g[:, ~sub.rolled].any()
    torch.manual_seed(2)
    a = forecast(m, sub, grid, K, residual=False, goals=g, chunk=chunk)
    torch.manual_seed(2)
    b = forecast(m, sub, grid, K, residual=False, goals=model_goals(gs, ForecastPolicy(num_candidates=K), seed=1), chunk=chunk)
    torch.testing.assert_close(a, b)
    line = straight_lines_to_goals(sub, g, K)  # the baseline's endpoints are exactly those goals
    end = line[:, :, :, -1][:, sub.scored]
    from bnsp_pyro.predictions import model_to_world
    torch.testing.assert_close(end, model_to_world(sub, g, window_dim=1)[:, sub.scored])


class _AtMean(poutine.messenger.Messenger):
    """Every unobserved sample site at its distribution's mean: a deterministic forecast."""

    def _pyro_sample(self, msg):
        fn = msg["fn"]
        if not msg["is_observed"] and msg["value"] is None and not type(fn).__name__.startswith("_Subsample"):
            msg["value"] = fn.mean


def test_forecast_chunking_does_not_change_the_forecast(train_split):
    """The row-bounded chunks of :func:`inference.forecast.forecast` (a speed knob) give the forecast of
    one big pass: compared with every latent at its mean, so that both see the same draws."""
    from inference.forecast import chunk_bounds, forecast

    full, grid = train_split
    win = full.index(torch.arange(12))
    pyro.set_rng_seed(7)
    m = BNSP()
    for lin in (m.goal_net.dec[-1], m.col_net.dec[-1], m.cvae.d6[-1]):  # away from the zero-initialised
        torch.nn.init.normal_(lin.weight, std=0.05)                      # prior outputs: the nets matter
    bounds = chunk_bounds(win, 3, chunk=5, max_rows=60)
    assert len(bounds) > 3 and bounds[0][0] == 0 and bounds[-1][1] == len(win)
    assert all(a < b and b == c for (a, b), (c, _) in zip(bounds, bounds[1:]))
    out = []
    for chunk, rows in ((len(win), 10 ** 9), (5, 60)):
        pyro.set_rng_seed(8)  # the same k_env draws (forecast draws them once, outside the guide)
        with _AtMean():
            out.append(forecast(m, win, grid, 3, residual=True, chunk=chunk, max_rows=rows))
    one, many = out
    assert torch.isfinite(one).all() and (one[:, :, :, -1] - one[:, :, :, 0]).abs().max() > 1.0  # metres
    torch.testing.assert_close(many, one, rtol=0, atol=2e-5)


def test_goal_only_configuration_has_no_collision_sites(windows):
    from models.bnsp import BNSPConfig

    m = BNSP(BNSPConfig(use_collision=False, use_environment=False))
    tr = poutine.trace(m.guide).get_trace(_batch(windows))
    names = set(tr.stochastic_nodes)
    assert S.step_site(S.K_GOAL, 1) in names and not any(n.startswith(S.K_COL) for n in names)
    assert not any(n.startswith("col_net") for n, _ in m.named_parameters() if _.grad is not None)


def test_model_guide_and_predictive_keep_every_tensor_on_the_device(windows):
    """``--device cuda`` plumbing, checked on CPU: on the shape-only ``meta`` device any tensor created on
    the CPU inside the model, the guide, the physics or the networks would raise."""
    win, grid, n = windows
    pyro.enable_validation(False)  # distribution argument checks read values (.item()); meta has none
    try:
        m = BNSP().to("meta")
        rb = rollout_batch(win.to("meta"), grid.to("meta"), num_windows=n)
        guide_tr = poutine.trace(m.guide).get_trace(rb, residual=True)
        model_tr = poutine.trace(poutine.replay(m.model, trace=guide_tr)).get_trace(rb, residual=True)
        assert model_tr.log_prob_sum().device.type == "meta"
        fc = rb.without_future().with_goal(rb.goal.expand(2, *rb.goal.shape))
        out = sample_posterior_predictive(m, fc, residual=True)
        assert out.device.type == "meta" and out.shape == (2, *win.rolled.shape, F, 2)
    finally:
        pyro.enable_validation(True)


def test_overlap_gaps_by_hand():
    """gap = relu(min(disc, true distance) - rolled-out distance), only between real agents."""
    from models.bnsp import overlap_gaps

    p = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [100.0, 0.0], [0.0, 5.0]]])  # [W=1, A=4, 2]
    valid = torch.tensor([[True, True, True, False]])
    true = torch.tensor([[[0.0, 0.0], [12.0, 0.0], [100.0, 0.0], [0.0, 0.0]]])
    gap = overlap_gaps(p, valid, true, torch.tensor([[True, True, True, True]]), torch.tensor(16.0))
    assert gap[0, 0, 1] == pytest.approx(2.0) and gap[0, 1, 0] == pytest.approx(2.0)  # 12 px apart in truth
    gap = overlap_gaps(p, valid, true, torch.tensor([[True, False, True, True]]), torch.tensor(16.0))
    assert gap[0, 0, 1] == pytest.approx(6.0)  # not annotated: the disc
    assert gap[0, 0, 2] == 0 and gap[0, 0, 0] == 0 and (gap[0, 3] == 0).all() and (gap[0, :, 3] == 0).all()


def test_overlap_factor_only_in_training_and_only_when_switched_on(windows):
    win, grid, n = windows
    rb = rollout_batch(win, grid, num_windows=n)
    names = lambda m: set(poutine.trace(m.model).get_trace(rb).nodes)  # noqa: E731
    assert not any(k.startswith(S.OVERLAP) for k in names(BNSP()))
    m = BNSP(BNSPConfig(overlap_weight=1.0))
    tr = poutine.trace(m.model).get_trace(rb)
    f = tr.nodes[S.step_site(S.OVERLAP, 3)]
    assert f["type"] == "sample" and float(f["fn"].log_prob(f["value"]).sum()) <= 0
    assert not any(k.startswith(S.OVERLAP) for k in poutine.trace(m.model).get_trace(rb.without_future()).nodes)
    assert not any(k.startswith(S.OVERLAP) for k in poutine.trace(m.guide).get_trace(rb).nodes)


def test_one_step_likelihood_predicts_every_step_from_the_observed_state_before_it(windows):
    """``rollout_batch(one_step=True)``: step t is predicted from the observed state at t - 1 where it is annotated
    (velocity ``(p_{t-1} - p_{t-2}) / dt``), from the agent's own prediction where it is not; each prediction is one
    semi-implicit Euler step of the recorded force. The guide reads the same states (model replay agrees), the first
    step equals the rollout's, and one_step without the observed future is refused."""
    win, grid, n = windows
    m = BNSP()
    pc = m.cfg.physics
    rb = _batch(windows, one_step=True)
    gap = rb.forced_mask.clone()
    agent = torch.nonzero(rb.valid[0])[1, 0]
    gap[0, agent, 2] = False  # one annotated agent loses step 3: it must go on from its own prediction
    rb = dataclasses.replace(rb, forced_mask=gap)
    rec = {}
    pyro.set_rng_seed(2)
    with torch.no_grad():
        tr = poutine.trace(m.guide).get_trace(rb, record=rec)
        pred = tr.nodes["_RETURN"]["value"]  # [W, A, F, 2]
        replayed = poutine.replay(m.model, trace=tr)(rb)
    torch.testing.assert_close(replayed, pred)
    valid = rb.valid
    p, v = rb.hist[..., -1, :], (rb.hist[..., -1, :] - rb.hist[..., -2, :]) / pc.dt
    forced_steps = 0
    for t in range(m.cfg.future_steps):
        force = physics.clamp_force(rec["F_goal"][t] + rec["F_col"][t] + rec["F_env"][t], pc.max_force)
        want = p + (v + force * pc.dt) * pc.dt
        torch.testing.assert_close(pred[:, :, t][valid], want[valid], rtol=1e-5, atol=1e-3)
        fm = (rb.forced_mask[:, :, t] & valid)[..., None]
        nxt = torch.where(fm, rb.forced[:, :, t], pred[:, :, t])
        v, p = (nxt - p) / pc.dt, nxt
        forced_steps += int(fm.sum())
    assert forced_steps > 0 and not rb.forced_mask[0, agent, 2]
    # the first step is the rollout's; later steps are not (the synthetic walkers' paths are not the rollout's)
    pyro.set_rng_seed(2)
    with torch.no_grad():
        rolled = m.guide(_batch(windows))
    torch.testing.assert_close(rolled[:, :, 0], pred[:, :, 0])
    assert not torch.allclose(rolled[:, :, 1:][valid], pred[:, :, 1:][valid])
    with pytest.raises(ValueError, match="one_step"):
        _batch(windows, one_step=True, observe_future=False)


def test_learned_population_laws_are_the_model_priors_and_train_with_their_group(windows):
    """``learn_population``: the model's k_goal_t prior is Normal(m + s a, s e^b) and k_col_t's underlying Normal is
    (loc + scale a', scale e^b') for the learned (a, b), (a', b'); they start at the configured prior, belong to the
    goal and collision groups, and an SVI step of each group moves its own law only. Off (the paper), the module has
    no such parameter (saved runs load as before)."""
    assert not any("population" in n for n, _ in BNSP(BNSPConfig(learn_population=False)).named_parameters())
    assert BNSPConfig().learn_population
    m = BNSP(BNSPConfig(learn_population=True))
    pr = m.cfg.priors
    loc0, scale0 = k_col_law(pr.k_col_mean, pr.k_col_sd, pr.k_col_family)
    torch.testing.assert_close(torch.stack(m.goal_law()), torch.tensor([pr.k_goal_mean, pr.k_goal_sd]))
    torch.testing.assert_close(torch.stack(m.col_law()), torch.tensor([loc0, scale0]))
    assert "goal_population" in _group_names(m, "goal") and "col_population" in _group_names(m, "collision_env")
    with torch.no_grad():
        m.goal_population.copy_(torch.tensor([-2.0, 0.2]))
        m.col_population.copy_(torch.tensor([1.5, -0.3]))
    rb = _batch(windows)
    pyro.set_rng_seed(0)
    tr = poutine.trace(m.model).get_trace(rb)
    d_goal = tr.nodes[S.step_site(S.K_GOAL, 2)]["fn"].base_dist
    torch.testing.assert_close(d_goal.loc.flatten()[0], torch.tensor(pr.k_goal_mean - 2.0 * pr.k_goal_sd))
    torch.testing.assert_close(d_goal.scale.flatten()[0], torch.tensor(pr.k_goal_sd * math.exp(0.2)))
    normal, _ = underlying_normal(tr.nodes[S.step_site(S.K_COL, 2)]["fn"])
    torch.testing.assert_close(normal.loc.flatten()[0], torch.tensor(loc0 + 1.5 * scale0))
    torch.testing.assert_close(normal.scale.flatten()[0], torch.tensor(scale0 * math.exp(-0.3)))
    for group, own, other in (("goal", "goal_population", "col_population"),
                              ("collision_env", "col_population", "goal_population")):
        pyro.clear_param_store()
        before = _params(m)
        m.train_only(group)
        SVI(m.model, m.guide, pyro.optim.ClippedAdam({"lr": 1e-2}), loss=Trace_ELBO()).step(rb)
        changed = _changed(before, m)
        assert own in changed and other not in changed, (group, sorted(changed))
