"""Networks of BNSP-SFM (paper Sec. 3.3-3.4, Table 1): plain ``torch.nn`` modules, no Pyro sites.

* :class:`GoalNetwork` (eq. attractionNet): ``[mu, log sigma] of k_goal^t = GN(p^t, v^t, p^T)``.
  State path ``Linear(4 -> 64) -> ReLU -> LSTMCell(256) -> Linear(16) = f_goal^t``; goal path
  ``MLP [64, 256] -> 16 = f_goal^T``; decoder ``MLP [512, 256, 512] -> 2`` on ``[f_goal^t, f_goal^T]``.
* :class:`CollisionNetwork` (eq. repulsionNet): the same architecture, with the agent's own state in
  the LSTM path and each neighbour's relative state (input 4) in the MLP path; one output per pair.
* :class:`ResidualCVAE` (Fig. cvae, Table 1): ``E3 [2, 8, 16] -> 16`` encodes the residual,
  ``E4 [18, 512, 256] -> 16`` the condition ``(p^{t-M:t}, p_bar^{t+1})``, ``E5 [32, 8, 50] -> 32`` gives
  ``(mu_z, log sigma_z)`` (16 each), ``D6 [32, 1024, 512, 1024] -> 2`` decodes ``[z, E4]`` to a residual.

Choices made here (the paper does not fix them), each a config field:

* Inputs are translation invariant and normalised: positions enter as differences divided by
  ``length_scale`` (px), velocities divided by ``speed_scale`` (px/s). The goal network's state is
  ``((p^t - p^T) / L, v^t / V)`` and its goal input ``(p^T - p^t) / L``; the collision network's LSTM
  sees ``v_i / V`` only (an agent's absolute position carries no translation-invariant information) and
  its neighbour MLP ``((p_j - p_i) / L, (v_j - v_i) / V)``.
* Outputs are parameterised around the prior (priors: ``k_goal ~ N(1.1216, 0.1255)``; ``k_col`` of mean 1 and
  sd 0.5 m/s^2, lognormal by default, :func:`k_col_law`): ``mu = prior_mean + prior_sd * out_0``,
  ``sigma = prior_sd * exp(out_1)`` with ``out_1`` clamped to ``[log_ratio_min, log_ratio_max]`` (for the lognormal
  ``k_col``, of ``log k_col``). The last layer starts at zero, so an untrained network returns the prior.
* The reference code's MLPs use BatchNorm (``model_repulsion.py::MLP_BN``); we use plain ReLU MLPs,
  since batch statistics over padded, masked agents are ill defined.
"""
from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass

import pyro.distributions as dist
import torch
from torch import Tensor, nn

from bnsp_pyro.physics import gather_neighbours

# Priors (DESIGN section 4): k_goal = 1/tau in 1/s (reference code); k_col in m/s^2 at contact, derived for the
# metre physics (r_col 0.5 m, approaching pairs) from validation rollouts, docs/departures.md (the reference
# code's N(50, 10) px/s^2 belonged to its 100 px potential).
K_GOAL_PRIOR_MEAN = 1.1216
K_GOAL_PRIOR_SD = 0.1255
K_COL_PRIOR_MEAN = 1.0
K_COL_PRIOR_SD = 0.5
# k_env in m^2/s^2 under the default obstacle rule ("disc", bnsp_pyro.physics): the reference's N(65, 10) px^2/s^2 at
# SDD's median 25.2 px/m, rounded (docs/departures.md, seventh session).
K_ENV_PRIOR_MEAN = 0.10
K_ENV_PRIOR_SD = 0.016
# The law of every k_col_t (docs/departures.md, sixth session): "lognormal", a repulsion (k_col > 0); "normal", the
# paper's sign-free Normal. Either is parameterised by the mean and sd above.
K_COL_FAMILIES = ("lognormal", "normal")


def k_col_law(mean: float, sd: float, family: str) -> tuple[float, float]:
    """``(loc, scale)`` of the ``family`` law whose mean and sd are ``mean`` and ``sd``: for ``"lognormal"`` those of
    ``log k_col`` (moment-matched: ``scale^2 = log(1 + sd^2 / mean^2)``, ``loc = log(mean) - scale^2 / 2``)."""
    if family == "normal":
        return float(mean), float(sd)
    if family != "lognormal":
        raise ValueError(f"k_col family must be one of {K_COL_FAMILIES}, got {family!r}")
    if not (mean > 0 and sd > 0):
        raise ValueError(f"a lognormal k_col needs a positive mean and sd, got {mean:g} and {sd:g}")
    var = math.log1p((sd / mean) ** 2)
    return math.log(mean) - var / 2, math.sqrt(var)


def k_col_moments(loc: float, scale: float, family: str) -> tuple[float, float]:
    """``(mean, sd)`` of the ``family`` law with :func:`k_col_law`'s parameters ``(loc, scale)`` (its inverse)."""
    if family == "normal":
        return float(loc), float(scale)
    mean = math.exp(loc + scale ** 2 / 2)
    return mean, mean * math.sqrt(math.expm1(scale ** 2))


def k_col_distribution(loc: Tensor, scale: Tensor, family: str) -> dist.Distribution:
    """The law of ``k_col`` (m/s^2) from :func:`k_col_law`'s parameters: ``Normal`` or ``LogNormal(loc, scale)``."""
    return dist.LogNormal(loc, scale) if family == "lognormal" else dist.Normal(loc, scale)


def underlying_normal(fn) -> tuple[torch.distributions.Normal, bool]:
    """The Normal under a site's (masked, expanded, independent, log-normal) distribution, and whether a
    ``LogNormal`` wraps it (then the site's value is the exponential of the Normal's)."""
    lognormal = False
    while hasattr(fn, "base_dist"):
        lognormal = lognormal or isinstance(fn, torch.distributions.LogNormal)
        fn = fn.base_dist
    return fn, lognormal


def mlp(dims: tuple[int, ...]) -> nn.Sequential:
    """``Linear(d0, d1) -> ReLU -> ... -> Linear(d_{n-1}, d_n)`` (no activation after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))  # the Linear before it does not need its output
    return nn.Sequential(*layers)


def apply_masked(fn, mask: Tensor, *xs: Tensor, out_dim: int) -> Tensor:
    """``fn(*xs)`` evaluated only where ``mask`` is True (zeros elsewhere), for padded batches.

    Args:
        fn: a function of row tensors ``[P, D_i] -> [P, out_dim]``.
        mask: bool [...] selecting rows; every ``x`` is [..., D_i] (broadcast to ``mask.shape``).

    Returns:
        [..., out_dim]: same values as ``fn`` on the full batch where ``mask``, 0 elsewhere.
    """
    if mask.device.type == "meta":  # no data-dependent shapes there: dense path, same result
        y = fn(*[x.expand(*mask.shape, x.shape[-1]) for x in xs])
        return torch.where(mask[..., None], y, torch.zeros_like(y))
    sel = mask.reshape(-1).nonzero().squeeze(-1)
    # Boolean indexing of the broadcast views picks the rows without materialising the expanded inputs.
    rows = [x.expand(*mask.shape, x.shape[-1])[mask] for x in xs]
    y = fn(*rows)
    out = torch.zeros(mask.numel(), out_dim, dtype=y.dtype, device=y.device)
    return out.index_put((sel,), y).reshape(*mask.shape, out_dim)


class RowPacking:
    """The real agents of a padded ``[W, A]`` batch as packed rows, for the per-agent networks.

    The Goal Network and the Collision Network's LSTM are per agent; on padding they compute values
    nobody reads (masked sites, zeroed positions). Batches of random training windows are mostly
    padding (zara1, batch 16: 892 agent slots for 324 agents), so the guide runs them on the real rows
    only: ``pack`` selects them, ``unpack`` scatters results back (``fill`` elsewhere). Same numbers.

    Args:
        valid: bool [W, A] real agents (no sample dims; the same rows are selected in every sample).
    """

    def __init__(self, valid: Tensor):
        self.shape = tuple(valid.shape)
        self.n = valid.numel()
        # Dense on the shape-only meta device (no data-dependent sizes) and when there is no padding.
        self.dense = valid.device.type == "meta" or bool(valid.all())
        self.sel = None if self.dense else valid.reshape(-1).nonzero().squeeze(-1)

    @property
    def rows(self) -> int:
        return self.n if self.dense else int(self.sel.numel())

    def pack(self, x: Tensor) -> Tensor:
        """[..., W, A, D] -> [..., rows, D]."""
        x = x.reshape(*x.shape[:-3], self.n, x.shape[-1])
        return x if self.dense else x.index_select(-2, self.sel)

    def unpack(self, y: Tensor, fill: float = 0.0) -> Tensor:
        """[..., rows, D] -> [..., W, A, D] (``fill`` on padding)."""
        if not self.dense:
            out = y.new_full((*y.shape[:-2], self.n, y.shape[-1]), fill)
            y = out.index_copy(-2, self.sel, y)
        return y.reshape(*y.shape[:-2], *self.shape, y.shape[-1])


def _zero_last(seq: nn.Sequential) -> None:
    last = seq[-1]
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)


def _fuse_lstm(cell: nn.LSTMCell) -> tuple[Tensor, Tensor]:
    """``cell``'s parameters as one product: weight [4R, D + R] = ``[W_ih, W_hh]`` and bias
    ``b_ih + b_hh`` [4R], gate rows reordered from ``nn.LSTMCell``'s (i, f, g, o) to (i, f, o, g) so that
    the three sigmoid gates are one contiguous block."""
    R = cell.hidden_size

    def ifog(x: Tensor) -> Tensor:
        return torch.cat([x[:2 * R], x[3 * R:], x[2 * R:3 * R]])

    return ifog(torch.cat([cell.weight_ih, cell.weight_hh], 1)), ifog(cell.bias_ih + cell.bias_hh)


def _lstm_step(cell: nn.LSTMCell, x: Tensor, hidden: tuple[Tensor, Tensor],
               fused: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """``cell(x, hidden)`` over arbitrary batch dims: x [..., D], hidden ([..., R], [..., R]).

    The same function as ``nn.LSTMCell`` (its parameters and gates), computed as one matrix
    product ``[x, h] @ [W_ih, W_hh]^T`` instead of two: the input product alone (inner dim 64) runs at a
    third of the machine's matmul rate. ``fused`` is :func:`_fuse_lstm` of ``cell``, built once per
    rollout by :meth:`_RecurrentHead.fused_lstm` (default: built here). Equal to ``cell`` within float32
    rounding (``tests/test_nets.py``).
    """
    batch = x.shape[:-1]
    R = cell.hidden_size
    h, c = hidden
    h = h.expand(*batch, -1).reshape(-1, R)
    c = c.expand(*batch, -1).reshape(-1, R)
    w, b = _fuse_lstm(cell) if fused is None else fused
    gates = torch.addmm(b, torch.cat([x.reshape(-1, x.shape[-1]), h], 1), w.t())  # [P, 4R]: i, f, o, g
    if torch.is_grad_enabled():
        s, g = torch.sigmoid(gates[:, :3 * R]), torch.tanh(gates[:, 3 * R:])
        i, f, o = s.chunk(3, 1)
        c = f * c + i * g
        h = o * torch.tanh(c)
    else:  # in place: no autograd graph to keep
        s, g = gates[:, :3 * R].sigmoid_(), gates[:, 3 * R:].tanh_()
        i, f, o = s.chunk(3, 1)
        c = torch.addcmul(f * c, i, g)
        h = o * torch.tanh(c)
    return h.reshape(*batch, -1), c.reshape(*batch, -1)


def _prior_head(out: Tensor, mean: float, sd: float, lo: float, hi: float) -> tuple[Tensor, Tensor]:
    mu = mean + sd * out[..., 0]
    sigma = sd * torch.exp(out[..., 1].clamp(lo, hi))
    return mu, sigma


@dataclass(frozen=True)
class GoalNetConfig:
    """Goal Network dims (paper Sec. 3.4) and input/output scaling.

    Attributes:
        state_dim: state input, (p - p_T, v) = 4.
        embed_dim: linear layer before the LSTM (paper: 64).
        rnn_dim: LSTM size (paper: 256).
        feat_dim: features f^t and f^T (paper: 16).
        goal_input_dim: goal input (p_T - p) = 2.
        goal_hidden: goal encoder hidden layers (paper: [64, 256], then 16).
        dec_hidden: decoder hidden layers (paper: [512, 256, 512], then 2).
        length_scale: px dividing position differences (ours; ~ 2 m in ETH/UCY pixels).
        speed_scale: px/s dividing velocities (ours; ~ a walking speed in px/s).
        prior_mean: k_goal prior mean, 1/s (reference code).
        prior_sd: k_goal prior sd, 1/s (reference code).
        log_ratio_min: clamp of log(sigma / prior_sd) (ours: sigma >= prior_sd * e^-6).
        log_ratio_max: clamp of log(sigma / prior_sd) (ours: sigma <= prior_sd * e^2).
    """

    state_dim: int = 4
    embed_dim: int = 64
    rnn_dim: int = 256
    feat_dim: int = 16
    goal_input_dim: int = 2
    goal_hidden: tuple = (64, 256)
    dec_hidden: tuple = (512, 256, 512)
    length_scale: float = 100.0
    speed_scale: float = 50.0
    prior_mean: float = K_GOAL_PRIOR_MEAN
    prior_sd: float = K_GOAL_PRIOR_SD
    log_ratio_min: float = -6.0
    log_ratio_max: float = 2.0


@dataclass(frozen=True)
class CollisionNetConfig:
    """Collision Network dims (paper Sec. 3.4: as the Goal Network, neighbour input 4).

    Attributes:
        state_dim: agent LSTM input, v_i / speed_scale = 2 (position dropped: translation invariance).
        embed_dim, rnn_dim, feat_dim: as :class:`GoalNetConfig` (64, 256, 16).
        neighbour_input_dim: ((p_j - p_i), (v_j - v_i)) = 4 (paper).
        neighbour_hidden: neighbour encoder hidden layers (paper: [64, 256], then 16).
        dec_hidden: decoder hidden layers (paper: [512, 256, 512], then 2).
        length_scale: px; speed_scale: px/s (ours).
        prior_mean, prior_sd: k_col prior, m/s^2 (:data:`K_COL_PRIOR_MEAN`, :data:`K_COL_PRIOR_SD`).
        log_ratio_min, log_ratio_max: clamp of log(scale / prior scale) (of log k_col for the lognormal law).
    """

    state_dim: int = 2
    embed_dim: int = 64
    rnn_dim: int = 256
    feat_dim: int = 16
    neighbour_input_dim: int = 4
    neighbour_hidden: tuple = (64, 256)
    dec_hidden: tuple = (512, 256, 512)
    length_scale: float = 100.0
    speed_scale: float = 50.0
    prior_mean: float = K_COL_PRIOR_MEAN
    prior_sd: float = K_COL_PRIOR_SD
    log_ratio_min: float = -6.0
    log_ratio_max: float = 2.0
    # Where the guide's mean starts (m/s^2, at the prior's scale); None = the prior (the default: a repulsion to start from).
    init_mean: float | None = None


class _RecurrentHead(nn.Module):
    """The part GN and CN share (paper Sec. 3.4): state -> Linear -> LSTMCell -> Linear feature, a
    decoder MLP to ``(mu, log sigma)`` whose last layer starts at zero (the prior), and the LSTM state."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self._fused: tuple[Tensor, Tensor] | None = None  # set inside fused_lstm() only
        self.embed = nn.Linear(cfg.state_dim, cfg.embed_dim)
        self.cell = nn.LSTMCell(cfg.embed_dim, cfg.rnn_dim)
        self.state_out = nn.Linear(cfg.rnn_dim, cfg.feat_dim)
        self._build_second_input(cfg)  # before the decoder: keeps the parameter (and init RNG) order
        self.dec = mlp((2 * cfg.feat_dim, *cfg.dec_hidden, 2))
        _zero_last(self.dec)

    def _build_second_input(self, cfg) -> None:
        """The encoder of the second input (the goal for GN, the neighbour for CN)."""
        raise NotImplementedError

    def init_hidden(self, batch_shape, device=None) -> tuple[Tensor, Tensor]:
        """Zero LSTM state ``(h, c)``, each float32 [*batch_shape, rnn_dim]."""
        z = torch.zeros(*batch_shape, self.cfg.rnn_dim, device=device)
        return z, z.clone()

    @contextmanager
    def fused_lstm(self):
        """Within the block the LSTM's fused weight (:func:`_fuse_lstm`) is built once, not at every step:
        a rollout wraps its time loop in it. Same numbers; the weight stays in the autograd graph."""
        prev, self._fused = self._fused, _fuse_lstm(self.cell)
        try:
            yield self
        finally:
            self._fused = prev

    def _advance(self, state: Tensor, hidden: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        return _lstm_step(self.cell, torch.relu_(self.embed(state)), hidden, self._fused)


class GoalNetwork(_RecurrentHead):
    """Amortised ``q(k_goal^t) = Normal(mu, sigma)`` (eq. attractionNet).

    Args:
        cfg: dims and scales.
    """

    def __init__(self, cfg: GoalNetConfig = GoalNetConfig()):
        super().__init__(cfg)

    def _build_second_input(self, cfg) -> None:
        self.goal_enc = mlp((cfg.goal_input_dim, *cfg.goal_hidden, cfg.feat_dim))

    def advance(self, pos: Tensor, vel: Tensor, goal: Tensor, hidden: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """Advance the LSTM by one state without the outputs (history warm-up; the same ``hidden`` as
        :meth:`forward`, without its goal encoder and decoder)."""
        c = self.cfg
        return self._advance(torch.cat([(pos - goal) / c.length_scale, vel / c.speed_scale], -1), hidden)

    def forward(self, pos: Tensor, vel: Tensor, goal: Tensor,
                hidden: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        """One step.

        Args:
            pos: float [..., 2] current positions, px.
            vel: float [..., 2] current velocities, px/s.
            goal: float [..., 2] destinations, px.
            hidden: ``(h, c)`` [..., rnn_dim] from :meth:`init_hidden` or the previous step.

        Returns:
            ``(mu [...], sigma [...] > 0, hidden)``: the Normal over ``k_goal`` (1/s) and the new state.
        """
        c = self.cfg
        to_goal = (goal - pos) / c.length_scale  # [..., 2]
        state = torch.cat([-to_goal, vel / c.speed_scale], -1)  # [..., 4]
        hidden = self._advance(state, hidden)
        f_t = self.state_out(hidden[0])  # [..., 16]
        f_T = self.goal_enc(to_goal)  # [..., 16]
        out = self.dec(torch.cat([f_t, f_T], -1))  # [..., 2]
        mu, sigma = _prior_head(out, c.prior_mean, c.prior_sd, c.log_ratio_min, c.log_ratio_max)
        return mu, sigma, hidden


class CollisionNetwork(_RecurrentHead):
    """Amortised ``q(k_col^t_ij)`` per neighbour pair (eq. repulsionNet): the ``family`` law
    (:func:`k_col_distribution`) of ``(loc_ij, scale_ij)``, centred on the prior's :func:`k_col_law` parameters
    ``(loc0, scale0)``: ``loc = loc0 + scale0 * out_0``, ``scale = scale0 * exp(out_1)``.

    Args:
        cfg: dims and scales.
        family: ``"lognormal"`` (a repulsion, the default) or ``"normal"`` (the paper's free sign).
    """

    def __init__(self, cfg: CollisionNetConfig = CollisionNetConfig(), family: str = "lognormal"):
        super().__init__(cfg)
        self.family = family
        self.prior_loc, self.prior_scale = k_col_law(cfg.prior_mean, cfg.prior_sd, family)
        if cfg.init_mean is not None:
            with torch.no_grad():
                loc = self._loc_of_mean(cfg.init_mean)
                self.dec[-1].bias[0] = (loc - self.prior_loc) / self.prior_scale

    def _loc_of_mean(self, mean: float) -> float:
        """The ``loc`` at which the law at the prior's ``scale`` has mean ``mean`` (m/s^2)."""
        if self.family == "normal":
            return float(mean)
        if not mean > 0:
            raise ValueError(f"a lognormal k_col needs a positive init_mean, got {mean:g}")
        return math.log(mean) - self.prior_scale ** 2 / 2

    def law(self, loc: Tensor, scale: Tensor) -> dist.Distribution:
        """The distribution of ``k_col`` (m/s^2) of :meth:`pairs`' ``(loc, scale)``."""
        return k_col_distribution(loc, scale, self.family)

    def _build_second_input(self, cfg) -> None:
        self.neighbour_enc = mlp((cfg.neighbour_input_dim, *cfg.neighbour_hidden, cfg.feat_dim))

    def advance(self, vel: Tensor, hidden: tuple[Tensor, Tensor]) -> tuple[Tensor, Tensor]:
        """Advance the agent's LSTM by one state without evaluating any pair (history warm-up)."""
        return self._advance(vel / self.cfg.speed_scale, hidden)

    def forward(self, pos: Tensor, vel: Tensor, idx: Tensor, mask: Tensor, hidden: tuple[Tensor, Tensor],
                others: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        """One step.

        Args:
            pos: float [..., A, 2] positions, px.
            vel: float [..., A, 2] velocities, px/s.
            idx: long [..., A, N] neighbour indices; mask: bool [..., A, N] (from ``physics.neighbours``).
            hidden: ``(h, c)`` [..., A, rnn_dim].
            others: optional ``(positions, velocities)`` [..., A, 2] at which the other agents are seen
                (default ``(pos, vel)``; the ground-truth-neighbours oracle passes their true states).

        Returns:
            ``(loc [..., A, N], scale [..., A, N] > 0, hidden)``: the parameters of :meth:`law` per pair, the law
            of ``k_col`` (m/s^2); masked slots return the prior's ``(prior_loc, prior_scale)``.
        """
        hidden = self.advance(vel, hidden)
        mu, sigma = self.pairs(pos, vel, idx, mask, self.state_out(hidden[0]), others)
        return mu, sigma, hidden

    def pairs(self, pos: Tensor, vel: Tensor, idx: Tensor, mask: Tensor, f_i: Tensor,
              others: tuple[Tensor, Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """The pair part of :meth:`forward` from the agents' LSTM features ``f_i`` [..., A, feat_dim]
        (``state_out`` of the advanced hidden state), for callers that run the LSTM on packed rows."""
        c = self.cfg
        o_pos, o_vel = (pos, vel) if others is None else others
        rel_p = (gather_neighbours(o_pos, idx) - pos.unsqueeze(-2)) / c.length_scale  # [..., A, N, 2]
        rel_v = (gather_neighbours(o_vel, idx) - vel.unsqueeze(-2)) / c.speed_scale  # [..., A, N, 2]
        shape = mask.shape  # [..., A, N]
        f_i = f_i.unsqueeze(-2).expand(*shape, f_i.shape[-1])  # [..., A, N, 16]
        # The encoder and decoder run on the real pairs only (typically a few per agent, out of N
        # padded slots): boolean selection -> MLPs -> scatter back. Same numbers, far fewer FLOPs.
        out = apply_masked(lambda fi, xj: self.dec(torch.cat([fi, self.neighbour_enc(xj)], -1)), mask,
                           f_i, torch.cat([rel_p, rel_v], -1), out_dim=2)  # [..., A, N, 2]
        loc, scale = _prior_head(out, self.prior_loc, self.prior_scale, c.log_ratio_min, c.log_ratio_max)
        loc = torch.where(mask, loc, torch.full_like(loc, self.prior_loc))
        scale = torch.where(mask, scale, torch.full_like(scale, self.prior_scale))
        return loc, scale


@dataclass(frozen=True)
class CVAEConfig:
    """Residual CVAE dims (paper Table 1) and scaling.

    Attributes:
        history_len: M + 1 positions in the condition (Table 1: M = 7).
        residual_hidden: E3 hidden layers (Table 1: [2, 8, 16, 16]).
        feat_dim: E3 / E4 output (16).
        cond_hidden: E4 hidden layers (Table 1: [18, 512, 256, 16]).
        latent_hidden: E5 hidden layers (Table 1: [32, 8, 50, 32]).
        z_dim: latent size (E5 output 32 = mu and log sigma of 16; reference ``zdim = 16``).
        dec_hidden: D6 hidden layers (Table 1: [32, 1024, 512, 1024, 2]).
        length_scale: px dividing the condition's relative positions (ours).
        residual_scale: px dividing residuals in and multiplying them out (ours).
        sigma_latent: prior sd of z at prediction time (Table 1: 1.3).
        log_scale_min, log_scale_max: clamp of log sigma_z (ours).
        zero_init: start D6's and E5's last layers at zero (ours), so that the untrained CVAE *is* the
            no-residual model (residual 0, q(z) = N(0, I) = prior, KL 0) and phase 2 only moves away from
            it where the data pay for it. With the default init the decoder starts by adding ~px-sized
            noise that the ELBO must first unlearn (it did not, in 150 or 800 steps on zara1).
    """

    history_len: int = 8
    residual_hidden: tuple = (8, 16)
    feat_dim: int = 16
    cond_hidden: tuple = (512, 256)
    latent_hidden: tuple = (8, 50)
    z_dim: int = 16
    dec_hidden: tuple = (1024, 512, 1024)
    length_scale: float = 100.0
    residual_scale: float = 10.0
    sigma_latent: float = 1.3
    log_scale_min: float = -7.0
    log_scale_max: float = 3.0
    zero_init: bool = True


class ResidualCVAE(nn.Module):
    """Networks of the residual CVAE (paper Fig. cvae): E3, E4, E5 and D6.

    Args:
        cfg: dims and scales.
    """

    def __init__(self, cfg: CVAEConfig = CVAEConfig()):
        super().__init__()
        self.cfg = cfg
        cond_dim = 2 * cfg.history_len + 2  # 18 (Table 1)
        self.e3 = mlp((2, *cfg.residual_hidden, cfg.feat_dim))
        self.e4 = mlp((cond_dim, *cfg.cond_hidden, cfg.feat_dim))
        self.e5 = mlp((2 * cfg.feat_dim, *cfg.latent_hidden, 2 * cfg.z_dim))
        self.d6 = mlp((cfg.z_dim + cfg.feat_dim, *cfg.dec_hidden, 2))
        if cfg.zero_init:
            for last in (self.d6[-1], self.e5[-1]):
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)

    def encode_condition(self, history: Tensor, p_bar: Tensor) -> Tensor:
        """E4 of the condition ``(p^{t-M:t}, p_bar^{t+1})``.

        Args:
            history: float [..., M+1, 2] positions, px, oldest first (``history[..., -1, :] = p^t``).
            p_bar: float [..., 2] physics prediction ``p_bar^{t+1}``, px.

        Returns:
            float [..., feat_dim] condition feature. Input (18 = Table 1): ``(history - p_bar) / L``
            flattened (16) and ``(p_bar - p^t) / L`` (2; the step itself, kept explicit).
        """
        return self.e4(self.condition_input(history, p_bar))

    def condition_input(self, history: Tensor, p_bar: Tensor) -> Tensor:
        """The 18 inputs of E4 (see :meth:`encode_condition`)."""
        L = self.cfg.length_scale
        rel = (history - p_bar.unsqueeze(-2)) / L  # [..., M+1, 2]
        return torch.cat([rel.flatten(-2), (p_bar - history[..., -1, :]) / L], -1)  # [..., 18]

    def decode_masked(self, z: Tensor, history: Tensor, p_bar: Tensor, mask: Tensor) -> Tensor:
        """``decode(z, encode_condition(history, p_bar))`` on the rows where ``mask`` only (0 elsewhere)."""
        x = self.condition_input(history, p_bar)
        return apply_masked(lambda zz, xx: self.decode(zz, self.e4(xx)), mask, z, x, out_dim=2)

    def posterior(self, residual: Tensor, cond_feat: Tensor) -> tuple[Tensor, Tensor]:
        """E5(E3(r), E4(cond)): ``q(z | r, cond)``.

        Args:
            residual: float [..., 2] ``r = p^{t+1} - p_bar^{t+1}``, px.
            cond_feat: float [..., feat_dim] from :meth:`encode_condition`.

        Returns:
            ``(loc, scale)``, each float [..., z_dim], scale > 0.
        """
        c = self.cfg
        h = self.e5(torch.cat([self.e3(residual / c.residual_scale), cond_feat], -1))  # [..., 2 z]
        loc, log_scale = h[..., :c.z_dim], h[..., c.z_dim:]
        return loc, torch.exp(log_scale.clamp(c.log_scale_min, c.log_scale_max))

    def decode(self, z: Tensor, cond_feat: Tensor) -> Tensor:
        """D6([z, E4(cond)]).

        Args:
            z: float [..., z_dim] latent.
            cond_feat: float [..., feat_dim].

        Returns:
            float [..., 2] residual, px.
        """
        return self.d6(torch.cat([z, cond_feat], -1)) * self.cfg.residual_scale


class MemberLinear(nn.Module):
    """S independent ``nn.Linear(d_in, d_out)`` layers (the members of a seed ensemble) applied in one batched
    matrix product: x [S, ..., d_in] -> [S, ..., d_out], member s's rows through member s's weights.

    Each member's weights are initialised as ``nn.Linear``'s; ``weight`` is [S, d_out, d_in] and ``bias``
    [S, d_out], so ``weight[s]`` is what ``nn.Linear.weight`` would be.
    """

    def __init__(self, members: int, d_in: int, d_out: int, bias: bool = True):
        super().__init__()
        layers = [nn.Linear(d_in, d_out, bias=bias) for _ in range(members)]
        self.weight = nn.Parameter(torch.stack([lin.weight.detach() for lin in layers]))
        self.bias = nn.Parameter(torch.stack([lin.bias.detach() for lin in layers])) if bias else None

    def forward(self, x: Tensor) -> Tensor:
        S, d_out, d_in = self.weight.shape
        flat = x.reshape(S, -1, d_in)
        wt = self.weight.transpose(1, 2)
        y = torch.bmm(flat, wt) if self.bias is None else torch.baddbmm(self.bias.unsqueeze(1), flat, wt)
        return y.reshape(*x.shape[:-1], d_out)


def member_mlp(members: int, dims: tuple[int, ...]) -> nn.Sequential:
    """:func:`mlp` with :class:`MemberLinear` layers: S independent MLPs, one batched pass (inputs [S, ..., d0])."""
    layers: list[nn.Module] = []
    for i in range(len(dims) - 1):
        layers.append(MemberLinear(members, dims[i], dims[i + 1]))
        if i < len(dims) - 2:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)
