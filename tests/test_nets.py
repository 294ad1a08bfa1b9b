"""Networks: output shapes, positivity of sigma, translation invariance, prior at initialisation."""
from __future__ import annotations

import pytest
import torch

from bnsp_pyro.nets import (CVAEConfig, CollisionNetConfig, CollisionNetwork, GoalNetwork, ResidualCVAE, K_COL_FAMILIES,
                            K_COL_PRIOR_MEAN, K_COL_PRIOR_SD, K_GOAL_PRIOR_MEAN, K_GOAL_PRIOR_SD, k_col_distribution,
                            k_col_law, k_col_moments, mlp)
from bnsp_pyro.physics import PhysicsConfig, neighbours


def randomise_last(net: torch.nn.Module) -> None:
    """The decoders start at zero (prior output); give them weights to test the general case."""
    torch.manual_seed(0)
    for p in net.dec[-1].parameters():
        torch.nn.init.normal_(p, std=0.3)


def test_mlp_dims_follow_the_paper():
    net = GoalNetwork()
    assert [m.out_features for m in net.goal_enc if isinstance(m, torch.nn.Linear)] == [64, 256, 16]
    assert [m.out_features for m in net.dec if isinstance(m, torch.nn.Linear)] == [512, 256, 512, 2]
    assert net.embed.out_features == 64 and net.cell.hidden_size == 256 and net.state_out.out_features == 16
    cvae = ResidualCVAE()
    dims = lambda seq: [seq[0].in_features] + [m.out_features for m in seq if isinstance(m, torch.nn.Linear)]
    assert dims(cvae.e3) == [2, 8, 16, 16] and dims(cvae.e4) == [18, 512, 256, 16]
    assert dims(cvae.e5) == [32, 8, 50, 32] and dims(cvae.d6) == [32, 1024, 512, 1024, 2]
    assert len(mlp((3, 4, 5))) == 3


def test_goal_network_shapes_prior_init_and_translation_invariance():
    net = GoalNetwork()
    g = torch.Generator().manual_seed(0)
    pos, vel, goal = (torch.randn(3, 4, 5, 2, generator=g) * 50 for _ in range(3))
    h = net.init_hidden((3, 4, 5))
    mu, sigma, h2 = net(pos, vel, goal, h)
    assert mu.shape == sigma.shape == (3, 4, 5) and h2[0].shape == (3, 4, 5, 256)
    torch.testing.assert_close(mu, torch.full_like(mu, K_GOAL_PRIOR_MEAN))
    torch.testing.assert_close(sigma, torch.full_like(sigma, K_GOAL_PRIOR_SD))
    randomise_last(net)
    mu, sigma, h2 = net(pos, vel, goal, h)
    assert (sigma > 0).all() and mu.std() > 0
    shift = torch.tensor([123.0, -45.0])
    mu2, sigma2, h3 = net(pos + shift, vel, goal + shift, h)
    torch.testing.assert_close(mu, mu2, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(sigma, sigma2, atol=1e-4, rtol=1e-4)
    mu3, _, _ = net(pos, vel, goal, h2)  # the recurrence carries state
    assert not torch.allclose(mu, mu3)
    # sigma stays in its clamp range for extreme inputs
    _, s, _ = net(pos * 1e4, vel * 1e4, goal, h)
    assert torch.isfinite(s).all() and (s <= K_GOAL_PRIOR_SD * 7.39 + 1e-4).all()


def test_collision_network_shapes_masking_and_translation_invariance():
    cfg = PhysicsConfig()
    net = CollisionNetwork()
    g = torch.Generator().manual_seed(1)
    pos = torch.rand(2, 3, 6, 2, generator=g) * 120
    vel = torch.randn(2, 3, 6, 2, generator=g) * 30
    valid = torch.ones(2, 3, 6, dtype=torch.bool)
    idx, mask = neighbours(pos, vel, valid, cfg)
    randomise_last(net)
    h = net.init_hidden((2, 3, 6))
    mu, sigma, h2 = net(pos, vel, idx, mask, h)
    assert mu.shape == sigma.shape == idx.shape and h2[0].shape == (2, 3, 6, 256)
    assert (sigma > 0).all()
    prior = net.law(mu[~mask], sigma[~mask])  # masked slots: the prior, of mean 1 and sd 0.5 m/s^2
    torch.testing.assert_close(prior.mean, torch.full_like(prior.mean, K_COL_PRIOR_MEAN))
    torch.testing.assert_close(prior.stddev, torch.full_like(prior.mean, K_COL_PRIOR_SD))
    mu2, sigma2, _ = net(pos + torch.tensor([500.0, 7.0]), vel, idx, mask, h)
    torch.testing.assert_close(mu, mu2, atol=1e-3, rtol=1e-4)
    torch.testing.assert_close(sigma, sigma2, atol=1e-3, rtol=1e-4)
    assert mu[mask].std() > 0


def test_residual_cvae_shapes_and_invariance():
    cvae = ResidualCVAE(CVAEConfig())
    g = torch.Generator().manual_seed(2)
    hist = torch.cumsum(torch.randn(4, 7, 8, 2, generator=g) * 10, -2)
    p_bar = hist[..., -1, :] + 5.0
    feat = cvae.encode_condition(hist, p_bar)
    assert feat.shape == (4, 7, 16)
    feat2 = cvae.encode_condition(hist + 300.0, p_bar + 300.0)
    torch.testing.assert_close(feat, feat2, atol=1e-4, rtol=1e-4)
    loc, scale = cvae.posterior(torch.randn(4, 7, 2, generator=g), feat)
    assert loc.shape == scale.shape == (4, 7, 16) and (scale > 0).all()
    r = cvae.decode(torch.randn(4, 7, 16, generator=g), feat)
    assert r.shape == (4, 7, 2) and torch.isfinite(r).all()
    # gradients reach every network
    (r.sum() + loc.sum() + scale.sum()).backward()
    assert all(p.grad is not None for p in cvae.parameters())


def test_nets_run_on_another_device():
    d = "meta"  # shape-only device: a stray CPU tensor inside forward would raise
    pos = torch.empty(2, 5, 2, device=d)
    idx = torch.zeros(2, 5, 4, dtype=torch.long, device=d)
    mask = torch.ones(2, 5, 4, dtype=torch.bool, device=d)
    gn, cn, cv = GoalNetwork().to(d), CollisionNetwork().to(d), ResidualCVAE().to(d)
    assert gn(pos, pos, pos, gn.init_hidden((2, 5), d))[0].shape == (2, 5)
    assert cn(pos, pos, idx, mask, cn.init_hidden((2, 5), d))[1].shape == (2, 5, 4)
    feat = cv.encode_condition(torch.empty(2, 5, 8, 2, device=d), pos)
    assert cv.decode(torch.empty(2, 5, 16, device=d), feat).device.type == d


def test_fused_lstm_step_equals_lstm_cell_values_and_gradients():
    from bnsp_pyro.nets import _lstm_step

    torch.manual_seed(0)
    cell = torch.nn.LSTMCell(64, 256)
    x, h, c = torch.randn(3, 5, 64), torch.randn(3, 5, 256), torch.randn(3, 5, 256)
    ref_h, ref_c = cell(x.reshape(15, 64), (h.reshape(15, 256), c.reshape(15, 256)))
    with torch.no_grad():
        nh, nc = _lstm_step(cell, x, (h, c))
    torch.testing.assert_close(nh.reshape(15, 256), ref_h.detach(), rtol=1e-5, atol=2e-6)
    torch.testing.assert_close(nc.reshape(15, 256), ref_c.detach(), rtol=1e-5, atol=2e-6)
    gh, gc = _lstm_step(cell, x, (h, c))
    ref = torch.autograd.grad((ref_h.sum() + 2 * ref_c.sum()), list(cell.parameters()))
    got = torch.autograd.grad((gh.sum() + 2 * gc.sum()), list(cell.parameters()))
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_fused_lstm_context_same_numbers_and_gradients():
    """Inside ``fused_lstm()`` the rollout reuses one fused weight; outside it each step builds its own.
    Both give the same states and the same parameter gradients, and the cache is gone afterwards."""
    torch.manual_seed(1)
    net = GoalNetwork()
    pos, vel, goal = torch.randn(3, 7, 2) * 50, torch.randn(3, 7, 2) * 30, torch.randn(3, 7, 2) * 50

    def roll():
        h, mus = net.init_hidden((3, 7)), []
        for _ in range(4):
            mu, _, h = net(pos, vel, goal, h)
            mus.append(mu)
        loss = torch.stack(mus).sum() + h[1].sum()
        return loss, torch.autograd.grad(loss, [net.cell.weight_ih, net.cell.weight_hh, net.cell.bias_hh])

    ref_loss, ref_grads = roll()
    with net.fused_lstm():
        assert net._fused is not None
        loss, grads = roll()
    assert net._fused is None
    torch.testing.assert_close(loss, ref_loss, rtol=1e-6, atol=1e-5)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert all(g.abs().sum() > 0 for g in grads)


def test_k_col_laws_have_the_stated_moments_and_the_lognormal_only_repels():
    for family in K_COL_FAMILIES:
        loc, scale = k_col_law(1.0, 0.5, family)
        assert k_col_moments(loc, scale, family) == pytest.approx((1.0, 0.5))  # the inverse
        law = k_col_distribution(torch.tensor(loc), torch.tensor(scale), family)
        assert float(law.mean) == pytest.approx(1.0) and float(law.stddev) == pytest.approx(0.5)
    draws = CollisionNetwork(family="lognormal").law(torch.tensor(-3.0), torch.tensor(2.0)).sample((10000,))
    assert (draws > 0).all()
    assert (CollisionNetwork(family="normal").law(torch.tensor(-3.0), torch.tensor(2.0)).sample((10000,)) < 0).any()
    with pytest.raises(ValueError, match="positive mean"):
        k_col_law(-1.0, 0.5, "lognormal")
    with pytest.raises(ValueError, match="family"):
        k_col_law(1.0, 0.5, "gamma")


def test_collision_network_init_mean_sets_the_guide_mean_in_either_law():
    for family in K_COL_FAMILIES:
        net = CollisionNetwork(CollisionNetConfig(init_mean=2.0), family=family)
        pos = torch.tensor([[0.0, 0.0], [30.0, 0.0]])
        vel = torch.tensor([[20.0, 0.0], [-20.0, 0.0]])
        idx, mask = torch.tensor([[1], [0]]), torch.tensor([[True], [True]])
        mu, sigma, _ = net(pos, vel, idx, mask, net.init_hidden((2,)))
        torch.testing.assert_close(net.law(mu, sigma).mean, torch.full((2, 1), 2.0), rtol=0.05, atol=0.0)
