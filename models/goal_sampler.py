"""The goal sampler: a conditional VAE over each agent's endpoint, trained as a Pyro model/guide pair (DESIGN
section 4, "Destinations" (a); PECNet / Y-net-endpoint style).

BNSP rolls every agent out towards a goal, its endpoint F = 12 steps after the last observed position. Training uses
the true endpoint; a forecast needs goals drawn from the observed history alone, which is what this model learns.
Per window and agent, given the observed history ``h = p^{0..H-1}`` (H = 8 positions, px)::

    frame            o = p^{H-1},  R = rotation taking the heading of h to +x,  L = length_scale_px
    neighbours       n_j = R (p_j^{H-2..H-1} - o) / L,  j = the M agents nearest to o at frame H-1
    history code     c = E_h( R (h - o) / L ) + W_n max_j E_n(n_j)               (translation invariant)
    goal_z           z ~ Normal(0, I_Z)                                          [W, A, 1] x Z
    goal             p^T ~ Normal(o + L R^T D(z, c), sigma_goal)                 [W, A, 1] x 2, px
    guide            z ~ Normal(E_q(R (p^T - o) / L, c))        (the prior when p^T is not given)

``Trace_ELBO`` on this pair is the CVAE loss: ``|p^T - loc|^2 / (2 sigma^2) + KL(q(z) || N(0, I))`` per scored agent,
plus ``2 log sigma`` since ``sigma_goal`` is learned (the ELBO then weighs reconstruction against the KL by the
actual endpoint spread instead of a hand-set beta).

=========  ===================================  ===========  =====  ==================
site       distribution                         batch        event  plate
=========  ===================================  ===========  =====  ==================
``goal_z`` Normal(0, I) / guide Normal(E_q)      [W, A, 1]    [Z]    windows x agents
``goal``   Normal(o + L R^T D(z, c), sigma)      [W, A, 1]    [2]    windows x agents
=========  ===================================  ===========  =====  ==================

Plates come from :mod:`models.sites` (windows dim -3, agents dim -2), masked by ``valid``. The agent's own frame
(:func:`bnsp_pyro.goal_features.heading_frame`) makes the network translation and rotation equivariant, so that what
it learns about walking transfers to an unseen scene's layout. The neighbour code lets the endpoints of people who
walk together or give way depend on each other; it is max-pooled, so the order of the neighbours does not matter.
Training scales each agent's offsets about its last observed position by a random factor
(:func:`bnsp_pyro.goal_features.scale_about_last`): the same walk at another speed, or in an image with another number
of pixels per metre, since the leave-one-out test scene is always unseen. There is no scene map: the walkable maps of
ETH/UCY are coarse, and many true endpoints fall on cells they mark unwalkable.

:meth:`GoalSampler.candidates` draws decoder means (no ``sigma_goal`` noise) at a given prior scale; how many, at which
scale, and how they are reduced to a forecast's K goals is the forecast policy's choice
(``inference.goals.sample_goals``, ``inference.policy.ForecastPolicy``, :mod:`bnsp_pyro.goal_reduction`). Phase 0
trains a seed ensemble of ``members`` such samplers (:attr:`GoalSampler.pool`), whose candidates are pooled.
``docs/goal_sampler.md`` records what was measured for each of these choices, and what was tried and not kept.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass, replace

import pyro
import pyro.distributions as dist
import torch
from torch import Tensor, nn

from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.goal_features import draw, heading_frame, neighbour_offsets, to_local, to_px
from bnsp_pyro.nets import MemberLinear, member_mlp
from models import sites

GOAL_Z = "goal_z"  # per-agent latent of the goal CVAE (defined here, not in models.sites)
FORECAST_BUFFERS = ("latent_scale", "use_kmedians")  # forecast-time choices older checkpoints kept as buffers


@dataclass(frozen=True)
class GoalSamplerConfig:
    """What the goal sampler is: its dims, its frame and its training (every field shapes the trained weights).

    Attributes:
        hist_hidden: history encoder E_h hidden layers (input 2 (H - 1) = 14 normalised offsets).
        feat_dim: history code c.
        enc_hidden: guide encoder E_q hidden layers (input goal 2 + c).
        dec_hidden: decoder D hidden layers (input z + c, output 2 normalised offsets).
        z_dim: latent ``goal_z`` size Z.
        length_scale_px: L, px dividing every offset (about 2 m in ETH/UCY pixels).
        rotate: rotate by the heading (the agent's own frame; module docstring).
        min_heading_px: px; a last step shorter than this falls back to the whole-history heading.
        sigma_goal_px: likelihood scale of ``goal`` (px); the initial value when ``learn_sigma``.
        learn_sigma: learn ``sigma_goal`` (floored at ``sigma_min_px``).
        sigma_min_px: px floor of the learned ``sigma_goal``.
        social_neighbours: M, the nearest other agents (at the last observed frame) whose last two observed
            positions enter the history code (0 = history only).
        nbr_hidden: per-neighbour encoder hidden layers (input 4 normalised offsets).
        members: S, a seed ensemble: phase 0 trains S samplers (seeds ``seed``, ``seed + 1``, ...; the first is the
            one a single sampler would be), whose candidates a forecast pools. 1 = one sampler.
        scale_augment: a, training-time scale augmentation: each training agent's offsets from its last observed
            position (history, endpoint, neighbours) times ``s = exp(u)``, ``u ~ Uniform(-a, a)`` drawn afresh every
            step (default ln(2) / 2: s between 0.71 and 1.41); 0 = none.
    """

    hist_hidden: tuple = (128, 128)
    feat_dim: int = 64
    enc_hidden: tuple = (128, 128)
    dec_hidden: tuple = (128, 128)
    z_dim: int = 16
    length_scale_px: float = 100.0
    rotate: bool = True
    min_heading_px: float = 1.0
    sigma_goal_px: float = 10.0
    learn_sigma: bool = True
    sigma_min_px: float = 1.0
    social_neighbours: int = 8
    nbr_hidden: tuple = (64, 64)
    members: int = 5
    scale_augment: float = 0.3466  # ln(2) / 2: s in [0.71, 1.41]


MEMBERS_PLATE, MEMBERS_DIM = "members", -4  # the seed ensemble's plate, left of the windows plate


def _load_hook(module, state, prefix, *args, **kwargs):
    """Older single-sampler checkpoints load: without the forecast-time choices they kept as buffers
    (:data:`FORECAST_BUFFERS`; the forecast policy holds them now), and with the member dim their weights lacked."""
    for name in FORECAST_BUFFERS:
        state.pop(prefix + name, None)
    if module.num_members == 1:
        own = module.state_dict()
        for k, v in own.items():
            got = state.get(prefix + k)
            if isinstance(got, torch.Tensor) and got.dim() == v.dim() - 1:
                state[prefix + k] = got.unsqueeze(0)


@dataclass
class GoalBatch:
    """Goal-sampler data (model units px).

    Attributes:
        hist: float32 [W, A, H, 2] observed positions (complete for ``valid`` agents).
        valid: bool [W, A] agents used (scored agents for training).
        goal: float32 [W, A, 2] true endpoint p^T, or None (then ``goal`` is sampled).
        num_windows: total windows of the data set (subsampling scale of the windows plate).
        nbr: float32 [W, A, M, 2, 2] px, or None: :func:`bnsp_pyro.goal_features.neighbour_offsets` (with
            ``social_neighbours``; None -> computed from ``hist`` with the ``valid`` agents as the neighbours).
        nbr_mask: bool [W, A, M] neighbour slot in use.
    """

    hist: Tensor
    valid: Tensor
    goal: Tensor | None = None
    num_windows: int | None = None
    nbr: Tensor | None = None
    nbr_mask: Tensor | None = None


class GoalSampler(nn.Module):
    """Endpoint CVAE (module docstring); ``model`` / ``guide`` take a :class:`GoalBatch`.

    ``members`` S > 1 makes it a seed ensemble of S such CVAEs as one batched model: every weight has a leading
    member dim (:class:`bnsp_pyro.nets.MemberLinear`), so one forward and one backward pass trains all S. Its Pyro
    pair then has a ``members`` plate (:data:`MEMBERS_DIM`) left of the windows and agents plates and reads a
    :class:`GoalBatch` whose tensors have the leading member dim (each member its own windows). ``Trace_ELBO`` is
    the sum of the members' own ELBOs, so the gradient of member s's weights is that of its own ELBO alone, and
    ``ClippedAdam`` clips and steps element-wise: no member's update depends on another's. :meth:`candidates` draws
    every member's candidates for the same agents in one pass. :meth:`from_seeds` initialises member s from its own
    seed, :meth:`select` takes some members out, :meth:`member_states` gives each member's own state dict.
    With S = 1 (the default) inputs may omit the member dim, and the sites are those of the table above.
    """

    def __init__(self, cfg: GoalSamplerConfig = GoalSamplerConfig(), members: int = 1):
        super().__init__()
        if members < 1:
            raise ValueError(f"GoalSampler: members must be >= 1, got {members}")
        self.cfg = cfg
        self.num_members = S = int(members)
        self.hist_enc = member_mlp(S, (2 * (H_OBS - 1), *cfg.hist_hidden, cfg.feat_dim))
        self.post_enc = member_mlp(S, (2 + cfg.feat_dim, *cfg.enc_hidden, 2 * cfg.z_dim))
        h0 = cfg.dec_hidden[0]
        # D(z, c) = MLP(ReLU(W_z z + W_c c)): the c-part of the first layer is computed once per agent,
        # not once per candidate (thousands of candidates per agent at forecast time).
        self.dec_z = MemberLinear(S, cfg.z_dim, h0)
        self.dec_c = MemberLinear(S, cfg.feat_dim, h0, bias=False)
        self.dec = member_mlp(S, tuple(cfg.dec_hidden) + (2,))
        if cfg.social_neighbours > 0:
            # c = E_h(h) + W_n maxpool_j E_n(R (p_j^{H-2..H-1} - o) / L): the pool is order-invariant
            self.nbr_enc = member_mlp(S, (4, *cfg.nbr_hidden))
            self.nbr_out = MemberLinear(S, cfg.nbr_hidden[-1], cfg.feat_dim)
        log_s = torch.full((S,), math.log(max(cfg.sigma_goal_px - cfg.sigma_min_px, 1e-3)))
        if cfg.learn_sigma:
            self.log_sigma_excess = nn.Parameter(log_s)
        else:
            self.register_buffer("log_sigma_excess", log_s)
        self.register_load_state_dict_pre_hook(_load_hook)

    # ------------------------------------------------------------------------------- members
    @classmethod
    def from_seeds(cls, cfg: GoalSamplerConfig, seeds) -> "GoalSampler":
        """An ensemble whose member s is initialised from ``seeds[s]`` alone (the weights one sampler built after
        ``torch.manual_seed(seeds[s])`` would have); the global RNG state is left as it was."""
        parts = []
        for seed in seeds:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(int(seed))
                parts.append(cls(cfg).state_dict())
        gs = cls(cfg, members=len(parts))
        gs.load_member_states(parts)
        return gs

    def member_states(self) -> list[dict]:
        """Each member's own state dict (the one a ``GoalSampler(cfg)`` of that member alone would hold)."""
        st = self.state_dict()
        return [{k: v[s:s + 1].clone() for k, v in st.items()} for s in range(self.num_members)]

    def load_member_states(self, states: list[dict]) -> None:
        """Set the weights of every member from a list of single-member state dicts (:meth:`member_states`)."""
        if len(states) != self.num_members:
            raise ValueError(f"GoalSampler: {len(states)} member states for {self.num_members} members")
        self.load_state_dict({k: torch.cat([s[k] for s in states]) for k in self.state_dict()})

    def select(self, idx) -> "GoalSampler":
        """A new sampler of the members ``idx`` (copies; ``select([0])`` = the first member alone), frozen as this
        one is."""
        idx = [int(i) for i in idx]
        gs = GoalSampler(self.cfg, members=len(idx)).to(self.device)
        states = self.member_states()
        gs.load_member_states([states[i] for i in idx])
        for p, q in zip(gs.parameters(), self.parameters()):
            p.requires_grad_(q.requires_grad)
        return gs.train(self.training)

    @property
    def device(self) -> torch.device:
        """Where the sampler's weights are (inputs go there)."""
        return self.dec_c.weight.device

    # ------------------------------------------------------------------------------- networks
    @property
    def sigma_goal(self) -> Tensor:
        """Likelihood scale of ``goal``, px: [S], one per member."""
        return self.cfg.sigma_min_px + self.log_sigma_excess.exp()

    def encode(self, hist: Tensor, nbr: Tensor | None = None,
               nbr_mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """History code and frame of every member.

        Args:
            hist: [S, ..., H, 2] px (the leading dim: one input per member).
            nbr: [S, ..., M, 2, 2] px neighbour offsets (:func:`bnsp_pyro.goal_features.neighbour_offsets`);
                needed with ``social_neighbours``, ignored without.
            nbr_mask: bool [S, ..., M].

        Returns:
            (c [S, ..., feat_dim], origin [S, ..., 2] px, R [S, ..., 2, 2]).
        """
        cfg = self.cfg
        origin, R = heading_frame(hist, cfg.min_heading_px, cfg.rotate)
        local = to_local(hist[..., :-1, :], origin, R, cfg.length_scale_px)  # [S, ..., H-1, 2]
        c = self.hist_enc(local.flatten(-2))
        if cfg.social_neighbours > 0:
            if nbr is None or nbr_mask is None:
                raise ValueError("GoalSampler.encode: social_neighbours > 0 needs the neighbour offsets")
            loc = torch.einsum("...ij,...mtj->...mti", R, nbr) / cfg.length_scale_px  # [S, ..., M, 2, 2]
            e = self.nbr_enc(loc.flatten(-2))  # [S, ..., M, n]
            e = e.masked_fill(~nbr_mask[..., None], float("-inf")).amax(-2)  # [S, ..., n]
            e = torch.where(nbr_mask.any(-1, keepdim=True), e, torch.zeros_like(e))  # no neighbour -> 0
            c = c + self.nbr_out(e)
        return c, origin, R

    def decode(self, z: Tensor, c: Tensor, c_proj: Tensor | None = None) -> Tensor:
        """Normalised endpoint D(z, c): z [S, ..., Z], c [S, ..., feat] (or ``c_proj`` = ``dec_c(c)``, broadcast
        against ``dec_z(z)``) -> [S, ..., 2]."""
        cp = self.dec_c(c) if c_proj is None else c_proj
        return self.dec(torch.relu(self.dec_z(z) + cp))

    def posterior(self, goal: Tensor, c: Tensor, origin: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
        """q(z | p^T, h): goal [S, ..., 2] px -> (loc [S, ..., Z], scale [S, ..., Z])."""
        g = to_local(goal.unsqueeze(-2), origin, R, self.cfg.length_scale_px).squeeze(-2)  # [S, ..., 2]
        out = self.post_enc(torch.cat([g, c], -1))
        loc, log_scale = out.chunk(2, -1)
        return loc, torch.nn.functional.softplus(log_scale) + 1e-4

    # ------------------------------------------------------------------------------- Pyro
    def _batch(self, hist, valid, goal, num_windows) -> tuple[GoalBatch, bool]:
        """The batch with the leading member dim (a batch without it gives every member the same windows), and
        whether the sites carry the ``members`` plate (not for one member given no member dim)."""
        b = hist if isinstance(hist, GoalBatch) else GoalBatch(hist, valid, goal, num_windows)
        S = self.num_members
        lead = b.valid.dim() == 3
        if lead and b.valid.shape[0] != S:
            raise ValueError(f"GoalSampler: a batch for {b.valid.shape[0]} members, the sampler has {S}")
        if not lead:
            ex = lambda t: None if t is None else t.unsqueeze(0).expand(S, *t.shape)  # noqa: E731
            b = GoalBatch(ex(b.hist), ex(b.valid), ex(b.goal), b.num_windows, ex(b.nbr), ex(b.nbr_mask))
        m = self.cfg.social_neighbours
        if m > 0 and b.nbr is None:  # a new batch: the caller's is left as it was
            off, mask = neighbour_offsets(b.hist.flatten(0, 1), b.valid.flatten(0, 1), m)
            b = replace(b, nbr=off.unflatten(0, b.valid.shape[:2]), nbr_mask=mask.unflatten(0, b.valid.shape[:2]))
        return b, lead or S > 1

    def _plates(self, b: GoalBatch, members: bool) -> list:
        S, W, A = b.valid.shape
        plates = [pyro.plate(MEMBERS_PLATE, S, dim=MEMBERS_DIM)] if members else []
        return plates + [pyro.plate(sites.WINDOWS_PLATE, b.num_windows or W,
                                    subsample=torch.arange(W, device=b.hist.device), dim=sites.WINDOWS_DIM),
                         pyro.plate(sites.AGENTS_PLATE, A, dim=sites.AGENTS_DIM)]

    def model(self, hist, valid=None, goal=None, num_windows=None) -> Tensor:
        """Generative model (module docstring); observes ``goal`` where given.

        Args:
            hist: float32 [W, A, H, 2] px, or [S, W, A, H, 2] (each member its own windows), or a
                :class:`GoalBatch` of either (then the other arguments are ignored).
            valid: bool [W, A] (or [S, W, A]) agents in the likelihood.
            goal: float32 [W, A, 2] (or [S, W, A, 2]) px true endpoints, or None (sampled).
            num_windows: windows in the full data set (plate scale), default W.

        Returns:
            float32 [W, A, 2] px the goal (observed or sampled); [S, W, A, 2] with the ``members`` plate.
        """
        b, members = self._batch(hist, valid, goal, num_windows)
        pyro.module("goal_sampler", self)
        S, W, A = b.valid.shape
        c, origin, R = self.encode(b.hist, b.nbr, b.nbr_mask)  # [S, W, A, feat], [S, W, A, 2], [S, W, A, 2, 2]
        lead = [S] if members else []
        cut = (lambda t: t) if members else (lambda t: t.squeeze(0))
        m = cut(b.valid[..., None])  # [(S,) W, A, 1]
        zd = self.cfg.z_dim
        with contextlib.ExitStack() as stack:
            for p in self._plates(b, members):
                stack.enter_context(p)
            zeros = c.new_zeros(zd)
            z = pyro.sample(GOAL_Z, dist.Normal(zeros, torch.ones_like(zeros)).expand([*lead, W, A, 1, zd])
                            .to_event(1).mask(m))  # [(S,) W, A, 1, Z]
            zz = z.squeeze(-2) if members else z.squeeze(-2).unsqueeze(0)
            loc = to_px(self.decode(zz, c), origin, R, self.cfg.length_scale_px)  # [S, W, A, 2]
            obs = None if b.goal is None else cut(b.goal.unsqueeze(-2))  # [(S,) W, A, 1, 2]
            sigma = self.sigma_goal.reshape(S, 1, 1, 1, 1)
            g = pyro.sample(sites.GOAL, dist.Normal(cut(loc.unsqueeze(-2)), cut(sigma)).to_event(1).mask(m), obs=obs)
        return g.squeeze(-2)

    def guide(self, hist, valid=None, goal=None, num_windows=None) -> None:
        """Amortised q(goal_z | p^T, h); the prior N(0, I) when ``goal`` is None (same arguments as ``model``)."""
        b, members = self._batch(hist, valid, goal, num_windows)
        pyro.module("goal_sampler", self)
        S, W, A = b.valid.shape
        c, origin, R = self.encode(b.hist, b.nbr, b.nbr_mask)
        lead = [S] if members else []
        cut = (lambda t: t) if members else (lambda t: t.squeeze(0))
        m = cut(b.valid[..., None])
        with contextlib.ExitStack() as stack:
            for p in self._plates(b, members):
                stack.enter_context(p)
            if b.goal is None:
                zeros = c.new_zeros(self.cfg.z_dim)
                d = dist.Normal(zeros, torch.ones_like(zeros)).expand([*lead, W, A, 1, self.cfg.z_dim])
            else:
                loc, scale = self.posterior(b.goal, c, origin, R)  # [S, W, A, Z]
                d = dist.Normal(cut(loc.unsqueeze(-2)), cut(scale.unsqueeze(-2)))
            pyro.sample(GOAL_Z, d.to_event(1).mask(m))

    # ------------------------------------------------------------------------------- prediction
    @torch.no_grad()
    def candidates(self, h: Tensor, nbr: Tensor | None, nbr_mask: Tensor | None, n: int,
                   generator: torch.Generator | None = None, latent_scale: float = 1.0
                   ) -> tuple[Tensor, Tensor, Tensor]:
        """``n`` decoder means per agent and member from the history alone, before any reduction: every member's
        candidates for the same agents in one pass (vectorised over members, agents and candidates).

        Args:
            h: float32 [b, H, 2] px histories; nbr, nbr_mask: their
                :func:`bnsp_pyro.goal_features.neighbour_offsets` rows (None without ``social_neighbours``).
            n: candidates per agent and member.
            generator: drives the z draws, [S, n, b, Z] in one call (same generator state -> same output, on any
                device).
            latent_scale: z ~ N(0, latent_scale^2 I) (1 = the trained prior; below 1 a PECNet-style truncation).

        Returns:
            (goals float32 [b, S, n, 2] px, origin [b, 2], R [b, 2, 2]: the agents' heading frames).
        """
        cfg = self.cfg
        S = self.num_members
        ex = lambda t: None if t is None else t.unsqueeze(0).expand(S, *t.shape)  # noqa: E731
        c, origin, R = self.encode(ex(h), ex(nbr), ex(nbr_mask))  # [S, b, feat]
        z = draw(torch.randn, (S, n, h.shape[0], cfg.z_dim), generator=generator, device=h.device) * latent_scale
        y = self.decode(z, c, self.dec_c(c).unsqueeze(1))  # [S, n, b, 2]
        g = to_px(y, origin[0], R[0], cfg.length_scale_px)  # [S, n, b, 2]
        return g.permute(2, 0, 1, 3), origin[0], R[0]

    # ------------------------------------------------------------------------------- training
    def train_only(self, *groups: str) -> None:
        """``fit``'s ``set_groups``: group ``"goal_sampler"`` trains everything, any other freezes all."""
        for p in self.parameters():
            p.requires_grad_("goal_sampler" in groups)
