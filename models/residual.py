"""Phase 2: the residual CVAE as its own Pyro model/guide pair (paper Fig. cvae, eq. cvae_loss).

The data are one-step residuals of the frozen phase-1 physics from the *true* state:
``r_t = p_{t+1} - p_bar_{t+1}``, where ``p_bar`` is one semi-implicit Euler step with the phase-1
guide's mean coefficients (``mu`` of GN, CN and ``mu_env``), the true neighbours and the true goal.

    z_residual_t ~ Normal(0, I_16)                                   [W, A, 1] x 16
    residual_t   ~ Normal(D6(z, E4(p^{t:t-M}, p_bar)), sigma_r)      [W, A, 1] x 2, observed
    guide:  z_residual_t ~ Normal(E5(E3(r_t), E4(p^{t:t-M}, p_bar)))

``Trace_ELBO`` on this pair is the paper's L_cvae up to constants, with lambda = 1 and the squared
error weighted by a learned ``1 / (2 sigma_r^2)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import pyro
import pyro.distributions as dist
import torch

from bnsp_pyro import physics
from bnsp_pyro.nets import apply_masked
from bnsp_pyro.data.batch import H_OBS, SceneWindows
from bnsp_pyro.obstacles import ObstacleGrid, environment_direction_at
from models import sites as S
from models.bnsp import BNSP, true_goals


@dataclass
class ResidualBatch:
    """Phase-2 data (model units px).

    Attributes:
        recent: float32 [W, A, F, M+1, 2] true positions p^{t-M..t} before each predicted step.
        p_bar: float32 [W, A, F, 2] one-step physics prediction of p^{t+1}.
        residual: float32 [W, A, F, 2] p^{t+1} - p_bar (0 where masked).
        mask: bool [W, A, F] residuals used (scored agents).
        num_windows: total windows (subsampling scale).
    """

    recent: torch.Tensor
    p_bar: torch.Tensor
    residual: torch.Tensor
    mask: torch.Tensor
    num_windows: int | None = None

    def index(self, idx) -> "ResidualBatch":
        return ResidualBatch(self.recent[idx], self.p_bar[idx], self.residual[idx], self.mask[idx], self.num_windows)


@torch.no_grad()
def teacher_forced(bnsp: BNSP, win: SceneWindows, grid: ObstacleGrid) -> ResidualBatch:
    """One-step phase-1 predictions from the true states of every future step (guide means).

    The goal and collision LSTMs run over the true states from the start of the window, as in the
    rollout's warm-up, so each step's coefficients see the same history they would see in training.
    """
    cfg, pc = bnsp.cfg, bnsp.cfg.physics
    M = cfg.residual_history
    pos, mask = win.pos, win.mask
    W, A, T, _ = pos.shape
    H, F = H_OBS, T - H_OBS
    goal, goal_steps = true_goals(win)
    valid_all = mask  # [W, A, T]
    hg = bnsp.goal_net.init_hidden((W, A), pos.device)
    hc = bnsp.col_net.init_hidden((W, A), pos.device)
    p_bars, recents = [], []
    ppm = grid.scale(win.scene_idx)[:, None, None]  # [W, 1, 1] px per metre (collision physics in metres)
    for c in range(1, T - 1):
        p, v = pos[:, :, c], (pos[:, :, c] - pos[:, :, c - 1]) / pc.dt
        valid = valid_all[:, :, c] & valid_all[:, :, c - 1]
        if c < H - 1:
            hg = bnsp.goal_net.advance(p, v, goal, hg)
            if cfg.use_collision:
                hc = bnsp.col_net.advance(v, hc)
            continue
        mg, _, hg = bnsp.goal_net(p, v, goal, hg)
        t = c - (H - 1) + 1  # future step 1..F
        steps_left = (goal_steps - (t - 1)).clamp(min=1.0)
        force = mg[..., None] * physics.goal_direction(p, v, goal, steps_left, pc.dt)
        if cfg.use_collision:
            idx, nmask = physics.neighbours(p, v, valid_all[:, :, c], pc, px_per_m=ppm)
            mc, sc, hc = bnsp.col_net(p, v, idx, nmask, hc)
            mc = bnsp.col_net.law(mc, sc).mean  # the guide's mean k_col, m/s^2
            cdir = physics.collision_directions(p, idx, nmask, physics.radius_px(pc.r_col_m, ppm[..., None]), vel=v,
                                                anticipation=pc.anticipation_s)
            force = force + ppm * (mc[..., None] * cdir * nmask[..., None]).sum(-2)
        if cfg.use_environment:
            force = force + bnsp.mu_env * environment_direction_at(grid, win.scene_idx, p, v, pc,
                                                                       valid_all[:, :, c])
        force = physics.clamp_force(force, pc.max_force)
        _, _, p_bar = physics.step(p, v, force, pc.dt)
        p_bars.append(torch.where(valid[..., None], p_bar, torch.zeros_like(p_bar)))
        recents.append(pos[:, :, c - M:c + 1])
    p_bar = torch.stack(p_bars, 2)  # [W, A, F, 2]
    recent = torch.stack(recents, 2)  # [W, A, F, M+1, 2]
    m = win.scored[..., None].expand(W, A, F)
    residual = torch.where(m[..., None], pos[:, :, H:] - p_bar, torch.zeros_like(p_bar))
    return ResidualBatch(recent, p_bar, residual, m, len(win))


def residual_model(bnsp: BNSP, data: ResidualBatch):
    """Generative model of the residuals (see module docstring)."""
    pyro.module("bnsp", bnsp)
    W, A, F = data.mask.shape
    dev = data.p_bar.device
    sigma_r = bnsp.log_sigma_residual.exp() * bnsp.cfg.cvae.residual_scale
    zd = bnsp.cfg.cvae.z_dim
    with pyro.plate(S.WINDOWS_PLATE, data.num_windows or W, subsample=torch.arange(W, device=dev),
                    dim=S.WINDOWS_DIM), pyro.plate(S.AGENTS_PLATE, A, dim=S.AGENTS_DIM):
        for t in range(1, F + 1):
            m = data.mask[:, :, t - 1, None]  # [W, A, 1]
            z = pyro.sample(S.step_site(S.Z_RESIDUAL, t),
                            dist.Normal(torch.zeros(zd, device=dev), torch.ones(zd, device=dev))
                            .expand([W, A, 1, zd]).to_event(1).mask(m))
            loc = bnsp.cvae.decode_masked(z.squeeze(-2), data.recent[:, :, t - 1], data.p_bar[:, :, t - 1],
                                          data.mask[:, :, t - 1])
            pyro.sample(S.step_site(S.RESIDUAL, t), dist.Normal(loc.unsqueeze(-2), sigma_r).to_event(1).mask(m),
                        obs=data.residual[:, :, t - 1].unsqueeze(-2))


def residual_guide(bnsp: BNSP, data: ResidualBatch):
    """Amortised posterior of each residual's latent (E5 of E3(r) and E4(cond))."""
    pyro.module("bnsp", bnsp)
    W, A, F = data.mask.shape
    dev = data.p_bar.device
    with pyro.plate(S.WINDOWS_PLATE, data.num_windows or W, subsample=torch.arange(W, device=dev),
                    dim=S.WINDOWS_DIM), pyro.plate(S.AGENTS_PLATE, A, dim=S.AGENTS_DIM):
        for t in range(1, F + 1):
            m = data.mask[:, :, t - 1, None]
            mt = data.mask[:, :, t - 1]
            x = bnsp.cvae.condition_input(data.recent[:, :, t - 1], data.p_bar[:, :, t - 1])
            zd = bnsp.cfg.cvae.z_dim
            both = apply_masked(lambda r, xx: torch.cat(bnsp.cvae.posterior(r, bnsp.cvae.e4(xx)), -1), mt,
                                data.residual[:, :, t - 1], x, out_dim=2 * zd)
            loc, scale = both[..., :zd], torch.where(mt[..., None], both[..., zd:], torch.ones_like(both[..., zd:]))
            pyro.sample(S.step_site(S.Z_RESIDUAL, t),
                        dist.Normal(loc.unsqueeze(-2), scale.unsqueeze(-2)).to_event(1).mask(m))


@torch.no_grad()
def no_residual_nll(data: ResidualBatch, sigma: float) -> float:
    """Mean negative log-likelihood per residual (2-D, nats) of the "no residual" model
    ``r ~ Normal(0, sigma^2 I)``: the baseline that the CVAE's negative ELBO per residual must beat."""
    r = data.residual[data.mask]  # [R, 2]
    return float(dist.Normal(0.0, sigma).log_prob(r).sum(-1).neg().mean())


# Lowest residual scale, px (real misfits are 1-10 px): a crowd that the physics reproduces exactly
# (everyone standing still on one spot) has no residual, and a Normal of scale 0 is no distribution.
RESIDUAL_RMS_FLOOR_PX = 0.01


@torch.no_grad()
def residual_rms(data: ResidualBatch) -> float:
    """Per-coordinate RMS of the residuals (px): the ML scale of the no-residual model, at least
    :data:`RESIDUAL_RMS_FLOOR_PX`."""
    r = data.residual[data.mask]
    return max(float(r.pow(2).mean().sqrt()) if r.numel() else 0.0, RESIDUAL_RMS_FLOOR_PX)


@torch.no_grad()
def residual_errors(bnsp: BNSP, data: ResidualBatch, num_samples: int = 20, latent_scale: float = 1.0,
                    chunk_rows: int = 50_000) -> dict:
    """Held-out one-step residual error: RMSE of the residual with no CVAE (predict 0), with the CVAE's
    decoded mean at z = 0, and the best-of-``num_samples`` error with z from the prior (px)."""
    m = data.mask
    recent, p_bar, res = data.recent[m], data.p_bar[m], data.residual[m]  # [R, ...] real residuals only
    sq_none = sq_mean = best_sum = abs_none = 0.0
    rows = max(1, chunk_rows // num_samples)  # the K decodes of a chunk are [K, rows, 1024] activations
    for s in range(0, res.shape[0], rows):
        r = res[s:s + rows]
        cond = bnsp.cvae.encode_condition(recent[s:s + rows], p_bar[s:s + rows])  # [r, 16]
        z0 = torch.zeros(r.shape[0], bnsp.cfg.cvae.z_dim, device=cond.device)
        sq_none += float((r.norm(dim=-1) ** 2).sum())
        abs_none += float(r.norm(dim=-1).sum())
        sq_mean += float(((r - bnsp.cvae.decode(z0, cond)).norm(dim=-1) ** 2).sum())
        z = torch.randn(num_samples, *z0.shape, device=cond.device) * latent_scale
        dec = bnsp.cvae.decode(z, cond.expand(num_samples, *cond.shape))
        best_sum += float((r - dec).norm(dim=-1).min(0).values.sum())
    n = max(res.shape[0], 1)
    return {"rmse_no_residual_px": (sq_none / n) ** 0.5, "rmse_cvae_mean_px": (sq_mean / n) ** 0.5,
            "mean_best_of_k_error_px": best_sum / n, "mean_error_no_residual_px": abs_none / n}


def residual_neg_elbo(bnsp: BNSP, data: ResidualBatch, num_particles: int = 4, chunk_windows: int = 256) -> float:
    """Negative ELBO per residual of a whole split (nats), in chunks of windows (bounded memory), each
    chunk at scale 1, averaged over ``num_particles`` draws."""
    elbo = pyro.infer.Trace_ELBO()
    W = data.mask.shape[0]
    total = 0.0
    with torch.no_grad():
        for s in range(0, W, chunk_windows):
            idx = torch.arange(s, min(s + chunk_windows, W), device=data.mask.device)
            part = data.index(idx)
            part = ResidualBatch(part.recent, part.p_bar, part.residual, part.mask, len(idx))
            total += sum(elbo.loss(lambda d: residual_model(bnsp, d), lambda d: residual_guide(bnsp, d), part)
                         for _ in range(num_particles)) / num_particles
    return total / max(int(data.mask.sum()), 1)
