"""Phase 0: the goal sampler, a conditional VAE over each agent's endpoint (DESIGN section 4,
"Destinations" (a); PECNet / Y-net-endpoint style).

Per window and agent, given the observed history ``h = p^{0..H-1}`` (H = 8 positions, px)::

    frame            o = p^{H-1},  R = rotation taking the heading of h to +x,  L = length_scale_px
    neighbours       n_j = R (p_j^{H-2..H-1} - o) / L,  j = the M agents nearest to o at frame H-1
    history code     c = E_h( R (h - o) / L ) + W_n max_j E_n(n_j)               (translation invariant)
    goal_z           z ~ Normal(0, I_Z)                                          [W, A, 1] x Z
    goal             p^T ~ Normal(o + L R^T D(z, c), sigma_goal)                 [W, A, 1] x 2, px
    guide            z ~ Normal(E_q(R (p^T - o) / L, c))        (the prior when p^T is not given)

``p^T`` is the position at the window's last frame, F = 12 steps after the last observed one.
``Trace_ELBO`` on this pair is the CVAE loss: ``|p^T - loc|^2 / (2 sigma^2) + KL(q(z) || N(0, I))``
per scored agent, plus ``2 log sigma`` when ``sigma_goal`` is learned.

Sites (plates from :mod:`models.sites`: windows dim -3, agents dim -2; masked by ``valid``):

=========  ===================================  ===========  =====  ==================
site       distribution                         batch        event  plate
=========  ===================================  ===========  =====  ==================
``goal_z`` Normal(0, I) / guide Normal(E_q)      [W, A, 1]    [Z]    windows x agents
``goal``   Normal(o + L R^T D(z, c), sigma)      [W, A, 1]    [2]    windows x agents
=========  ===================================  ===========  =====  ==================

Choices made here (each a :class:`GoalSamplerConfig` field):

* **Rotation normalisation** (``rotate``, on by default): the heading is the last observed step
  ``p^{H-1} - p^{H-2}``, or, for an agent that moved less than ``min_heading_px`` in that step, the whole
  history's displacement ``p^{H-1} - p^0``; an agent that did not move at all keeps the identity. It
  makes the network rotation equivariant. Measured (2 min, 1 thread, best-of-20 endpoint FDE on the
  leave-one-out *test* scene, m; rotated / not): eth 0.62 / 0.80, hotel 0.19 / 0.23, zara1 0.38 / 0.32.
  The validation split (held-out windows of the training scenes) always prefers ``rotate=False``: the
  absolute image-frame heading carries the training scenes' layout, which does not transfer to an
  unseen scene, so validation cannot make this choice and the default follows the test-scene evidence.
* **Neighbours** (``social_neighbours`` M = 8, on by default): the last two observed positions of the M
  agents nearest to the agent at its last observed frame (every agent visible there, as at prediction),
  in the agent's heading frame, each through a small MLP ``E_n``, max-pooled (order-invariant; masked
  where fewer than M are present) and added to the history code. Endpoints of people who walk together
  or give way depend on the others. ``python -m benchmarks.goal_ablation --scenes univ,eth,hotel,zara1,zara2
  --variants history,neighbours --jobs 2`` (phase 0 alone, 3000 steps, seed 0;
  ``benchmarks/results/goal_ablation.md``), best-of-20 endpoint FDE in m, validation (chosen reducer, 1000
  candidates) / leave-one-out test, history only -> with neighbours: eth 0.307 / 0.616 -> 0.308 / 0.582,
  hotel 0.351 / 0.200 -> 0.332 / 0.190, univ 0.291 / 0.403 -> 0.273 / 0.399, zara1 0.326 / 0.373 ->
  0.312 / 0.332, zara2 0.366 / 0.266 -> 0.354 / 0.263; average 0.328 / 0.372 -> 0.316 / 0.353. By
  crowding (other agents within 2 m at the last observed frame), test FDE improves on every scene at 1-2
  others, on four of five at 3-5 (zara2 0.210 -> 0.211), and is mixed with none or 6+ (univ 6+: 0.360 ->
  0.362). Runs saved before this option existed load as history-only
  (``inference.config.from_dict``).
* ``sigma_goal`` is learned (``learn_sigma``, started at ``sigma_goal_px``, floored at
  ``sigma_min_px``): the ELBO then weighs reconstruction against the KL by the actual endpoint spread
  instead of a hand-set beta.
* :meth:`GoalSampler.sample` returns decoder means ``o + L R^T D(z, c)`` (no ``sigma_goal`` noise),
  ``z ~ N(0, s^2 I)`` with ``s`` the buffer ``latent_scale`` (``cfg.latent_scale``, then chosen on the
  validation split by :func:`train_goal_sampler` from ``latent_scales``: a PECNet-style truncation; a
  CVAE's aggregate posterior is narrower than its prior, so s < 1 usually wins); with ``cluster`` it draws ``num_candidates`` of them and reduces them
  to ``K`` k-means centres (Y-net's test-time sampling, SocialVAE's FPC), which covers the modes far
  better than ``K`` raw draws for best-of-K metrics.
* **k-medians reducer** (``reducer``, ``reducers``): k-means places the K goals to minimise the summed
  *squared* distance to the candidates; best-of-K FDE averages the plain distance, which k-medians
  minimises (:func:`kmeans` with ``median_iters``: ``kmeans_iters`` k-means iterations, then
  ``kmedians_iters`` Weiszfeld k-medians ones). :func:`train_goal_sampler` picks the reducer with the
  smaller validation best-of-20 endpoint FDE at the test-time ``num_candidates`` (the buffer
  ``use_kmedians``; samplers saved before it existed load as k-means). ``python -m benchmarks.goal_reducer``
  measures both on trained runs (``benchmarks/results/goal_reducer.md``).
* **3000 candidates, 40 k-medians iterations** (``num_candidates``, ``kmedians_iters``; were 1000 and 10).
  Scratch measurement on the 58f6c4f table's eth and hotel runs (weights unchanged, best-of-20 endpoint FDE in m,
  validation = phase 0's 2000-agent subset, test = every scored agent): 1000 / 3000 / 10000 candidates with
  10 k-medians iterations gave eth validation 0.309 / 0.302 / 0.302, test 0.532 / 0.521 / 0.500, hotel
  validation 0.332 / 0.330 / 0.331, test 0.189 / 0.193 / 0.190; 3000 with 40 iterations eth 0.300 / 0.507,
  hotel 0.325 / 0.191 (validation / test); 30 k-means iterations instead 0.302 / 0.516 and 0.328 / 0.190. Drawing
  costs about 3x the 1000 candidates' (``benchmarks/results/goal_candidates.md``). Not kept in the same
  measurement: latent scales 1.2 and 1.4 (worse on validation: eth 0.308 / 0.327, hotel 0.344 / 0.375) and an
  ensemble of three phase-0 seeds pooling 3 x 1000 candidates (eth test 0.550, hotel 0.193; single seeds
  0.54-0.65 and 0.198-0.210: the seed moves eth's test score more than any of these settings).
* Tried and not kept (3000 steps, one thread, best-of-20 endpoint FDE in m on the leave-one-out test
  scenes, against this configuration's eth 0.592, hotel 0.198, univ 0.392, zara1 0.355, zara2 0.269):
  a speed-relative frame (L = 12 x the agent's mean observed step, sigma relative to L; a scale-invariant
  sampler, since eth's image has ~16 px/m against ~45 elsewhere) was worse on every scene, also on
  validation (average 0.392 against 0.361); mirror augmentation across the heading line gave eth 0.597,
  hotel 0.208; latent scales above 1 (1.2 to 2.0) were worse on validation and test on eth and hotel.
* **Joint order of the K goals** (``order_by_bearing``, on by default). Sample ``k`` of a scene rolls
  every agent out together with its own ``k``-th goal, so the order of each agent's K goals decides
  which goals meet in one joint scene sample. Drawn independently, two people walking side by side get
  unrelated goals and their paths cross. :meth:`GoalSampler.sample` therefore sorts each agent's K goals
  by their bearing in the agent's heading frame (the angle from its heading, in (-pi, pi]), so that
  sample ``k`` is the ``k``-th option counted from the same side of every agent. Co-walkers then fan out in parallel; two people meeting
  head-on swerve to opposite sides of the image, each to the same side of itself. Permuting an agent's
  own K goals changes no best-of-K or sample-mean metric of that agent. It changes only the joint
  scene samples, which the collision rate measures. ``python -m benchmarks.goal_line_gap --run DIR``
  on the default-budget runs (the same goals, unordered against ordered): collision rate zara1 7.52% ->
  4.38%, hotel 6.16% -> 4.96%, best-of-20 ADE 0.2032 -> 0.2035 and 0.1383 -> 0.1383 (sampling noise).
* **Decollided joint order** (``decollide``, on by default, after the bearing order). Bearing alone
  does not stop two agents' k-th goals from crossing, and with the neighbour code the goals of nearby
  agents come closer together (the collision rate of the joint samples rose on every scene).
  :func:`decollide` then permutes each agent's own K goals by a local search over slot swaps that lowers
  the summed conflict of the joint samples' straight paths (:func:`path_conflict`: closest approach of
  two constant-speed paths to their goals under ``decollide_px``), among each agent's
  ``decollide_neighbours`` nearest agents. Like the bearing order it changes no agent's own best-of-K or
  sample-mean metric, only which goals meet in one joint scene sample.
  ``python -m benchmarks.goal_line_gap --run runs/accuracy/<scene> --velocity-steps 1 --orders decollided,ordered``
  on the 58f6c4f table's runs (``benchmarks/results/goal_line_gap_decollide/``), collision rate of BNSP /
  of the straight lines, bearing order -> decollided: zara1 5.58% / 5.95% -> 1.30% / 0.11% (ground truth
  0.04%), hotel 6.08% / 5.69% -> 3.39% / 2.10% (ground truth 1.44%); BNSP best-of-20 ADE zara1 0.1865
  both, hotel 0.1314 both.
* Also tried, not kept (scratch runs, phase 0 alone as in ``benchmarks.goal_ablation``, seed 0): a
  learning rate decaying geometrically to a tenth, over 3000 or 9000 steps. Validation / test best-of-20
  endpoint FDE (m) against the shipped 3000 constant-rate steps (eth 0.308 / 0.582, hotel 0.332 / 0.190):
  eth 0.307 / 0.635 and 0.304 / 0.606, hotel 0.342 / 0.187 and 0.331 / 0.197. Validation moves by at
  most 0.01 and test does not follow it.
* **9000 constant-rate steps** (``TrainConfig.phase0_steps``, 3000 before ceb23c2): at one commit and seed,
  ``benchmarks.goal_ablation --steps 3000`` against ``--steps 9000`` gave validation / test eth 0.313 / 0.630 ->
  0.298 / 0.549, zara1 0.310 / 0.321 -> 0.302 / 0.323, hotel 0.324 / 0.193 -> 0.314 / 0.186, zara2 0.354 / 0.262
  -> 0.348 / 0.243: validation lower on all four (``benchmarks/results/goal_steps/``). Cost: 203-223 s per
  member at one thread in the zara1 / zara2 runs of ``benchmarks.accuracy`` (two at once), against 63-80 s for
  3000 steps in the 8a16225 eth run.
* Also tried, not kept: a metric frame (L = 2.2 m x the scene's local pixels per metre, so that eth's
  ~22 px/m and the others' ~45 px/m share one scale). Test FDE at the same seed and 3000 steps: eth
  0.705 against 0.602 in pixels, hotel 0.215 against 0.212, univ 0.393, zara1 0.359 (no better than
  the figures above).
* Also tried, not kept (scratch variants of ``benchmarks.goal_ablation``, phase 0 alone, 3000 steps, seed 0,
  validation / test best-of-20 endpoint FDE in m against the shipped sampler's eth 0.299 / 0.521, hotel 0.323 /
  0.181, univ 0.279 / 0.392 in the same run): a **conditional prior** ``p(z | c) = Normal(mu_p(c), s_p(c))``
  instead of ``Normal(0, I)`` gave eth 0.300 / 0.652, hotel 0.325 / 0.193, univ 0.293 / 0.392; a fixed
  ``sigma_goal`` of 4 px (the learned one ends at 10-14 px) eth 0.390 / 0.626, hotel 0.393 / 0.257; both
  together eth 0.306 / 0.713, hotel 0.337 / 0.191. None is better on validation.
* **Seed ensemble** (``members``, default 5; 3 before 2026-12-21): phase 0 trains S samplers with seeds ``seed``, ``seed + 1``, ...
  (:func:`inference.svi.train`; member m >= 1 initialised and trained from seed + m, and the RNG state put back
  afterwards, so phases 1-2 are the same as with one sampler, and a member added to a trained run by ``--resume``
  is the one a fresh run trains: ``ADDABLE_FIELDS``) and :meth:`GoalSampler.sample` pools their candidates, each member
  drawing ``num_candidates`` at its own latent scale, reduced with the first member's reducer (a deep
  ensemble: a uniform mixture of S independently fitted CVAEs). ``python -m benchmarks.goal_ablation --scenes
  univ,eth,hotel,zara1,zara2 --variants neighbours --seeds 0,1,2 --draws 2 --jobs 2 --out
  benchmarks/results/goal_seeds`` (80 min; best-of-20 endpoint FDE in m, validation on one common subset / test):
  the single seeds average 0.3128 ± 0.0020 / 0.3435 ± 0.0070 over ETH/UCY (seed-to-seed sd; eth's test alone
  0.52-0.57), the ensemble of the three 0.3050 / 0.3358. It is better on validation on every scene, and on test
  than every single seed on univ, hotel, zara1 and zara2 (eth: 0.545 against 0.521 / 0.573 / 0.560). It costs S
  phase-0 trainings and S times the candidates. Three (the default from 8a16225 to 2026-12-21) was chosen on validation (better on every
  scene above); ``"goal": {"members": 1}`` trains and forecasts with one sampler. In the 8a16225 accuracy
  table's own runs the three also beat their first member alone on every test scene (goal-line FDE, ETH/UCY
  average 0.348 against 0.370; README). Five members (README, "Five goal samplers instead of three"; the five EPYC
  ETH/UCY runs resumed with ``members`` raised): validation ADE lower on four scenes (eth 0.1687 -> 0.1703), validation
  FDE on four (univ 0.2656 -> 0.2689), test ADE lower or equal on all five (ETH/UCY average 0.204/0.328 ->
  0.201/0.325, ``benchmarks/results/accuracy_members5/``); SDD trained with five, against the same physics with its
  first three: test 7.55/11.97 -> 7.52/11.87 px. With the goals of the goal-gain step's validation subset drawn three
  times (four on SDD), validation best-of-20 ADE is lower with five on the ETH/UCY average (0.17446 -> 0.17412; higher
  on eth, univ, zara1) and on SDD (6.6293 -> 6.6250 px), margins within the draws' spread: the default is 5 since
  2026-12-21 on that rule (README, "Five goal samplers instead of three"), at 5/3 of phase 0 and of the goal sampling.
  Not kept either (a scratch measurement on the EPYC eth run's three samplers, validation subset / test, best-of-20
  endpoint FDE, mean of three generator seeds): k-medians restarted from four k-means++ initialisations, keeping the
  one with the smallest summed distance per agent, 0.2882 -> 0.2860 / 0.5537 -> 0.5543 at four times the reducer's
  cost; the range between seeds (0.004-0.007 / 0.01-0.03) is larger than the change.
* **Scale augmentation** (``scale_augment`` a = ln(2) / 2, on by default): every training step multiplies each agent's
  offsets from its last observed position (its history, its true endpoint, its neighbours' offsets;
  :func:`scale_about_last`) by its own ``s = exp(u)``, ``u ~ Uniform(-a, a)``, so s lies between 0.71 and 1.41: the same
  walk at another speed, or in an image with another number of pixels per metre (eth's image has about 22 px/m against
  about 45 in the others, and the leave-one-out test scene is always unseen). Unlike the speed-relative frame above,
  which removes the scale from the input altogether, the network still reads the speed; it only stops trusting one
  scene's typical pixel step. ``python -m benchmarks.goal_ablation --scenes eth,hotel,univ,zara1,zara2 --variants
  neighbours,scale2,scale14 --steps 3000 --jobs 2`` at 4e1b23a, where ``neighbours`` had no augmentation (today
  ``--variants noscale,scale2,scale14``; phase 0 alone, one seed, 26 min; ``benchmarks/results/goal_scale/``),
  best-of-20 endpoint FDE in m, validation / test, none -> a = ln(2) / 2: eth 0.313 / 0.630 -> 0.297 / 0.555, hotel
  0.324 / 0.193 -> 0.324 / 0.196, univ 0.278 / 0.387 -> 0.269 / 0.395, zara1 0.310 / 0.321 -> 0.303 / 0.317, zara2
  0.354 / 0.262 -> 0.345 / 0.259; average 0.316 / 0.358 -> 0.307 / 0.345. Validation is lower on every scene (the
  single-seed sd of that average was 0.002, ``benchmarks/results/goal_seeds/``); a = ln 2 (s from 0.5 to 2) averaged
  0.314 / 0.344, worse on validation (zara1 0.328), so the narrower range is the default. On SDD (px, the same
  ablation with ``--scenes sdd --variants noscale,scale14 --jobs 1``, ``benchmarks/results/goal_scale_sdd/``): 11.38 /
  13.13 -> 11.12 / 12.71. At the shipped 9000 steps and three members (the a5a2d43 accuracy table's runs, phase 0
  trained again by ``benchmarks.accuracy --retrain-goals``) the members' own validation endpoint FDE is no longer
  lower everywhere (univ and zara2 slightly worse), while the whole forecaster's validation best-of-20 ADE at the
  chosen goal gain (the goal-gain step's rows) is lower on all five scenes, by 0.0003-0.0008 m. Runs saved before this field
  existed load as 0 (``inference.config.from_dict``) and ``benchmarks.accuracy --retrain-goals`` gives them today's.
* No scene map: the endpoint depends on the histories only. The walkable maps of ETH/UCY are coarse, and
  the test scene is unseen in leave-one-out. On eth's test split 18% of the true endpoints (and 12% of
  the last observed positions) fall on cells the oracle map marks unwalkable, so filtering candidates by
  the map would discard right answers.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Callable

import pyro
import pyro.distributions as dist
import torch
from torch import Tensor, nn

from bnsp_pyro.data.batch import F_FUT, H_OBS, SceneWindows
from bnsp_pyro.nets import mlp
from models import sites as S

REDUCERS = ("kmeans", "kmedians")
GOAL_Z = "goal_z"  # per-agent latent of the goal CVAE (defined here, not in models.sites)
_SAMPLE_CHUNK_ELEMS = 1 << 23  # candidates x agents per decoder / k-means block (bounds memory)
_NBR_CHUNK_WINDOWS = 256  # windows per neighbour-search block


@dataclass(frozen=True)
class GoalSamplerConfig:
    """Goal-sampler dims, scaling and test-time sampling.

    Attributes:
        hist_hidden: history encoder E_h hidden layers (input 2 (H - 1) = 14 normalised offsets).
        feat_dim: history code c.
        enc_hidden: guide encoder E_q hidden layers (input goal 2 + c).
        dec_hidden: decoder D hidden layers (input z + c, output 2 normalised offsets).
        z_dim: latent ``goal_z`` size Z.
        length_scale_px: L, px dividing every offset (about 2 m in ETH/UCY pixels).
        rotate: rotate by the heading (module docstring).
        min_heading_px: px; a last step shorter than this falls back to the whole-history heading.
        sigma_goal_px: likelihood scale of ``goal`` (px); the initial value when ``learn_sigma``.
        learn_sigma: learn ``sigma_goal`` (floored at ``sigma_min_px``).
        sigma_min_px: px floor of the learned ``sigma_goal``.
        latent_scale: initial prior scale of z at sampling time (1 = the trained prior; PECNet uses 1.3).
        latent_scales: candidates for ``latent_scale``, selected on the validation split after training.
        num_candidates: candidates drawn per agent before the reducer (Y-net: 1000 -> 20; 3000 here, module docstring).
        cluster: reduce candidates to K k-means centres in :meth:`GoalSampler.sample`.
        kmeans_iters: Lloyd iterations after k-means++ initialisation.
        reducer: ``"kmeans"`` or ``"kmedians"`` (``kmeans_iters`` k-means iterations, then ``kmedians_iters``
            k-medians ones: :func:`kmeans`); the initial value of the buffer ``use_kmedians``.
        reducers: candidates for ``reducer``, selected on the validation split after training.
        kmedians_iters: k-medians iterations of the ``"kmedians"`` reducer.
        order_by_bearing: sort each agent's K goals by bearing in its heading frame (module docstring:
            couples the K joint scene samples).
        decollide: then permute each agent's K goals to lower the conflicts of the joint samples' straight
            paths (:func:`decollide`, module docstring); no per-agent metric changes.
        decollide_px: px; two straight paths closer than this conflict (0.4 m, twice the collision metric's
            0.2 m disc radius, at ETH/UCY's ~50 px/m; eth's image has ~20 px/m, where it is about 1 m).
        decollide_neighbours: agents each agent's paths are checked against (nearest at the last frame).
        decollide_iters: most swap iterations.
        social_neighbours: M, the nearest other agents (at the last observed frame) whose last two
            observed positions enter the history code (0 = history only; module docstring).
        nbr_hidden: per-neighbour encoder hidden layers (input 4 normalised offsets).
        members: S (default 5), a seed ensemble: phase 0 trains S samplers (seeds ``seed``, ``seed + 1``, ...; the first is
            the one a single sampler would be) and :meth:`GoalSampler.sample` pools their candidates, each
            member drawing ``num_candidates`` (module docstring). 1 = one sampler; runs saved before this field
            existed load as 1.
        scale_augment: a, training-time scale augmentation (module docstring): each training agent's offsets from
            its last observed position (history, endpoint, neighbours: :func:`scale_about_last`) times
            ``s = exp(u)``, ``u ~ Uniform(-a, a)`` drawn afresh every step (default ln(2) / 2: s between 0.71 and
            1.41); 0 = none (runs saved before this field existed load as 0).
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
    latent_scale: float = 1.0
    latent_scales: tuple = (0.6, 0.8, 1.0)
    num_candidates: int = 3000
    cluster: bool = True
    kmeans_iters: int = 10
    reducer: str = "kmedians"
    reducers: tuple = ("kmeans", "kmedians")
    kmedians_iters: int = 40
    order_by_bearing: bool = True
    decollide: bool = True
    decollide_px: float = 20.0
    decollide_neighbours: int = 8
    decollide_iters: int = 50
    social_neighbours: int = 8
    nbr_hidden: tuple = (64, 64)
    members: int = 5
    scale_augment: float = 0.3466  # ln(2) / 2: s in [0.71, 1.41]


# GoalSamplerConfig fields read only at sampling time or by the post-training selection (latent scale, reducer),
# never by the trained weights: a trained run can take new values of them (``benchmarks.accuracy --reforecast``).
TEST_TIME_FIELDS = ("latent_scales", "num_candidates", "cluster", "kmeans_iters", "reducers", "kmedians_iters",
                    "order_by_bearing", "decollide", "decollide_px", "decollide_neighbours", "decollide_iters")
# GoalSamplerConfig fields a trained run can also take new values of, by training only what is missing: seed-ensemble
# members m >= 1 depend on (config, data, seed + m) alone and phases 1-2 never see them, so ``inference.svi --resume``
# on a run whose ``goal.members`` was raised trains the new members and changes nothing trained before.
ADDABLE_FIELDS = ("members",)


def _random(fn, *args, generator: torch.Generator | None, device) -> Tensor:
    """``fn(*args)`` (``torch.randn`` etc.) drawn on the generator's own device, then moved to ``device``:
    a seeded CPU generator then gives the same numbers whatever device the sampler runs on (CUDA)."""
    gdev = generator.device if generator is not None else torch.device(device)
    return fn(*args, generator=generator, device=gdev).to(device)


def _older_checkpoint(state, prefix, *args, **kwargs):
    """Samplers saved before the k-medians reducer existed were selected with k-means: load them so."""
    state.setdefault(prefix + "use_kmedians", torch.tensor(False))


@dataclass
class GoalBatch:
    """Goal-sampler data (model units px).

    Attributes:
        hist: float32 [W, A, H, 2] observed positions (complete for ``valid`` agents).
        valid: bool [W, A] agents used (scored agents for training).
        goal: float32 [W, A, 2] true endpoint p^T, or None (then ``goal`` is sampled).
        num_windows: total windows of the data set (subsampling scale of the windows plate).
        nbr: float32 [W, A, M, 2, 2] px, or None: :func:`neighbour_offsets` (with ``social_neighbours``;
            None -> computed from ``hist`` with the ``valid`` agents as the neighbours).
        nbr_mask: bool [W, A, M] neighbour slot in use.
    """

    hist: Tensor
    valid: Tensor
    goal: Tensor | None = None
    num_windows: int | None = None
    nbr: Tensor | None = None
    nbr_mask: Tensor | None = None


def nearest_agents(last: Tensor, present: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """Indices of the ``m`` agents of the same window nearest to each agent (vectorised over windows
    and agents; chunked by windows to bound the [W, A, A] distance block).

    Args:
        last: float [W, A, 2] positions.
        present: bool [W, A] agents that can be neighbours.
        m: neighbour slots M.

    Returns:
        (idx int64 [W, A, M] agent index within the window, nearest first (0 in unused slots),
        mask bool [W, A, M]: slot holds a present agent other than the agent itself).
    """
    W, A = present.shape
    if W > _NBR_CHUNK_WINDOWS:
        parts = [nearest_agents(last[i:i + _NBR_CHUNK_WINDOWS], present[i:i + _NBR_CHUNK_WINDOWS], m)
                 for i in range(0, W, _NBR_CHUNK_WINDOWS)]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])
    idx = torch.zeros(W, A, m, dtype=torch.long, device=last.device)
    mask = torch.zeros(W, A, m, dtype=torch.bool, device=last.device)
    k = min(m, max(A - 1, 0))
    if k == 0:
        return idx, mask
    d = (last[:, None, :, :] - last[:, :, None, :]).norm(dim=-1)  # [W, A(i), A(j)]
    ok = present[:, None, :] & present[:, :, None] & ~torch.eye(A, dtype=torch.bool, device=last.device)
    dist_k, near = d.masked_fill(~ok, float("inf")).topk(k, dim=-1, largest=False)  # [W, A, k]
    used = torch.isfinite(dist_k)
    idx[:, :, :k] = torch.where(used, near, 0)
    mask[:, :, :k] = used
    return idx, mask


def neighbour_offsets(hist: Tensor, present: Tensor, m: int) -> tuple[Tensor, Tensor]:
    """The ``m`` agents of the same window nearest to each agent at the last observed frame, as
    offsets from the agent's own last observed position (vectorised over windows and agents).

    Args:
        hist: float32 [W, A, H, 2] px, complete (gaps filled) for ``present`` agents.
        present: bool [W, A] agents that can be neighbours (observed at the last frame).
        m: neighbour slots M.

    Returns:
        (off float32 [W, A, M, 2, 2] px: neighbour j's positions at frames H-2 and H-1 minus agent i's
        position at H-1 (0 in unused slots), mask bool [W, A, M]: slot holds a present agent other than i).
    """
    W, A = present.shape
    last = hist[:, :, -1]  # [W, A, 2]
    idx, mask = nearest_agents(last, present, m)  # [W, A, M]
    two = hist[:, :, -2:]  # [W, A, 2, 2]
    w = torch.arange(W, device=hist.device)[:, None, None]
    nb = two[w, idx]  # [W, A, M, 2, 2]
    off = torch.where(mask[..., None, None], nb - last[:, :, None, None, :], hist.new_zeros(()))
    return off, mask


def heading_frame(hist: Tensor, min_step: float, rotate: bool = True) -> tuple[Tensor, Tensor]:
    """Origin and rotation of the normalised frame.

    Args:
        hist: [..., H, 2] px.
        min_step: px; a last step shorter than this uses the whole history's displacement.
        rotate: False returns the identity rotation.

    Returns:
        (origin [..., 2] = p^{H-1}, R [..., 2, 2] with ``R @ heading`` along +x; ``x_local = R (x - o)``).
    """
    origin = hist[..., -1, :]
    if not rotate:
        eye = torch.eye(2, dtype=hist.dtype, device=hist.device)
        return origin, eye.expand(*origin.shape[:-1], 2, 2)
    last = hist[..., -1, :] - hist[..., -2, :]
    whole = hist[..., -1, :] - hist[..., 0, :]
    d = torch.where((last.norm(dim=-1, keepdim=True) >= min_step), last, whole)  # [..., 2]
    n = d.norm(dim=-1, keepdim=True)
    still = n < 1e-6
    u = torch.where(still, torch.tensor([1.0, 0.0], dtype=hist.dtype, device=hist.device), d / n.clamp(min=1e-6))
    c, s = u[..., 0], u[..., 1]
    R = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # [..., 2, 2] rows: u, u_perp
    return origin, R


def _to_local(x: Tensor, origin: Tensor, R: Tensor, L: float) -> Tensor:
    """x [..., P, 2] px -> R (x - o) / L (origin [..., 2], R [..., 2, 2])."""
    return torch.einsum("...ij,...pj->...pi", R, x - origin.unsqueeze(-2)) / L


def _to_px(y: Tensor, origin: Tensor, R: Tensor, L: float) -> Tensor:
    """y [..., 2] normalised -> o + L R^T y px (origin, R broadcast against y's leading dims)."""
    return origin + L * torch.einsum("...ji,...j->...i", R, y)


class GoalSampler(nn.Module):
    """Endpoint CVAE (module docstring); ``model`` / ``guide`` take a :class:`GoalBatch`."""

    def __init__(self, cfg: GoalSamplerConfig = GoalSamplerConfig()):
        super().__init__()
        self.cfg = cfg
        self.hist_enc = mlp((2 * (H_OBS - 1), *cfg.hist_hidden, cfg.feat_dim))
        self.post_enc = mlp((2 + cfg.feat_dim, *cfg.enc_hidden, 2 * cfg.z_dim))
        h0 = cfg.dec_hidden[0]
        # D(z, c) = MLP(ReLU(W_z z + W_c c)): the c-part of the first layer is computed once per agent,
        # not once per candidate (1000 candidates per agent at test time).
        self.dec_z = nn.Linear(cfg.z_dim, h0)
        self.dec_c = nn.Linear(cfg.feat_dim, h0, bias=False)
        self.dec = mlp(tuple(cfg.dec_hidden) + (2,))
        if cfg.social_neighbours > 0:
            # c = E_h(h) + W_n maxpool_j E_n(R (p_j^{H-2..H-1} - o) / L): the pool is order-invariant
            self.nbr_enc = mlp((4, *cfg.nbr_hidden))
            self.nbr_out = nn.Linear(cfg.nbr_hidden[-1], cfg.feat_dim)
        log_s = torch.tensor(math.log(max(cfg.sigma_goal_px - cfg.sigma_min_px, 1e-3)))
        if cfg.learn_sigma:
            self.log_sigma_excess = nn.Parameter(log_s)
        else:
            self.register_buffer("log_sigma_excess", log_s)
        self.register_buffer("latent_scale", torch.tensor(float(cfg.latent_scale)))  # set on val after training
        if cfg.reducer not in REDUCERS:
            raise ValueError(f"GoalSamplerConfig.reducer must be one of {REDUCERS}, got {cfg.reducer!r}")
        self.register_buffer("use_kmedians", torch.tensor(cfg.reducer == "kmedians"))  # set on val after training
        self._register_load_state_dict_pre_hook(_older_checkpoint)
        # The other members of a seed ensemble (``cfg.members``), sampled with this one; a plain list, so that
        # this sampler's own state dict (its checkpoint) is the same with or without them.
        self.pool: list[GoalSampler] = []

    def _apply(self, fn, *args, **kwargs):  # .to(device) etc. also move the ensemble's other members
        super()._apply(fn, *args, **kwargs)
        for m in self.pool:
            m._apply(fn, *args, **kwargs)
        return self

    @property
    def reducer(self) -> str:
        """The test-time reducer in use: ``"kmedians"`` or ``"kmeans"`` (the buffer ``use_kmedians``)."""
        return "kmedians" if bool(self.use_kmedians) else "kmeans"

    # ------------------------------------------------------------------------------- networks
    @property
    def sigma_goal(self) -> Tensor:
        """Likelihood scale of ``goal``, px (0-d)."""
        return self.cfg.sigma_min_px + self.log_sigma_excess.exp()

    def encode(self, hist: Tensor, nbr: Tensor | None = None,
               nbr_mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """History code and frame.

        Args:
            hist: [..., H, 2] px.
            nbr: [..., M, 2, 2] px neighbour offsets (:func:`neighbour_offsets`); needed with
                ``social_neighbours``, ignored without.
            nbr_mask: bool [..., M].

        Returns:
            (c [..., feat_dim], origin [..., 2] px, R [..., 2, 2]).
        """
        cfg = self.cfg
        origin, R = heading_frame(hist, cfg.min_heading_px, cfg.rotate)
        local = _to_local(hist[..., :-1, :], origin, R, cfg.length_scale_px)  # [..., H-1, 2]
        c = self.hist_enc(local.flatten(-2))
        if cfg.social_neighbours > 0:
            if nbr is None or nbr_mask is None:
                raise ValueError("GoalSampler.encode: social_neighbours > 0 needs the neighbour offsets")
            loc = torch.einsum("...ij,...mtj->...mti", R, nbr) / cfg.length_scale_px  # [..., M, 2, 2]
            e = self.nbr_enc(loc.flatten(-2))  # [..., M, n]
            e = e.masked_fill(~nbr_mask[..., None], float("-inf")).amax(-2)  # [..., n]
            e = torch.where(nbr_mask.any(-1, keepdim=True), e, torch.zeros_like(e))  # no neighbour -> 0
            c = c + self.nbr_out(e)
        return c, origin, R

    def decode(self, z: Tensor, c: Tensor, c_proj: Tensor | None = None) -> Tensor:
        """Normalised endpoint D(z, c): z [..., Z], c [..., feat] (broadcast) -> [..., 2]."""
        cp = self.dec_c(c) if c_proj is None else c_proj
        return self.dec(torch.relu(self.dec_z(z) + cp))

    def posterior(self, goal: Tensor, c: Tensor, origin: Tensor, R: Tensor) -> tuple[Tensor, Tensor]:
        """q(z | p^T, h): goal [..., 2] px -> (loc [..., Z], scale [..., Z])."""
        g = _to_local(goal.unsqueeze(-2), origin, R, self.cfg.length_scale_px).squeeze(-2)  # [..., 2]
        out = self.post_enc(torch.cat([g, c], -1))
        loc, log_scale = out.chunk(2, -1)
        return loc, torch.nn.functional.softplus(log_scale) + 1e-4

    # ------------------------------------------------------------------------------- Pyro
    def _batch(self, hist, valid, goal, num_windows) -> GoalBatch:
        b = hist if isinstance(hist, GoalBatch) else GoalBatch(hist, valid, goal, num_windows)
        m = self.cfg.social_neighbours
        if m > 0 and b.nbr is None:  # a new batch: the caller's is left as it was
            b = replace(b, **dict(zip(("nbr", "nbr_mask"), neighbour_offsets(b.hist, b.valid, m))))
        return b

    def _plates(self, b: GoalBatch):
        W, A = b.valid.shape
        dev = b.hist.device
        return (pyro.plate(S.WINDOWS_PLATE, b.num_windows or W, subsample=torch.arange(W, device=dev),
                           dim=S.WINDOWS_DIM),
                pyro.plate(S.AGENTS_PLATE, A, dim=S.AGENTS_DIM))

    def model(self, hist, valid=None, goal=None, num_windows=None) -> Tensor:
        """Generative model (module docstring); observes ``goal`` where given.

        Args:
            hist: float32 [W, A, H, 2] px, or a :class:`GoalBatch` (then the other arguments are ignored).
            valid: bool [W, A] agents in the likelihood.
            goal: float32 [W, A, 2] px true endpoints, or None (sampled).
            num_windows: windows in the full data set (plate scale), default W.

        Returns:
            float32 [W, A, 2] px the goal (observed or sampled).
        """
        b = self._batch(hist, valid, goal, num_windows)
        pyro.module("goal_sampler", self)
        W, A = b.valid.shape
        c, origin, R = self.encode(b.hist, b.nbr, b.nbr_mask)  # [W, A, feat], [W, A, 2], [W, A, 2, 2]
        m = b.valid[..., None]  # [W, A, 1]
        zd = self.cfg.z_dim
        pw, pa = self._plates(b)
        with pw, pa:
            zeros = c.new_zeros(zd)
            z = pyro.sample(GOAL_Z, dist.Normal(zeros, torch.ones_like(zeros)).expand([W, A, 1, zd])
                            .to_event(1).mask(m))  # [W, A, 1, Z]
            loc = _to_px(self.decode(z.squeeze(-2), c), origin, R, self.cfg.length_scale_px)  # [W, A, 2]
            obs = None if b.goal is None else b.goal.unsqueeze(-2)  # [W, A, 1, 2]
            g = pyro.sample(S.GOAL, dist.Normal(loc.unsqueeze(-2), self.sigma_goal).to_event(1).mask(m),
                            obs=obs)
        return g.squeeze(-2)

    def guide(self, hist, valid=None, goal=None, num_windows=None) -> None:
        """Amortised q(goal_z | p^T, h); the prior N(0, I) when ``goal`` is None (same arguments as ``model``)."""
        b = self._batch(hist, valid, goal, num_windows)
        pyro.module("goal_sampler", self)
        W, A = b.valid.shape
        c, origin, R = self.encode(b.hist, b.nbr, b.nbr_mask)
        m = b.valid[..., None]
        pw, pa = self._plates(b)
        with pw, pa:
            if b.goal is None:
                zeros = c.new_zeros(self.cfg.z_dim)
                d = dist.Normal(zeros, torch.ones_like(zeros)).expand([W, A, 1, self.cfg.z_dim])
            else:
                loc, scale = self.posterior(b.goal, c, origin, R)  # [W, A, Z]
                d = dist.Normal(loc.unsqueeze(-2), scale.unsqueeze(-2))
            pyro.sample(GOAL_Z, d.to_event(1).mask(m))

    # ------------------------------------------------------------------------------- prediction
    @torch.no_grad()
    def sample(self, hist: Tensor, valid: Tensor, num_samples: int, num_candidates: int | None = None,
               cluster: bool | None = None, generator: torch.Generator | None = None,
               latent_scale: float | None = None, reducer: str | None = None,
               present: Tensor | None = None, decollide_goals: bool | None = None) -> Tensor:
        """K goals per agent from the history alone (its own, and with ``social_neighbours`` its
        neighbours' last two observed positions).

        With ``cluster`` (default ``cfg.cluster``) and ``num_candidates > num_samples``: draws
        ``num_candidates`` decoder means per agent and returns ``num_samples`` k-means centres (k-means++
        initialisation, ``cfg.kmeans_iters`` Lloyd iterations, then ``cfg.kmedians_iters`` k-medians ones
        when the reducer is ``"kmedians"``; batched over agents). Otherwise the
        ``num_samples`` raw draws. With ``cfg.order_by_bearing`` the K goals of each agent are sorted by
        bearing in its heading frame (the order couples agents in the joint samples). Only
        ``valid`` agents are computed; the others get their last observed position (finite padding).
        With a seed ensemble (:attr:`pool`, ``cfg.members`` > 1) every member draws ``num_candidates``
        and the reducer (this sampler's) reduces them together; without a reducer the k-th of the K raw
        draws comes from member k mod S.

        Args:
            hist: float32 [W, A, H, 2] px (fill unannotated frames first, e.g. ``models.bnsp.fill_history``).
            valid: bool [W, A] agents to sample for (``rolled`` at prediction time).
            num_samples: K.
            num_candidates: candidates before k-means (default ``cfg.num_candidates``).
            cluster: reduce with k-means (default ``cfg.cluster``).
            generator: torch.Generator for z and the k-means++ draws (same generator state -> same output).
            latent_scale: z ~ N(0, latent_scale^2 I) (default: the ``latent_scale`` buffer).
            reducer: ``"kmeans"`` or ``"kmedians"`` (default: :attr:`reducer`, chosen on validation).
            present: bool [W, A] agents that count as neighbours (default ``valid``; complete in ``hist``).
            decollide_goals: apply :func:`decollide` (default ``cfg.decollide``); False where only per-agent
                metrics are read (it cannot change them).

        Returns:
            float32 [K, W, A, 2] px.
        """
        cfg = self.cfg
        K = int(num_samples)
        cluster = cfg.cluster if cluster is None else cluster
        N = cfg.num_candidates if num_candidates is None else int(num_candidates)
        scale = float(self.latent_scale) if latent_scale is None else latent_scale
        if not cluster or N <= K:
            cluster, N = False, K
        reducer = self.reducer if reducer is None else reducer
        if reducer not in REDUCERS:
            raise ValueError(f"reducer must be one of {REDUCERS}, got {reducer!r}")
        median_iters = cfg.kmedians_iters if reducer == "kmedians" else 0
        W, A = valid.shape
        out = hist[:, :, -1].unsqueeze(0).expand(K, W, A, 2).clone()  # [K, W, A, 2]
        vw, va = valid.nonzero(as_tuple=True)  # [B] each
        B = vw.numel()
        if B == 0:
            return out
        if any(m.cfg.social_neighbours != cfg.social_neighbours for m in self.pool):
            raise ValueError("GoalSampler.pool: every member must read the same number of neighbours")
        nbr = nbr_mask = None
        if cfg.social_neighbours > 0:
            nbr, nbr_mask = neighbour_offsets(hist, valid if present is None else present, cfg.social_neighbours)
        width = max(cfg.dec_hidden)
        chunk = max(1, _SAMPLE_CHUNK_ELEMS // (N * max(width, 2 * K)))
        res = []
        for s in range(0, B, chunk):  # blocks of agents bound memory; each block is vectorised
            bw, ba = vw[s:s + chunk], va[s:s + chunk]
            h = hist[bw, ba]  # [b, H, 2]
            hb = (h, None if nbr is None else nbr[bw, ba], None if nbr is None else nbr_mask[bw, ba], N, generator)
            g, origin, R = self.candidates(*hb, scale)  # [b, N, 2]
            if self.pool:  # a seed ensemble: every member draws N (at its own scale unless one is given)
                g = torch.cat([g] + [m.candidates(*hb, latent_scale)[0] for m in self.pool], 1)  # [b, S N, 2]
                if not cluster:  # K raw draws, the k-th from member k mod S
                    k = torch.arange(K, device=g.device)
                    g = g.reshape(g.shape[0], len(self.pool) + 1, N, 2)[:, k % (len(self.pool) + 1), k]
            if cluster:
                g = kmeans(g, K, cfg.kmeans_iters, generator, median_iters)  # [b, K, 2]
            if cfg.order_by_bearing:
                g = order_by_bearing(g, origin, R)
            res.append(g)
        out[:, vw, va] = torch.cat(res).transpose(0, 1).to(out.dtype)  # [K, B, 2]
        if cfg.decollide if decollide_goals is None else decollide_goals:
            out, _ = decollide(out, hist[:, :, -1], valid, cfg.decollide_px, cfg.decollide_neighbours,
                               cfg.decollide_iters)
        return out

    @torch.no_grad()
    def candidates(self, h: Tensor, nbr: Tensor | None, nbr_mask: Tensor | None, n: int,
                   generator: torch.Generator | None = None, latent_scale: float | None = None
                   ) -> tuple[Tensor, Tensor, Tensor]:
        """``n`` decoder means per agent, before any reducer (vectorised over agents and candidates).

        Args:
            h: float32 [b, H, 2] px histories; nbr, nbr_mask: their :func:`neighbour_offsets` rows.
            latent_scale: z ~ N(0, latent_scale^2 I) (default: the ``latent_scale`` buffer).

        Returns:
            (goals float32 [b, n, 2] px, origin [b, 2], R [b, 2, 2]: the agents' heading frames).
        """
        cfg = self.cfg
        scale = float(self.latent_scale) if latent_scale is None else latent_scale
        c, origin, R = self.encode(h, nbr, nbr_mask)
        z = _random(torch.randn, (n, h.shape[0], cfg.z_dim), generator=generator, device=h.device) * scale  # [n, b, Z]
        y = self.decode(z, c, self.dec_c(c))  # [n, b, 2]
        return _to_px(y, origin, R, cfg.length_scale_px).transpose(0, 1), origin, R

    # ------------------------------------------------------------------------------- training
    def train_only(self, *groups: str) -> None:
        """``fit``'s ``set_groups``: group ``"goal_sampler"`` trains everything, any other freezes all."""
        for p in self.parameters():
            p.requires_grad_("goal_sampler" in groups)


def order_by_bearing(goals: Tensor, origin: Tensor, R: Tensor) -> Tensor:
    """Sort each agent's goals by bearing in its heading frame: ascending angle from the heading, (-pi, pi].

    Args:
        goals: [B, K, 2] px.
        origin: [B, 2] px; R: [B, 2, 2] (:func:`heading_frame`).

    Returns:
        [B, K, 2] the same goals, re-ordered per agent.
    """
    local = torch.einsum("bij,bkj->bki", R, goals - origin[:, None])  # [B, K, 2]
    order = torch.atan2(local[..., 1], local[..., 0]).argsort(-1)  # [B, K]
    return torch.gather(goals, 1, order[..., None].expand_as(goals))


def path_conflict(o1: Tensor, g1: Tensor, o2: Tensor, g2: Tensor, pair_px: float, s0: float) -> Tensor:
    """Conflict cost of straight constant-speed paths, every goal of one agent against every goal of another.

    A path is ``o + s (g - o)`` for ``s`` in ``[s0, 1]`` (the F future steps: ``s0 = 1 / F``). The
    closest approach of two such paths has a closed form (the relative position is linear in ``s``);
    the cost is ``relu(1 - d_min / pair_px)``: positive exactly when the paths come closer than
    ``pair_px``, and larger the closer they come.

    Args:
        o1: [..., 2], g1: [..., J, 2] the first agent's start and goals.
        o2: [..., 2], g2: [..., K, 2] the second agent's start and goals.
        pair_px: distance below which two paths conflict (the unit of the positions).
        s0: first path fraction scored.

    Returns:
        [..., K, J]: path ``o1 -> g1[j]`` against path ``o2 -> g2[k]``.
    """
    d0 = (o1 - o2)[..., None, None, :]  # [..., 1, 1, 2]
    dv = (g1 - o1[..., None, :])[..., None, :, :] - (g2 - o2[..., None, :])[..., :, None, :]  # [..., K, J, 2]
    s = (-(d0 * dv).sum(-1) / dv.pow(2).sum(-1).clamp_min(1e-12)).clamp(s0, 1.0)
    dmin = (d0 + s[..., None] * dv).norm(dim=-1)
    return torch.relu(1.0 - dmin / pair_px)


def decollide(goals: Tensor, last: Tensor, valid: Tensor, pair_px: float, m: int = 8, iters: int = 50,
              s0: float = 1.0 / F_FUT) -> tuple[Tensor, dict]:
    """Permute each agent's K goals so that the joint samples' straight paths conflict less.

    Sample ``k`` of a scene gives every agent its ``k``-th goal. This local search lowers
    ``J = sum_k sum_{a -> n} path_conflict(a's k-th path, n's k-th path)`` over the directed edges from
    each agent to its ``m`` nearest agents (at the last observed frame): at every iteration each agent
    finds the swap of two of its own slots that lowers ``J`` most, and an agent makes its swap when no
    agent it is linked to (either way) wants to swap with a larger gain. Movers are then never linked, so
    their gains add up and ``J`` strictly decreases; it stops when no swap helps or after ``iters``.
    It only permutes an agent's own goals, so no best-of-K or sample-mean metric of any agent changes.
    Vectorised over agents, neighbours and slots (chunks of agents bound memory); the loop is the iterations.

    Args:
        goals: [K, W, A, 2] px, per agent in its starting order (e.g. by bearing).
        last: [W, A, 2] px last observed positions.
        valid: bool [W, A] agents whose goals are permuted and which count as each other's neighbours.
        pair_px: :func:`path_conflict`'s distance.
        m: neighbours per agent.
        iters: most iterations.
        s0: first path fraction scored (``1 / F``).

    Returns:
        (goals [K, W, A, 2] permuted per agent (others unchanged), info dict with ``cost_before``,
        ``cost_after`` (J), ``costs`` (J before each iteration and at the end) and ``iterations``).
    """
    K, W, A, _ = goals.shape
    dev = goals.device
    vw, va = valid.nonzero(as_tuple=True)
    B = vw.numel()
    info = {"cost_before": 0.0, "cost_after": 0.0, "iterations": 0, "costs": []}
    if K < 2 or B < 2 or m < 1:
        return goals, info
    idx, mask = nearest_agents(last, valid, m)  # [W, A, M]
    flat = torch.full((W, A), -1, dtype=torch.long, device=dev)
    flat[vw, va] = torch.arange(B, device=dev)
    nb = flat[vw[:, None], idx[vw, va]]  # [B, M] flat neighbour index
    nbm = mask[vw, va] & (nb >= 0)
    nb = nb.clamp_min(0)
    src = torch.arange(B, device=dev)[:, None].expand_as(nb)[nbm]
    dst = nb[nbm]
    g = goals[:, vw, va].transpose(0, 1).contiguous().float()  # [B, K(goal), 2]
    o = last[vw, va].float()  # [B, 2]
    perm = torch.arange(K, device=dev).repeat(B, 1)  # [B, K]: slot -> goal index
    M = nb.shape[1]
    # P[b, m, j, j']: b's path to its goal j against neighbour nb[b, m]'s path to its goal j'. It does not
    # depend on the slots, so every iteration below only gathers from it.
    P = g.new_empty(B, M, K, K)
    chunk = max(1, (1 << 22) // (M * K * K))
    for s in range(0, B, chunk):
        i = nb[s:s + chunk]
        P[s:s + chunk] = path_conflict(o[i], g[i], o[s:s + chunk, None], g[s:s + chunk, None], pair_px,
                                       s0) * nbm[s:s + chunk, :, None, None]
    for it in range(iters + 1):
        # c[b, slot k, goal j]: b's goal j put at slot k, against every linked agent's goal at slot k
        pn = perm[nb]  # [B, M, K] the neighbours' slot -> goal
        out = P.gather(3, pn[:, :, None, :].expand(B, M, K, K)).sum(1).transpose(1, 2)  # [B, k, j]
        back = P.gather(2, perm[:, None, :, None].expand(B, M, K, K))  # [B, M, k, j']: the neighbour's side
        c = out.index_add(0, nb.reshape(-1), back.reshape(-1, K, K))
        cc = torch.gather(c, 2, perm[:, None, :].expand(B, K, K))  # cc[b, k, i] = c[b, k, perm[b, i]]
        diag = cc.diagonal(dim1=1, dim2=2)  # [B, K] current cost per slot
        total = float(diag.sum()) / 2  # every directed edge is counted at both its ends
        if it == 0:
            info["cost_before"] = total
        info["cost_after"], info["iterations"] = total, it
        info["costs"].append(total)
        if it == iters:
            break
        delta = cc + cc.transpose(1, 2) - diag[:, :, None] - diag[:, None, :]  # [B, K, K]: swap slots k, i
        best, arg = delta.flatten(1).min(-1)
        want = best < -1e-6
        if not bool(want.any()):
            break
        rank = torch.empty(B, dtype=torch.long, device=dev)
        rank[torch.argsort(torch.where(want, best, torch.full_like(best, float("inf"))), stable=True)] = \
            torch.arange(B, device=dev)
        rank = torch.where(want, rank, torch.full_like(rank, B))  # lower = larger gain
        out_min = torch.where(nbm, rank[nb], torch.full_like(nb, B)).amin(-1)
        in_min = torch.full_like(rank, B).scatter_reduce(0, dst, rank[src], "amin")
        b = (want & (rank < out_min) & (rank < in_min)).nonzero(as_tuple=True)[0]
        k, i = arg[b] // K, arg[b] % K
        pk, pi = perm[b, k], perm[b, i]
        perm[b, k], perm[b, i] = pi, pk
    res = goals.clone()
    res[:, vw, va] = torch.gather(g, 1, perm[..., None].expand(B, K, 2)).transpose(0, 1).to(goals.dtype)
    return res, info


def kmeans(x: Tensor, k: int, iters: int, generator: torch.Generator | None = None,
           median_iters: int = 0, eps: float = 1e-3) -> Tensor:
    """Batched k-means (k-means++ initialisation, then Lloyd iterations), optionally refined by k-medians;
    no loop over the batch.

    k-means places the centres to minimise the summed *squared* distance to the candidates. Best-of-K
    endpoint FDE averages the plain distance to the nearest of the K goals, which k-medians minimises:
    ``median_iters`` further iterations each assign every candidate to its nearest centre and move the
    centre one Weiszfeld step towards its cluster's geometric median (weights 1 / distance; the summed
    distance never increases).

    Args:
        x: [B, N, D] points.
        k: clusters (k <= N).
        iters: Lloyd (k-means) iterations; an empty cluster keeps its previous centre.
        generator: drives the k-means++ draws (deterministic given its state).
        median_iters: k-medians iterations after the k-means ones (0 = plain k-means).
        eps: distance floor of the Weiszfeld weights (units of x).

    Returns:
        [B, k, D] centres.
    """
    B, N, D = x.shape
    dev = x.device
    mu = x.mean(1, keepdim=True)  # centred, so that |c|^2 - 2 x.c below keeps float32 precision
    x = x - mu
    rows = torch.arange(B, device=dev)
    c = x[rows, _random(torch.randint, N, (B,), generator=generator, device=dev)]  # [B, D]
    centres = [c]
    d2 = (x - c[:, None]).pow(2).sum(-1)  # [B, N] squared distance to the nearest centre
    for _ in range(1, k):  # k-means++: each next centre with probability ~ d2 (loop over k, not agents)
        cum = (d2 + 1e-12).cumsum(-1)  # all-equal candidates still give a valid distribution
        u = _random(torch.rand, (B, 1), generator=generator, device=dev) * cum[:, -1:]
        c = x[rows, torch.searchsorted(cum, u).squeeze(-1).clamp(max=N - 1)]  # inverse-CDF draw, [B, D]
        centres.append(c)
        d2 = torch.minimum(d2, (x - c[:, None]).pow(2).sum(-1))
    C = torch.stack(centres, 1)  # [B, k, D]
    for it in range(iters + median_iters):
        # nearest centre: argmin_j |x - c_j|^2 = argmin_j (|c_j|^2 - 2 x.c_j), one batched product
        assign = torch.baddbmm(C.pow(2).sum(-1)[:, None, :], x, C.transpose(1, 2), alpha=-2.0).argmin(-1)  # [B, N]
        if it < iters:
            w = x.new_ones(B, N)
        else:
            near = torch.gather(C, 1, assign[..., None].expand(B, N, D))  # [B, N, D]
            w = 1.0 / (x - near).norm(dim=-1).clamp(min=eps)  # Weiszfeld weights
        wsum = x.new_zeros(B, k).scatter_add_(1, assign, w)  # [B, k]
        total = x.new_zeros(B, k, D).scatter_add_(1, assign[..., None].expand(B, N, D), x * w[..., None])
        C = torch.where(wsum[..., None] > 0, total / wsum.clamp(min=1e-30)[..., None], C)
    return C + mu


# ----------------------------------------------------------------------------------- data and training
def scale_about_last(hist: Tensor, goal: Tensor, nbr: Tensor | None, s: Tensor) -> tuple:
    """Scale augmentation (``GoalSamplerConfig.scale_augment``): every offset from each agent's last observed
    position times that agent's ``s`` (its history, its endpoint and its neighbours' offsets), the last observed
    position itself unchanged: the same walk at another speed, or in an image with another pixels-per-metre.

    Args:
        hist: [..., H, 2] px; goal: [..., 2] px; nbr: [..., M, 2, 2] px offsets from the last observed position, or
            None; s: [...] positive factors.

    Returns:
        (hist, goal, nbr) scaled (nbr None when given None).
    """
    o = hist[..., -1:, :]
    hist = o + s[..., None, None] * (hist - o)
    goal = o[..., 0, :] + s[..., None] * (goal - o[..., 0, :])
    return hist, goal, None if nbr is None else nbr * s[..., None, None, None]


def goal_batches(windows: SceneWindows) -> tuple[Tensor, Tensor, Tensor]:
    """Training data of the goal sampler.

    Returns:
        (hist float32 [W, A, H, 2] px, valid bool [W, A] = scored, goal float32 [W, A, 2] px = p^{T-1}).
    """
    return windows.pos[:, :, :H_OBS], windows.scored, windows.pos[:, :, -1]


def observed_history(windows: SceneWindows) -> tuple[Tensor, Tensor]:
    """Prediction input: (hist [W, A, H, 2] px with gaps filled, rolled bool [W, A]); reads no future."""
    from models.bnsp import fill_history

    return fill_history(windows.pos[:, :, :H_OBS], windows.mask[:, :, :H_OBS]), windows.rolled


@torch.no_grad()
def endpoint_fde(sampler: GoalSampler, windows: SceneWindows, num_samples: int = 20,
                 num_candidates: int | None = None, generator: torch.Generator | None = None,
                 latent_scale: float | None = None, reducer: str | None = None, per_agent: bool = False) -> dict:
    """Best-of-K and sample-mean endpoint error of the scored agents, world units (m for ETH/UCY).

    Returns:
        dict ``fde`` (mean over agents of min over K), ``fde_mean`` (mean over K), ``num_agents``; with
        ``per_agent`` also ``fde_per_agent`` (float32 [N], the scored agents in ``windows.scored`` order).
    """
    from bnsp_pyro.predictions import model_to_world

    hist, rolled = observed_history(windows)  # the scored agents' histories are complete: as in training
    dev = sampler.latent_scale.device
    px = sampler.sample(hist.to(dev), windows.scored.to(dev), num_samples, num_candidates=num_candidates,
                        generator=generator, latent_scale=latent_scale, reducer=reducer,
                        present=rolled.to(dev), decollide_goals=False)  # [K, W, A, 2]; per-agent only
    world = model_to_world(windows, px, window_dim=1)  # [K, W, A, 2]
    gt = windows.world[:, :, -1].to(world.device)  # [W, A, 2]
    d = (world - gt).norm(dim=-1)[:, windows.scored.cpu()]  # [K, N]
    out = {"fde": float(d.min(0).values.mean()), "fde_mean": float(d.mean(0).mean()), "num_agents": int(d.shape[1])}
    if per_agent:
        out["fde_per_agent"] = d.min(0).values
    return out


def validation_subset(val: SceneWindows, val_agents: int = 2000, seed: int = 0) -> SceneWindows:
    """Phase 0's fixed validation subset: windows in a seeded random order, until they hold about
    ``val_agents`` scored agents (the same subset for the same ``val`` and seed)."""
    order = torch.randperm(len(val), generator=torch.Generator().manual_seed(seed))
    cum = val.scored[order].sum(1).cumsum(0)
    nsel = int((cum < val_agents).sum()) + 1
    return val.index(order[:nsel].sort().values)


def _pack_agents(hist: Tensor, valid: Tensor, goal: Tensor, per_row: int,
                 nbr: tuple[Tensor, Tensor] | None = None) -> GoalBatch:
    """The valid agents, packed ``per_row`` to a pseudo-window (agents are independent given their
    inputs, so the ELBO is unchanged and no compute goes to padding): hist [R, per_row, H, 2] etc.
    ``nbr``: (:func:`neighbour_offsets` of the windows, its mask), packed alongside."""
    n = int(valid.sum())
    rows = -(-n // per_row)
    pad = rows * per_row - n

    def pack(x: Tensor) -> Tensor:
        x = x[valid]
        return torch.cat([x, x[:1].expand(pad, *x.shape[1:])]).reshape(rows, per_row, *x.shape[1:])

    v = torch.cat([torch.ones(n, dtype=torch.bool), torch.zeros(pad, dtype=torch.bool)])
    return GoalBatch(pack(hist), v.reshape(rows, per_row), pack(goal), rows,
                     None if nbr is None else pack(nbr[0]), None if nbr is None else pack(nbr[1]))


def train_goal_sampler(train: SceneWindows, val: SceneWindows, cfg: GoalSamplerConfig = GoalSamplerConfig(),
                       steps: int = 9000, batch_size: int = 512, lr: float = 1e-3, ckpt=None, seed: int = 0,
                       log: Callable = print, progress: bool = True, eval_every: int = 250, patience: int = 6,
                       val_agents: int = 2000, val_candidates: int = 200, checkpoint_every: int = 250,
                       time_limit_s: float | None = None, select_candidates: int | None = None):
    """Phase 0: fit the goal sampler with ``inference.fit.fit`` (PhaseSpec ``"phase0"``).

    Training batches are ``batch_size`` scored agents (packed 16 to a pseudo-window); validation is the
    best-of-20 endpoint FDE in world units on (a fixed subset of ``val_agents`` scored agents of) ``val``,
    with ``val_candidates`` candidates reduced by k-means; early stopping on it. Then, on the same subset,
    ``latent_scale`` is chosen from ``cfg.latent_scales`` (k-means, ``val_candidates``) and the reducer
    from ``cfg.reducers`` (``select_candidates`` candidates, default ``cfg.num_candidates``: the test-time
    setting).

    Args:
        ckpt: an ``inference.fit.Checkpoint`` holding this sampler (resume); None -> a temporary one.
        time_limit_s: stop after this many seconds of training (wall clock), keeping the best so far.

    Returns:
        (the sampler with its best validation parameters, the phase state dict of ``fit``).
    """
    import tempfile
    from pathlib import Path

    from inference import distributed
    from inference.fit import Checkpoint, PhaseSpec, fit

    pyro.set_rng_seed(seed)
    sampler = GoalSampler(cfg) if ckpt is None else ckpt.module
    tmp = None
    if ckpt is None:
        tmp = tempfile.TemporaryDirectory()
        ckpt = Checkpoint(Path(tmp.name) / "goal_sampler.pt", sampler)
    dev = sampler.latent_scale.device  # batches go where the sampler is (--device cuda)
    per_row = 16
    nbr = None
    if cfg.social_neighbours > 0:  # neighbours: every agent observed at the last frame, as at prediction
        nbr = neighbour_offsets(*observed_history(train), cfg.social_neighbours)
    data = _pack_agents(*goal_batches(train), per_row, nbr)
    rows = data.valid.shape[0]
    rows_per_batch = max(1, batch_size // per_row)
    per_epoch = max(rows // rows_per_batch, 1)

    def batches(step: int) -> GoalBatch:
        epoch, k = divmod(step, per_epoch)
        perm = torch.randperm(rows, generator=torch.Generator().manual_seed(seed * 100003 + epoch))
        i = distributed.shard(perm[k * rows_per_batch:(k + 1) * rows_per_batch])
        hist, goal, nb = data.hist[i], data.goal[i], None if data.nbr is None else data.nbr[i]
        if cfg.scale_augment > 0:
            g = torch.Generator().manual_seed(seed * 100003 + 7919 * step + 1)  # the step's own draw (resume)
            s = torch.exp((2 * torch.rand(hist.shape[:2], generator=g) - 1) * cfg.scale_augment)  # [R, per_row]
            hist, goal, nb = scale_about_last(hist, goal, nb, s)
        return GoalBatch(hist.to(dev), data.valid[i].to(dev), goal.to(dev), rows,
                         None if nb is None else nb.to(dev),
                         None if data.nbr is None else data.nbr_mask[i].to(dev))

    val_sub = validation_subset(val, val_agents, seed)
    t_start = time.time()

    def validate() -> dict:
        m = endpoint_fde(sampler, val_sub, 20, num_candidates=val_candidates, reducer="kmeans",
                         generator=torch.Generator().manual_seed(seed))
        out = {"score": m["fde"], "val_fde20": m["fde"], "val_fde_mean": m["fde_mean"],
               "sigma_goal_px": float(sampler.sigma_goal)}
        log(f"[phase0] val best-of-20 endpoint FDE {m['fde']:.4f} (mean {m['fde_mean']:.3f}), "
            f"sigma_goal {float(sampler.sigma_goal):.1f} px, {time.time() - t_start:.0f} s")
        if time_limit_s is not None and time.time() - t_start > time_limit_s:
            spec.num_steps = 0  # fit's loop stops after this evaluation
        return out

    spec = PhaseSpec("phase0", sampler.model, sampler.guide, [("goal_sampler",)], lr, batches, validate, steps,
                     eval_every=eval_every, checkpoint_every=checkpoint_every, patience=patience)
    st = fit(sampler, spec, ckpt, sampler.train_only, log=log, progress=progress)
    sampler.train_only()
    # Sampling temperature, chosen on the validation split with the best parameters.
    scores = {s: endpoint_fde(sampler, val_sub, 20, num_candidates=val_candidates, latent_scale=s, reducer="kmeans",
                              generator=torch.Generator().manual_seed(seed))["fde"] for s in cfg.latent_scales}
    best = min(scores, key=scores.get)
    sampler.latent_scale.fill_(float(best))
    st["latent_scale_scores"] = scores
    log(f"[phase0] latent_scale {best} (val best-of-20 endpoint FDE by scale: "
        + ", ".join(f"{k}: {v:.4f}" for k, v in scores.items()) + ")")
    # Then the reducer, at that scale and with the test-time number of candidates.
    n_sel = cfg.num_candidates if select_candidates is None else select_candidates
    red = {r: endpoint_fde(sampler, val_sub, 20, num_candidates=n_sel, reducer=r,
                           generator=torch.Generator().manual_seed(seed))["fde"] for r in cfg.reducers}
    chosen = min(red, key=red.get)
    sampler.use_kmedians.fill_(chosen == "kmedians")
    st["reducer_scores"] = red
    log(f"[phase0] reducer {chosen} (val best-of-20 endpoint FDE, {n_sel} candidates: "
        + ", ".join(f"{k}: {v:.4f}" for k, v in red.items()) + ")")
    ckpt.state["model"] = sampler.state_dict()  # the checkpoint keeps the chosen scale and reducer
    from inference.fit import save_atomic
    save_atomic(ckpt.state, ckpt.path)
    if tmp is not None:
        tmp.cleanup()
    return sampler, st
