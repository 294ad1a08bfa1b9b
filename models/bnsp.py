"""BNSP-SFM as a Pyro model/guide pair (paper Sec. 3.3-3.5, eq. bnsde; DESIGN section 4).

Generative story, per window ``w``, agent ``i`` and future step ``t = 1..F``, starting from the last
observed position and velocity (semi-implicit Euler, ``dt`` = 0.4 s, model units px):

    k_env              ~ Normal(0.10, 0.016) m^2/s^2           global, shared by all agents and steps
    k_goal_t[w, i]     ~ Normal(m_g, s_g)                      eq. f_att (k_goal = 1/tau); (m_g, s_g) learned, from
                                                                the paper's Normal(1.1216, 0.1255) (learn_population)
    k_col_t[w, i, j]   ~ LogNormal(m_c, s_c)                   eq. repulsion, j in Omega_i(t), masked by the
                                                                neighbourhood; learned, from mean 1, sd 0.5 m/s^2
                                                                (the paper's Normal: k_col_family)
    F   = k_goal ((p_T - p)/((T - t) dt) - v)
        + s_w sum_j k_col exp(-|r_ij|/r_col) r_ij/|r_ij|       s_w = px per metre of the window's scene,
                                                                r_col = r_col_m s_w (physics in metres)
        + s_w^2 k_env (p - c)/|p - c|^2                        eq. f_env, c = centroid of the obstacle points
                                                                within 1.1 m all around (physics.env_reduce)
    v  <- v + F dt ;  p_bar <- p + v dt
    z_residual_t       ~ Normal(0, s^2 I_16)                   only with ``residual=True``; s = 1 when
    p  <- p_bar + D6(z, E4(p^{t:t-M}, p_bar))                  training, sigma_latent = 1.3 when forecasting
    pos_t              ~ Normal(p, sigma_obs_t)                observed where the future is given; in training
                                                                with RolloutBatch.forced (phase1_likelihood
                                                                "one_step"), p then restarts from the observed pos_t

Sites (names from :mod:`models.sites`; shapes without a leading sample dim):

=================  ==========================  ===========  ======  ==============================
site               distribution                batch shape  event   plates
=================  ==========================  ===========  ======  ==============================
``k_env``          Normal(0.10, 0.016)         ()           ()      none
``k_goal_{t}``     Normal(m_g, s_g)            [W, A, 1]    ()      windows, agents
``k_col_{t}``      LogNormal(m_c, s_c)         [W, A, N]    ()      windows, agents, neighbours
``z_residual_{t}`` Normal(0, s^2)              [W, A, 1]    [16]    windows, agents (residual=True)
``pos_{t}``        Normal(p_t, sigma_obs_t)    [W, A, 1]    [2]     windows, agents
``loc_{t}``        Delta(p_t) (deterministic)  [W, A, 1]    [2]     windows, agents
=================  ==========================  ===========  ======  ==============================

The guide is amortised and conditions only on what is known at prediction time (the current rolled-out
state and the goal, never the future): ``q(k_goal_t) = Normal(c GN(p, v, p_T))`` (both moments times the
batch's forecast-time gain c, 1 as trained), ``q(k_col_t[j]) = LogNormal(CN(state_i, state_j))``, ``q(k_env) = Normal(mu_env, sigma_env)``. The residual
latents have their own amortised guide in :mod:`models.residual` (phase 2, where the residual is
observed); when forecasting, the guide draws them from the model's inflated prior and applies the same
residual, so guide and model roll out identical states. ``sigma_obs_t`` (one per future step) is fixed at 1 px as in the paper or learned by maximum likelihood:
the paper fixes the likelihood scale at 1, which in pixels makes the KL terms vanish against the
data term (``learn_sigma_obs``, off by default: see ``BNSPConfig.sigma_obs_init``).

The rollout starts from the last observed position and velocity ``v = (p^{H-1} - p^{H-1-n}) / (n dt)``, the mean
velocity of the last n observed steps, n = the batch's ``velocity_steps``: 1 as trained (the last step), another
value only at forecast time (:mod:`inference.policy`). The networks' warm-up and the CVAE's recent positions see the
observed history unchanged.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import pyro
import pyro.distributions as dist
import torch
from torch import nn

from bnsp_pyro import physics
from bnsp_pyro.data.batch import DT, F_FUT, H_OBS, SceneWindows
from bnsp_pyro.nets import (K_COL_PRIOR_MEAN, K_COL_PRIOR_SD, K_ENV_PRIOR_MEAN, K_ENV_PRIOR_SD, K_GOAL_PRIOR_MEAN, K_GOAL_PRIOR_SD,
                            CollisionNetwork, CollisionNetConfig, CVAEConfig, GoalNetConfig, GoalNetwork, ResidualCVAE,
                            RowPacking, k_col_distribution, k_col_law)
from bnsp_pyro.obstacles import ObstacleGrid, environment_direction_at
from models import sites as S


@dataclass(frozen=True)
class PriorConfig:
    """Priors of the explainable coefficients (reference code values; DESIGN section 4)."""

    # m^2/s^2 for the default obstacle rule, "disc" (force = k_env / distance in metres): the reference's N(65, 10)
    # px^2/s^2 at SDD's median 25.2 px/m (bnsp_pyro.physics). The box rules ("mean", "sum") take px^2/s^2: set
    # them to 65 and 10 there (every run saved with those rules stores its prior).
    k_env_mean: float = K_ENV_PRIOR_MEAN
    k_env_sd: float = K_ENV_PRIOR_SD
    k_goal_mean: float = K_GOAL_PRIOR_MEAN   # 1/s, k_goal = 1/tau
    k_goal_sd: float = K_GOAL_PRIOR_SD
    k_col_mean: float = K_COL_PRIOR_MEAN     # m/s^2 at contact (force = k_col exp(-d / r_col), metre physics)
    k_col_sd: float = K_COL_PRIOR_SD
    # The law of k_col with that mean and sd (prior and guide): "lognormal", a repulsion (ours, a departure: a free
    # sign let phase 1 learn an attraction that ran away, docs/departures.md), or "normal" (the paper).
    k_col_family: str = "lognormal"


@dataclass(frozen=True)
class BNSPConfig:
    """Everything that defines a BNSP-SFM model (network sizes default to the paper)."""

    physics: physics.PhysicsConfig = field(default_factory=physics.PhysicsConfig)
    priors: PriorConfig = field(default_factory=PriorConfig)
    goal_net: GoalNetConfig = field(default_factory=GoalNetConfig)
    # The collision guide starts at its prior (a repulsion to learn from; the px physics started it at 0).
    col_net: CollisionNetConfig = field(default_factory=CollisionNetConfig)
    cvae: CVAEConfig = field(default_factory=CVAEConfig)
    future_steps: int = F_FUT
    history_steps: int = H_OBS
    residual_history: int = 7      # M, paper Table 1 (E4 sees M + 1 = 8 positions + p_bar)
    sigma_latent: float = 1.3      # paper Table 1, z ~ N(0, sigma_latent^2 I) when forecasting
    # Observation scale of pos_t, px. The paper's L_Bayes uses -1/2 |p_bar - p|^2 in pixels, i.e. a fixed
    # sigma of 1 px, under which the data dominate the per-pair, per-step coefficient priors. Learning
    # it (learn_sigma_obs=True, one scale per future step) finds the real misfit (~10 px on ETH/UCY),
    # at which the (then pixel) N(50, 10) prior on every pair and step outweighs the data and pulls k_col back to
    # the prior even where repulsion makes forecasts worse; so the default follows the paper.
    sigma_obs_init: float = 1.0
    learn_sigma_obs: bool = False
    # Initial q(k_env) scale, in k_env's unit; None = half the prior's sd (5 px^2/s^2 under the box rule's N(65, 10),
    # 0.008 m^2/s^2 under the disc's N(0.10, 0.016)). Runs saved before None existed store 5.0 (their box's half).
    sigma_env_init: float | None = None
    # Which forces the rollout has (both True = the paper's model). ``use_collision=False`` drops the
    # Collision Network and the ``k_col_t`` sites, ``use_environment=False`` the obstacle term (``k_env``
    # stays a site, unused): the reference code's goal-network-only configuration, and ablations.
    use_collision: bool = True
    use_environment: bool = True
    # Soft non-overlap factor (ours, a departure; off = the paper): in training, every step adds
    # -overlap_weight / 2 * gap^2 per rolled-out agent and other agent of its window, gap = how far (px) they are
    # inside 2 * overlap_radius_m of each other beyond what the true positions were (pairs the data show that close
    # cost nothing). In px^-2, like the 1 px observation scale: 1 weighs a px of overlap as a px of misfit.
    overlap_weight: float = 0.0
    overlap_radius_m: float = 0.2
    # Learned population laws (ours, a departure; off = the paper's fixed priors): the prior of every k_goal_t is
    # Normal(m_g, s_g) and that of every log k_col_t Normal(m_c, s_c) (the k_col law's underlying Normal), with
    # (m, log s) learned with the rest by maximising the ELBO (type-II maximum likelihood: empirical Bayes). They
    # start at ``priors`` and move in its units (m = prior mean + prior sd * a, s = prior sd * e^b). A per-step
    # coefficient is seen by one step's data, about as much evidence as the fixed prior carries, so under a fixed
    # prior the posterior of a population off it stays near it (docs/departures.md, eighth session).
    learn_population: bool = True


@dataclass
class RolloutBatch:
    """What the model and guide consume (model units px, ``dt`` = 0.4 s).

    Attributes:
        hist: float32 [W, A, H, 2] observed positions, gaps filled from the nearest annotated frame.
        valid: bool [W, A] agents rolled out (False = padding).
        goal: float32 [..., W, A, 2] destinations (a leading sample dim when forecasting K goals).
        goal_steps: float32 [W, A] steps from the last observed frame to the goal's time (F when scored).
        scene_idx: int64 [W] scene of each window (row of ``grid``).
        grid: obstacle lookup of the batch's scenes.
        future: float32 [W, A, F, 2] true future or None (forecasting).
        future_mask: bool [W, A, F] where the future is annotated.
        num_windows: total windows in the dataset (subsampling scale N/B for the global ``k_env``).
        neighbour_future: float32 [W, A, F, 2] or None. Only for the paper's ground-truth-neighbours
            setting (an ORACLE: it reads the future): each agent then sees the others at their *true*
            positions where annotated (its own position stays predicted).
        neighbour_future_mask: bool [W, A, F] where ``neighbour_future`` is annotated.
        goal_gain: c, forecast-time gain on every ``k_goal`` draw: the guide's ``q(k_goal_t)`` becomes
            ``Normal(c mu, c sigma)`` (1 = as trained; :mod:`inference.policy` chooses it).
        velocity_steps: n, the rollout starts at the mean velocity of the last n observed steps (1 = as trained).
        forced: float32 [W, A, F, 2] or None. Training only (the one-step likelihood, ``rollout_batch(one_step=True)``):
            after step ``t`` is predicted and scored, every agent annotated at ``t`` restarts from its observed
            position, with the velocity that reaches it (``(p_t - p_{t-1}) / dt``), so each step is predicted from
            the observed state before it. Model and guide both read it; step ``t``'s coefficients see states up to
            ``t - 1`` only, never the position they are scored against.
        forced_mask: bool [W, A, F] where ``forced`` is annotated.
    """

    hist: torch.Tensor
    valid: torch.Tensor
    goal: torch.Tensor
    goal_steps: torch.Tensor
    scene_idx: torch.Tensor
    grid: ObstacleGrid
    future: torch.Tensor | None = None
    future_mask: torch.Tensor | None = None
    num_windows: int | None = None
    neighbour_future: torch.Tensor | None = None
    neighbour_future_mask: torch.Tensor | None = None
    goal_gain: float = 1.0
    velocity_steps: int = 1
    forced: torch.Tensor | None = None
    forced_mask: torch.Tensor | None = None

    @property
    def sample_shape(self) -> torch.Size:
        return self.goal.shape[:-3]

    def with_goal(self, goal: torch.Tensor, goal_steps: torch.Tensor | None = None) -> "RolloutBatch":
        return dataclasses.replace(self, goal=goal, goal_steps=self.goal_steps if goal_steps is None else goal_steps)

    def without_future(self) -> "RolloutBatch":
        """The batch without the observed future (``neighbour_future``, an explicit oracle input, is kept)."""
        return dataclasses.replace(self, future=None, future_mask=None)

    def others_at(self, t: int, p: torch.Tensor, v: torch.Tensor, dt: float):
        """``(positions, velocities)`` at which agents see each other before future step ``t`` (1..F):
        ``None`` (their rolled-out states) unless ``neighbour_future`` is set."""
        if self.neighbour_future is None or t == 1:  # at t = 1 everyone is at the last observed state
            return None
        nf, nm = self.neighbour_future, self.neighbour_future_mask
        cur, cm = nf[..., t - 2, :], nm[..., t - 2]
        prev = nf[..., t - 3, :] if t >= 3 else self.hist[..., -1, :]
        pm = nm[..., t - 3] if t >= 3 else torch.ones_like(cm)
        o_p = torch.where(cm[..., None], cur, p)
        o_v = torch.where((cm & pm)[..., None], (cur - prev) / dt, v)
        return o_p, o_v


def fill_history(pos: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Fill unannotated frames with the nearest earlier annotated one (or the first annotated).

    Args:
        pos: [W, A, T, 2]; mask: bool [W, A, T].
    Returns:
        [W, A, T, 2] with every frame of an agent that is annotated at least once filled.
    """
    T = pos.shape[-2]
    t = torch.arange(T, device=pos.device).expand(mask.shape)
    last = torch.where(mask, t, torch.full_like(t, -1)).cummax(-1).values  # last annotated index <= t
    first = torch.where(mask, t, torch.full_like(t, T)).min(-1, keepdim=True).values.clamp(max=T - 1)
    src = torch.where(last >= 0, last, first.expand_as(last))
    return torch.gather(pos, -2, src[..., None].expand(pos.shape))


def true_goals(win: SceneWindows, F: int = F_FUT, H: int = H_OBS):
    """Training destinations: the true endpoint for agents present at the end; for agents that leave
    earlier, their last annotated position extrapolated at its last velocity to the window's end.

    Returns:
        (goal float32 [W, A, 2] px, goal_steps float32 [W, A] = F).
    """
    pos = fill_history(win.pos, win.mask)  # [W, A, T, 2]
    T = pos.shape[-2]
    t = torch.arange(T, device=pos.device).expand(win.mask.shape)
    last = torch.where(win.mask, t, torch.zeros_like(t)).max(-1).values  # [W, A]
    p_last = torch.gather(pos, -2, last[..., None, None].expand(*last.shape, 1, 2))[..., 0, :]
    prev = (last - 1).clamp(min=0)
    p_prev = torch.gather(pos, -2, prev[..., None, None].expand(*prev.shape, 1, 2))[..., 0, :]
    v_last = torch.where((last > 0)[..., None], (p_last - p_prev) / DT, torch.zeros_like(p_last))
    goal = p_last + v_last * ((T - 1 - last) * DT)[..., None]
    steps = torch.full(last.shape, float(F), device=pos.device)
    return goal, steps


def rollout_batch(win: SceneWindows, grid: ObstacleGrid, goal=None, observe_future: bool = True,
                  num_windows: int | None = None, ground_truth_neighbours: bool = False, goal_gain: float = 1.0,
                  velocity_steps: int = 1, one_step: bool = False) -> RolloutBatch:
    """Build a :class:`RolloutBatch` from windows (true goals unless ``goal`` [..., W, A, 2] is given).

    ``ground_truth_neighbours=True`` is the paper's ORACLE setting: agents see each other at their true
    future positions (see :attr:`RolloutBatch.neighbour_future`). ``one_step=True`` (training only, needs
    ``observe_future``) restarts every step from the observed states (:attr:`RolloutBatch.forced`)."""
    H = H_OBS
    filled = fill_history(win.pos[:, :, :H], win.mask[:, :, :H])
    goal_steps = torch.full(win.rolled.shape, float(win.pos.shape[2] - H), device=win.device)
    if goal is None:
        goal, goal_steps = true_goals(win)
    fut = win.pos[:, :, H:] if observe_future else None
    # The likelihood covers agents whose current state is known: annotated at the last two observed frames.
    # An agent first seen at the last one starts with a made-up velocity (0, from the filled history); it
    # is rolled out as everyone's neighbour, but its future is no evidence about the coefficients (on the
    # recovery crowd those ~5% of agents alone pulled the learned k_goal from 0.9 to 1.1).
    known = win.mask[:, :, H - 2] & win.mask[:, :, H - 1] & win.rolled
    fmask = (win.mask[:, :, H:] & known[..., None]) if observe_future else None
    if one_step and not observe_future:
        raise ValueError("rollout_batch: one_step restarts from the observed future, so it needs observe_future=True")
    forced = win.pos[:, :, H:] if one_step else None
    forced_mask = (win.mask[:, :, H:] & win.rolled[..., None]) if one_step else None
    nf = nfm = None
    if ground_truth_neighbours:
        nf, nfm = win.pos[:, :, H:], win.mask[:, :, H:]
    return RolloutBatch(hist=filled, valid=win.rolled, goal=goal, goal_steps=goal_steps, scene_idx=win.scene_idx,
                        grid=grid, future=fut, future_mask=fmask, num_windows=num_windows or len(win),
                        neighbour_future=nf, neighbour_future_mask=nfm, goal_gain=float(goal_gain),
                        velocity_steps=check_velocity_steps(int(velocity_steps)), forced=forced,
                        forced_mask=forced_mask)


def check_velocity_steps(n: int, history: int = H_OBS) -> int:
    """``n`` if the initial velocity can average the last n steps of ``history`` observed positions, else ValueError."""
    if not 1 <= n <= history - 1:
        raise ValueError(f"velocity_steps must be between 1 and {history - 1} ({history} observed positions), got {n}")
    return n


class BNSP(nn.Module):
    """Holds the networks and learned distribution parameters; ``model`` and ``guide`` are siblings.

    Parameter groups (Algorithm 1): ``goal`` (Goal Network), ``collision_env`` (Collision Network,
    ``mu_env``, ``sigma_env``, ``sigma_obs``), ``cvae`` (E3, E4, E5, D6 and the residual scale).
    """

    def __init__(self, cfg: BNSPConfig = BNSPConfig()):
        super().__init__()
        self.cfg = cfg
        self.goal_net = GoalNetwork(cfg.goal_net)
        self.col_net = CollisionNetwork(cfg.col_net, family=cfg.priors.k_col_family)
        self.cvae = ResidualCVAE(cfg.cvae)
        pr = cfg.priors
        # q(k_env) = Normal(mu_env, sigma_env), parameterised in prior units so that Adam's step size
        # means the same for it as for the networks' outputs: mu_env = mean + sd * env_loc.
        self.env_loc = nn.Parameter(torch.tensor(0.0))
        init = 0.5 * cfg.priors.k_env_sd if cfg.sigma_env_init is None else cfg.sigma_env_init
        self.log_sigma_env = nn.Parameter(torch.tensor(math.log(init)))
        self.log_sigma_obs = nn.Parameter(torch.full((cfg.future_steps,), math.log(cfg.sigma_obs_init)))
        self.log_sigma_residual = nn.Parameter(torch.tensor(0.0))  # px, scale of the CVAE likelihood
        if cfg.learn_population:  # (a, b) of each population law, see BNSPConfig.learn_population
            self.goal_population = nn.Parameter(torch.zeros(2))
            self.col_population = nn.Parameter(torch.zeros(2))

    # ----------------------------------------------------------------------------- groups
    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        pop = self.cfg.learn_population
        return {
            "goal": list(self.goal_net.parameters()) + ([self.goal_population] if pop else []),
            "collision_env": list(self.col_net.parameters()) + [self.env_loc, self.log_sigma_env]
            + ([self.log_sigma_obs] if self.cfg.learn_sigma_obs else []) + ([self.col_population] if pop else []),
            "cvae": list(self.cvae.parameters()) + [self.log_sigma_residual],
            "fixed": [] if self.cfg.learn_sigma_obs else [self.log_sigma_obs],  # never trained
        }

    def train_only(self, *groups: str) -> None:
        """Freeze every parameter except those of ``groups`` (``requires_grad``)."""
        for name, params in self.parameter_groups().items():
            for p in params:
                p.requires_grad_(name in groups)

    @property
    def mu_env(self) -> torch.Tensor:
        pr = self.cfg.priors
        return pr.k_env_mean + pr.k_env_sd * self.env_loc

    @property
    def sigma_env(self) -> torch.Tensor:
        return self.log_sigma_env.exp()

    def goal_law(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, sd) of the prior of every ``k_goal_t``, 1/s: the configured prior, or its learned population law."""
        pr, dev = self.cfg.priors, self.env_loc.device
        if not self.cfg.learn_population:
            return torch.tensor(pr.k_goal_mean, device=dev), torch.tensor(pr.k_goal_sd, device=dev)
        a, b = self.goal_population
        return pr.k_goal_mean + pr.k_goal_sd * a, pr.k_goal_sd * b.exp()

    def col_law(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(loc, scale) of the prior of every ``k_col_t`` (:func:`bnsp_pyro.nets.k_col_law`'s parameters: log-space
        under the lognormal family): the configured prior, or its learned population law."""
        pr, dev = self.cfg.priors, self.env_loc.device
        loc0, scale0 = k_col_law(pr.k_col_mean, pr.k_col_sd, pr.k_col_family)
        if not self.cfg.learn_population:
            return torch.tensor(loc0, device=dev), torch.tensor(scale0, device=dev)
        a, b = self.col_population
        return loc0 + scale0 * a, scale0 * b.exp()

    # ----------------------------------------------------------------------------- model / guide
    def model(self, batch: RolloutBatch, residual: bool = False, latent_scale: float = 1.0, record: dict | None = None):
        """The generative story above; observes ``pos_t`` where ``batch.future`` is given.

        Args:
            record: if a dict, each step appends its coefficients and force vectors to lists under
                ``k_goal`` [..., W, A], ``k_col`` [..., W, A, N], ``k_env`` [...], ``F_goal``/``F_col``/``F_env``
                [..., W, A, 2] (px/s^2), ``neighbour_idx``/``neighbour_mask`` [..., W, A, N] (diagnostics), ``col_decay``
                [..., W, A, N] ``exp(-|r_ij| / r_col)`` of each slot (0 where masked; ``|r_ij|`` anticipated).

        Returns:
            float32 [..., W, A, F, 2] the rolled-out positions (model units).
        """
        pyro.module("bnsp", self)
        return self._rollout(batch, role="model", residual=residual, latent_scale=latent_scale, record=record)

    def guide(self, batch: RolloutBatch, residual: bool = False, latent_scale: float = 1.0, record: dict | None = None):
        """Amortised guide of ``k_env``, ``k_goal_t``, ``k_col_t`` (never reads ``batch.future``).

        It rolls out the same states as the model (the model replays its draws), so ``record`` may be
        taken here too (forecasting without replaying the model: see :func:`sample_posterior_predictive`).
        """
        pyro.module("bnsp", self)
        return self._rollout(batch.without_future(), role="guide", residual=residual, latent_scale=latent_scale,
                             record=record)

    def _rollout(self, batch: RolloutBatch, role: str, residual: bool, latent_scale: float,
                 record: dict | None = None):
        if role != "guide":  # the model's rollout runs no LSTM
            return self._rollout_steps(batch, role, residual, latent_scale, record)
        # The guide's LSTM weights are fused once per rollout, not once per step (same numbers).
        with self.goal_net.fused_lstm(), self.col_net.fused_lstm():
            return self._rollout_steps(batch, role, residual, latent_scale, record)

    def _rollout_steps(self, batch: RolloutBatch, role: str, residual: bool, latent_scale: float,
                       record: dict | None = None):
        cfg, pc, pr = self.cfg, self.cfg.physics, self.cfg.priors
        is_guide = role == "guide"
        shape = batch.sample_shape
        W, A = batch.valid.shape
        dev = batch.hist.device
        hist = batch.hist.expand(*shape, *batch.hist.shape)  # [..., W, A, H, 2]
        valid = batch.valid.expand(*shape, W, A)
        goal = batch.goal
        p = hist[..., -1, :]
        n = check_velocity_steps(batch.velocity_steps, hist.shape[-2])
        v = (hist[..., -1, :] - hist[..., -1 - n, :]) / (n * pc.dt)
        recent = hist[..., -(cfg.residual_history + 1):, :]  # [..., W, A, M+1, 2] for E4

        if is_guide:
            gain = batch.goal_gain  # 1 except at forecast time; x * 1.0 == x
            # The per-agent networks run on the real agents only (packed rows; same numbers).
            rows = RowPacking(batch.valid)
            pk_goal = rows.pack(goal.expand(*shape, W, A, 2))
            hg = self.goal_net.init_hidden((*shape, rows.rows), dev)
            # The Collision Network's warm-up sees only the observed velocities, the same in every sample:
            # it runs once, without the sample dims (the Goal Network's sees each sample's goal).
            hc = self.col_net.init_hidden((rows.rows,), dev)
            # Warm the LSTMs up on the observed history (true states up to t_h - 1).
            for k in range(1, hist.shape[-2] - 1):
                pk, vk = rows.pack(hist[..., k, :]), rows.pack((hist[..., k, :] - hist[..., k - 1, :]) / pc.dt)
                hg = self.goal_net.advance(pk, vk, pk_goal, hg)
                if cfg.use_collision:
                    vk0 = rows.pack((batch.hist[..., k, :] - batch.hist[..., k - 1, :]) / pc.dt)  # [rows, 2]
                    hc = self.col_net.advance(vk0, hc)
            hc = tuple(x.expand(*shape, *x.shape) for x in hc)
            k_env = pyro.sample(S.K_ENV, dist.Normal(self.mu_env, self.sigma_env))
        else:
            k_env = pyro.sample(S.K_ENV, dist.Normal(torch.tensor(pr.k_env_mean, device=dev),
                                                     torch.tensor(pr.k_env_sd, device=dev)))

        N = physics.num_neighbour_slots(A, pc)
        ppm = batch.grid.scale(batch.scene_idx)  # [W] px per metre: the collision physics is in metres
        ppm_pairs, r_col = ppm[:, None, None], physics.radius_px(pc.r_col_m, ppm)[:, None, None, None]
        traj = []
        neighbour_plate = pyro.plate(S.NEIGHBOURS_PLATE, N, dim=S.NEIGHBOURS_DIM)
        with pyro.plate(S.WINDOWS_PLATE, batch.num_windows or W, subsample=torch.arange(W, device=dev),
                        dim=S.WINDOWS_DIM), pyro.plate(S.AGENTS_PLATE, A, dim=S.AGENTS_DIM):
            agent_mask = valid[..., None]  # [..., W, A, 1]
            for t in range(1, cfg.future_steps + 1):
                steps_left = (batch.goal_steps - (t - 1)).clamp(min=1.0)
                gdir = physics.goal_direction(p, v, goal, steps_left, pc.dt)
                if is_guide:
                    p_rows, v_rows = rows.pack(p), rows.pack(v)
                    mg, sg, hg = self.goal_net(p_rows, v_rows, pk_goal, hg)  # [..., rows]
                    mg, sg = gain * mg, gain * sg
                    d_goal = dist.Normal(rows.unpack(mg[..., None], pr.k_goal_mean),
                                         rows.unpack(sg[..., None], pr.k_goal_sd))  # [..., W, A, 1]
                else:
                    d_goal = dist.Normal(*self.goal_law()).expand(agent_mask.shape)
                k_goal = pyro.sample(S.step_site(S.K_GOAL, t), d_goal.mask(agent_mask))
                f_goal = k_goal * gdir
                if cfg.use_collision:
                    others = batch.others_at(t, p, v, pc.dt)  # None unless the ground-truth-neighbours oracle
                    o_p, o_v = (None, None) if others is None else others
                    idx, nmask = physics.neighbours(p, v, valid, pc, others=o_p, px_per_m=ppm_pairs,
                                                    others_vel=o_v)  # [..., W, A, N]
                    cdir = physics.collision_directions(p, idx, nmask, r_col, others=o_p, vel=v, others_vel=o_v,
                                                        anticipation=pc.anticipation_s)  # [..., W, A, N, 2]
                    if is_guide:
                        hc = self.col_net.advance(v_rows, hc)
                        f_i = rows.unpack(self.col_net.state_out(hc[0]))  # [..., W, A, 16], 0 on padding
                        mc, sc = self.col_net.pairs(p, v, idx, nmask, f_i, others=others)
                        d_col = self.col_net.law(mc, sc)
                    else:
                        d_col = k_col_distribution(*self.col_law(), pr.k_col_family).expand(nmask.shape)
                    with neighbour_plate:
                        # the slots' agents ride along (inference.counterfactual keys its draws by pair)
                        k_col = pyro.sample(S.step_site(S.K_COL, t), d_col.mask(nmask & agent_mask),
                                            infer={"neighbour_idx": idx})
                    f_col = ppm_pairs * (k_col[..., None] * cdir * nmask[..., None]).sum(-2)  # k_col in m/s^2
                else:
                    idx = torch.zeros((*valid.shape, 0), dtype=torch.long, device=dev)
                    nmask = torch.zeros(idx.shape, dtype=torch.bool, device=dev)
                    k_col, f_col = torch.zeros(idx.shape, device=dev), torch.zeros_like(p)
                if cfg.use_environment:
                    f_env = _k_env_b(k_env) * environment_direction_at(batch.grid, batch.scene_idx, p, v, pc,
                                                                   valid)  # 0 on padding
                else:
                    f_env = torch.zeros_like(p)
                force = physics.clamp_force(f_goal + f_col + f_env, pc.max_force)
                if record is not None:
                    for key, val in (("k_goal", k_goal[..., 0]), ("k_col", k_col), ("k_env", k_env),
                                     ("F_goal", f_goal), ("F_col", f_col), ("F_env", f_env),
                                     ("neighbour_idx", idx), ("neighbour_mask", nmask & agent_mask),
                                     ("col_decay", cdir.norm(dim=-1) if cfg.use_collision else k_col)):
                        record.setdefault(key, []).append(val)
                p_prev = p
                p, v, p_bar = physics.step(p, v, force, pc.dt)
                if residual:
                    # Epistemic residual (paper Fig. cvae): z from the (inflated) prior, decoded with E4.
                    # The guide draws z the same way and applies the same residual, so that its networks
                    # see the very states (and neighbour slots) the model rolls out; the model replays z.
                    zshape = (*agent_mask.shape, cfg.cvae.z_dim)  # [..., W, A, 1, z]
                    z = pyro.sample(S.step_site(S.Z_RESIDUAL, t),
                                    dist.Normal(torch.zeros(zshape, device=dev), float(latent_scale))
                                    .to_event(1).mask(agent_mask))
                    p = p_bar + self.cvae.decode_masked(z.squeeze(-2), recent, p_bar, valid)
                p = torch.where(valid[..., None], p, torch.zeros_like(p))
                traj.append(p)
                if not is_guide:
                    pyro.deterministic(S.step_site(S.LOC, t), p.unsqueeze(-2), event_dim=1)
                    sigma = self.log_sigma_obs[t - 1].exp()
                    obs = obs_mask = None
                    if batch.future is not None:
                        obs = batch.future[..., t - 1, :].unsqueeze(-2)
                        obs_mask = (batch.future_mask[..., t - 1] & valid)[..., None]
                    d = dist.Normal(p.unsqueeze(-2), sigma).to_event(1)
                    pyro.sample(S.step_site(S.POS, t), d.mask(obs_mask if obs_mask is not None else agent_mask),
                                obs=obs)
                    if cfg.overlap_weight > 0 and batch.future is not None:
                        gap = overlap_gaps(p, valid, batch.future[..., t - 1, :], batch.future_mask[..., t - 1],
                                           physics.radius_px(2 * cfg.overlap_radius_m, ppm)[:, None, None])
                        pyro.factor(S.step_site(S.OVERLAP, t),
                                    (-0.5 * cfg.overlap_weight * gap.square().sum(-1)).unsqueeze(-1))
                if batch.forced is not None:  # one-step likelihood: restart from the observed state
                    fm = (batch.forced_mask[..., t - 1] & valid)[..., None]
                    seen = batch.forced[..., t - 1, :]
                    v = torch.where(fm, (seen - p_prev) / pc.dt, v)
                    p = torch.where(fm, seen, p)
                recent = torch.cat([recent[..., 1:, :], p[..., None, :]], -2)
        return torch.stack(traj, -2)  # [..., W, A, F, 2]


def overlap_gaps(p: torch.Tensor, valid: torch.Tensor, true: torch.Tensor, true_mask: torch.Tensor,
                 disc: torch.Tensor) -> torch.Tensor:
    """How far each pair of a window's rolled-out agents is inside ``disc`` beyond their true distance, px.

    Args:
        p: [..., W, A, 2] rolled-out positions. valid: [..., W, A]. true: [W, A, 2] true positions at that step,
        annotated where ``true_mask`` [W, A]. disc: px, broadcastable to [W, A, A] (twice the disc radius).

    Returns:
        [..., W, A, A] ``relu(min(disc, |true_i - true_j|) - |p_i - p_j|)`` (the true distance only where both are
        annotated), 0 on the diagonal and for padding.
    """
    d = (p.unsqueeze(-2) - p.unsqueeze(-3)).square().sum(-1).clamp_min(1e-12).sqrt()  # [..., W, A, A]
    with torch.no_grad():
        both = true_mask.unsqueeze(-1) & true_mask.unsqueeze(-2)
        d_true = (true.unsqueeze(-2) - true.unsqueeze(-3)).norm(dim=-1)
        limit = torch.where(both, torch.minimum(d_true, disc.expand_as(d_true)), disc.expand_as(d_true))
        pair = valid.unsqueeze(-1) & valid.unsqueeze(-2) & ~torch.eye(p.shape[-2], dtype=torch.bool, device=p.device)
    return torch.where(pair, torch.relu(limit - d), torch.zeros_like(d))


@torch.no_grad()
def sample_posterior_predictive(bnsp: BNSP, batch: RolloutBatch, residual: bool = True,
                                latent_scale: float | None = None, return_trace: bool = False,
                                record: dict | None = None, condition: dict | None = None,
                                replay_model: bool = True):
    """Joint posterior-predictive draws, vectorised over the leading sample dim of ``batch.goal``.

    One draw per goal: ``k ~ q`` (the guide, run on the draw's own rolled-out states), ``z`` from the
    model's inflated prior, then the model's rollout replayed on those values. This is what
    ``pyro.infer.Predictive(model, guide, parallel=True)`` does, with the sample dim carried
    explicitly so that each draw can have its own goal (DESIGN section 6, standard sampling).

    Args:
        batch: with ``goal`` [K, W, A, 2] (K draws) and no future.
        latent_scale: z prior scale (default ``cfg.sigma_latent`` = 1.3).
        record: forwarded to :meth:`BNSP.model` (per-step coefficients and forces).
        condition: fixed guide values, e.g. ``{"k_env": [K, 1, 1, 1]}`` shared across chunks of windows.
        replay_model: replay the model on the guide's draws (Predictive's semantics). The guide rolls out
            the identical states (tested), so ``False`` returns the guide's rollout at half the cost;
            ``return_trace`` then returns the guide trace.

    Returns:
        float32 [K, W, A, F, 2] positions (model units), and the model trace if ``return_trace``.
    """
    from pyro import poutine

    scale = bnsp.cfg.sigma_latent if latent_scale is None else latent_scale
    batch = batch.without_future()
    guide = poutine.condition(bnsp.guide, data=condition) if condition else bnsp.guide
    if not replay_model:
        guide_tr = poutine.trace(guide).get_trace(batch, residual=residual, latent_scale=scale, record=record)
        traj = guide_tr.nodes["_RETURN"]["value"]
        return (traj, guide_tr) if return_trace else traj
    guide_tr = poutine.trace(guide).get_trace(batch, residual=residual, latent_scale=scale)
    model = poutine.condition(bnsp.model, data=condition) if condition else bnsp.model
    model_tr = poutine.trace(poutine.replay(model, trace=guide_tr)).get_trace(
        batch, residual=residual, latent_scale=scale, record=record)
    traj = model_tr.nodes["_RETURN"]["value"]
    return (traj, model_tr) if return_trace else traj


def _k_env_b(k_env: torch.Tensor) -> torch.Tensor:
    """Broadcast k_env ([] or [S, 1, 1, 1] under a particle plate) against [..., W, A, 2]."""
    return k_env if k_env.dim() == 0 else k_env.reshape(*k_env.shape[:-3], 1, 1, 1)
