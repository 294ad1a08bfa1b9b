"""Forecast metrics, in world units (metres for ETH/UCY, pixels for SDD).

Glossary: ``N`` scored agents, ``K`` samples per agent, ``F`` future steps (12), ``W`` windows,
``A`` agents per window (padded), ``2`` = (x, y).

* Displacement (DESIGN section 6, the Social-STGCNN / PECNet / Y-net convention)::

      ADE_i(k) = 1/F sum_t |pred_ik(t) - gt_i(t)|        FDE_i(k) = |pred_ik(F) - gt_i(F)|
      minADE   = mean_i min_k ADE_i(k)                   minFDE   = mean_i min_k FDE_i(k)

  The minimum over ``k`` is taken *separately* for ADE and FDE (the sample with the best ADE need not
  be the one with the best FDE). The sample mean replaces ``min_k`` with ``mean_k``.
* Collision rate (paper Sec. 4.3): agents are discs of radius ``r`` (0.2 m ETH/UCY, 7.5 px SDD); a pair
  collides when their centre distance falls below ``2 r`` at any step; per window
  ``rate = collisions / (N (N - 1) / 2)`` with ``N`` the valid agents of the window.
* Standard error of a mean over agents (:func:`cluster_bootstrap_se`): the agents of one window share
  their scene, their neighbours and their samples, and overlapping windows share their people, so they are
  not independent draws. The bootstrap resamples whole clusters (the time blocks of overlapping windows,
  :func:`time_blocks`) with replacement and recomputes the agent-weighted mean; its standard deviation
  over the replicates is the standard error of the test-set estimate (how far a test set of as many
  windows drawn afresh would move the number; not the variation from training, which a retraining shows).
"""
from __future__ import annotations

import math

import numpy as np
import torch

COLLISION_RADIUS_M = 0.2    # paper Sec. 4.3, ETH/UCY (metres)
COLLISION_RADIUS_PX = 7.5   # paper Sec. 4.3, SDD (pixels)
_CHUNK_ELEMS = 1 << 24      # max float elements of one [.., pairs, F, 2] block (64 MiB float32)


def cluster_bootstrap_se(values, cluster, reps: int = 2000, seed: int = 0) -> np.ndarray:
    """Cluster-bootstrap standard error of the mean of each column of ``values`` over its rows.

    Args:
        values: float [N] or [N, M] per-agent numbers (e.g. best-of-K ADE, or a paired difference of two
            forecasts' ADE; the standard error of a difference accounts for their correlation).
        cluster: int [N] cluster of each row, e.g. its window (rows of one cluster are resampled together);
            ``None`` treats every row as its own cluster.
        reps: bootstrap replicates (seeded: the same inputs give the same number).

    Returns:
        float64 [M] (or a 0-d array for 1-d ``values``): the standard deviation over ``reps`` replicates of
        ``sum_w c_w S_w / sum_w c_w n_w``, where ``c ~ Multinomial(G, 1/G)`` counts how often each of the G
        clusters is drawn, ``S_w`` its rows' column sums and ``n_w`` its rows. NaN with fewer than two clusters.
    """
    v = np.asarray(values, dtype=np.float64)
    flat = v.reshape(v.shape[0], -1)  # [N, M]
    if cluster is None:
        cluster = np.arange(flat.shape[0])
    _, group = np.unique(np.asarray(cluster), return_inverse=True)
    group = group.reshape(-1)
    G = int(group.max(initial=-1)) + 1
    if G < 2:
        return np.full(v.shape[1:], np.nan)
    S = np.zeros((G, flat.shape[1]))
    np.add.at(S, group, flat)
    n = np.bincount(group, minlength=G).astype(np.float64)  # [G]
    rng = np.random.default_rng(seed)
    means = []
    step = max(1, (1 << 22) // G)  # replicates per block: at most ~4M counts in memory
    for s in range(0, reps, step):
        c = rng.multinomial(G, np.full(G, 1.0 / G), size=min(step, reps - s)).astype(np.float64)  # [r, G]
        means.append((c @ S) / (c @ n)[:, None])  # [r, M]
    se = np.concatenate(means).std(0, ddof=1)
    return se.reshape(v.shape[1:])


BLOCK_STEPS = 20  # steps of one time block: a window's span (8 observed + 12 future positions)


def time_blocks(scene, frame, steps: int = BLOCK_STEPS) -> np.ndarray:
    """int64 [N] the time block of each window (or row): ``(scene, frame // (steps * frame step))``, the frame step
    being the smallest gap between two distinct frames of that scene (one step where windows start at every step, as
    the loaders make them). Windows of one block overlap or nearly so and share their people; windows ``steps`` steps
    or more apart never share a block. The clusters of :func:`cluster_bootstrap_se` for overlapping windows.

    Args:
        scene: [N] scene (file) of each window; frame: int [N] its first frame id.
    """
    codes, scode = np.unique(np.asarray(scene), return_inverse=True)
    scode, frame = scode.reshape(-1), np.asarray(frame, dtype=np.int64).reshape(-1)
    block = np.zeros(frame.shape, dtype=np.int64)
    for c in range(len(codes)):
        here = scode == c
        gaps = np.diff(np.unique(frame[here]))
        step = int(gaps.min()) if gaps.size else 1
        block[here] = frame[here] // (steps * step)
    if frame.size == 0:
        return block
    return np.unique(np.stack([scode, block], 1), axis=0, return_inverse=True)[1].reshape(-1)


def default_collision_radius(unit: str) -> float:
    """The paper's disc radius for a world unit: 0.2 for ``"m"``, 7.5 for ``"px"``."""
    return COLLISION_RADIUS_PX if unit == "px" else COLLISION_RADIUS_M


@torch.no_grad()
def displacement(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Euclidean error per step.

    Args:
        pred: [..., K, F, 2] samples.
        gt: [..., F, 2] truth (broadcast over ``K``).

    Returns:
        [..., K, F] distances, same unit as the inputs.
    """
    return (pred - gt.unsqueeze(-3)).norm(dim=-1)


@torch.no_grad()
def ade_fde(pred: torch.Tensor, gt: torch.Tensor) -> dict:
    """Best-of-K and sample-mean ADE / FDE.

    Args:
        pred: float [N, K, F, 2] sampled futures (any leading shape ``[...]`` in place of ``N``).
        gt: float [N, F, 2] true futures.

    Returns:
        dict of
            ``ade``, ``fde``: 0-d tensors, best-of-K (min over K per agent, separately), mean over agents;
            ``ade_mean``, ``fde_mean``: 0-d tensors, sample mean (mean over K per agent), mean over agents;
            ``ade_per_agent``, ``fde_per_agent``: [N] best-of-K per agent;
            ``ade_mean_per_agent``, ``fde_mean_per_agent``: [N] sample mean per agent;
            ``best_ade_k``, ``best_fde_k``: int64 [N] the sample index that attains each minimum.
    """
    if pred.shape[-2:] != gt.shape[-2:] or pred.shape[:-3] != gt.shape[:-2]:
        raise ValueError(f"ade_fde: pred {tuple(pred.shape)} does not match gt {tuple(gt.shape)} "
                         "(expected [N, K, F, 2] and [N, F, 2])")
    d = displacement(pred.double(), gt.double())  # [N, K, F]; double so long means stay exact to 1e-6
    ade_k = d.mean(-1)  # [N, K]
    fde_k = d[..., -1]  # [N, K]
    ade_min, ade_arg = ade_k.min(-1)  # [N]
    fde_min, fde_arg = fde_k.min(-1)  # [N]
    ade_mean, fde_mean = ade_k.mean(-1), fde_k.mean(-1)  # [N]
    return {
        "ade": ade_min.mean(), "fde": fde_min.mean(),
        "ade_mean": ade_mean.mean(), "fde_mean": fde_mean.mean(),
        "ade_per_agent": ade_min, "fde_per_agent": fde_min,
        "ade_mean_per_agent": ade_mean, "fde_mean_per_agent": fde_mean,
        "best_ade_k": ade_arg, "best_fde_k": fde_arg,
    }


@torch.no_grad()
def collision_rate(traj: torch.Tensor, valid: torch.Tensor, radius: float, start: torch.Tensor | None = None) -> dict:
    """Per-window collision rate of discs of radius ``radius``.

    A pair (i, j) of valid agents of a window collides when ``|traj_i(t) - traj_j(t)| < 2 radius`` at any
    step ``t``; the window's rate is ``collisions / (N (N - 1) / 2)`` with ``N = valid.sum()``.
    **Windows with N < 2 have no pairs: their rate is NaN and they are excluded from the mean.**
    With ``start``, only the pairs apart at the last observed step count (``|start_i - start_j| >= 2 radius``):
    a pair already overlapping there has collided before any forecast step, and no force of the forecast can undo
    it; the rate is then over the pairs apart, NaN in a window without one.
    Leading sample dims are evaluated independently (sample ``k`` of every agent of a window together,
    as one joint scene) and averaged in ``rate``.

    The computation runs over the list of valid pairs only (no [A, A] padding), in chunks that keep
    each block under ``2**24`` elements.

    Args:
        traj: float [W, A, F, 2] (or [..., W, A, F, 2]) positions, world units.
        valid: bool [W, A] agent present (the same for every leading index).
        radius: disc radius, same unit as ``traj`` (0.2 m ETH/UCY, 7.5 px SDD).
        start: optional float [W, A, 2] positions at the last observed step, same unit.

    Returns:
        dict of
            ``rate``: 0-d tensor, mean of ``per_window`` over leading dims and windows with N >= 2
            (NaN if there are none);
            ``per_window``: [..., W] rate per window (NaN where N < 2);
            ``collisions``: int64 [..., W] colliding pairs per window;
            ``pairs``: int64 [W] ``N (N - 1) / 2`` (with ``start``: the pairs apart);
            ``num_windows``: int, windows with N >= 2 (with ``start``: with a pair apart).
    """
    if traj.dim() < 4 or traj.shape[-1] != 2 or tuple(valid.shape) != tuple(traj.shape[-4:-2]):
        raise ValueError(f"collision_rate: traj {tuple(traj.shape)} and valid {tuple(valid.shape)} do not match "
                         "(expected [..., W, A, F, 2] and [W, A])")
    W, A, F = traj.shape[-4:-1]
    lead = traj.shape[:-4]
    flat = traj.reshape(-1, W, A, F, 2)  # [L, W, A, F, 2]
    valid = valid.to(device=traj.device, dtype=torch.bool)
    thr = 2.0 * float(radius)
    # All valid pairs (w, i < j) as one flat list: [P] each.
    iu, ju = torch.triu_indices(A, A, 1, device=traj.device)  # [A(A-1)/2] each
    both = valid[:, iu] & valid[:, ju]  # [W, A(A-1)/2]
    if start is not None:
        if tuple(start.shape) != (W, A, 2):
            raise ValueError(f"collision_rate: start {tuple(start.shape)} does not match traj (expected [{W}, {A}, 2])")
        start = start.to(device=traj.device, dtype=traj.dtype)
        both = both & ((start[:, iu] - start[:, ju]).norm(dim=-1) >= thr)
    pairs = both.sum(-1)  # [W]
    pw, pk = both.nonzero(as_tuple=True)  # [P]
    pi, pj = iu[pk], ju[pk]
    coll = torch.zeros(flat.shape[0], W, dtype=torch.long, device=traj.device)  # [L, W]
    step = max(1, _CHUNK_ELEMS // max(1, flat.shape[0] * F * 2))
    for s in range(0, pw.numel(), step):  # chunks of pairs bound memory; each chunk is vectorised
        w, i, j = pw[s:s + step], pi[s:s + step], pj[s:s + step]
        dist = (flat[:, w, i] - flat[:, w, j]).norm(dim=-1)  # [L, p, F]
        hit = (dist < thr).any(-1).long()  # [L, p]
        coll.index_add_(1, w, hit)
    has = pairs > 0  # [W]
    per_window = torch.where(has, coll.double() / pairs.clamp(min=1).double(),
                             torch.full_like(coll, math.nan, dtype=torch.double))  # [L, W]
    rate = per_window[:, has].mean() if bool(has.any()) else torch.tensor(math.nan, dtype=torch.double)
    return {
        "rate": rate,
        "per_window": per_window.reshape(*lead, W),
        "collisions": coll.reshape(*lead, W),
        "pairs": pairs,
        "num_windows": int(has.sum()),
    }


# ----------------------------------------------------------------------------------------------------- calibration
LEVELS = (0.5, 0.8, 0.95)                       # headline nominal levels
GRID = tuple(np.round(np.arange(0.05, 0.96, 0.05), 2))  # the calibration curve's levels
LOG_PDF_FLOOR = -20.0                           # Trajectron++ log_pdf_lower_bound
RIDGE = 1e-6                                    # relative ridge on sample covariances (x trace / 2)
ABS_RIDGE = 1e-12                               # absolute floor, unit^2 (identical samples)


def _cov(x: np.ndarray) -> np.ndarray:
    """Unbiased covariance over axis -2 with a small ridge: [..., K, 2] -> [..., 2, 2]."""
    d = x - x.mean(-2, keepdims=True)
    c = np.einsum("...ki,...kj->...ij", d, d) / max(x.shape[-2] - 1, 1)
    tr = np.trace(c, axis1=-2, axis2=-1)[..., None, None] / 2
    return c + (RIDGE * tr + ABS_RIDGE) * np.eye(2)


def _mahalanobis2(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Squared Mahalanobis distance: x [..., M, 2], mean [..., 2], cov [..., 2, 2] -> [..., M]."""
    d = x - mean[..., None, :]
    sol = np.linalg.solve(cov[..., None, :, :], d[..., None])[..., 0]
    return (d * sol).sum(-1)


def gaussian_threshold(level, K: int | None) -> np.ndarray:
    """Squared-Mahalanobis radius of the central region of mass ``level`` of a 2-D Gaussian predictive.

    ``K`` samples estimate mean and covariance (Hotelling T^2 predictive region); ``K=None`` = known
    Gaussian (chi^2 with 2 dof: ``-2 ln(1 - level)``).
    """
    q = np.asarray(level, float)
    if K is None:
        return -2 * np.log1p(-q)
    if K < 3:
        raise ValueError(f"the Gaussian region needs K >= 3 samples, got {K}")
    return (K + 1) / K * (K - 1) * ((1 - q) ** (-2.0 / (K - 2)) - 1)


def central_region_coverage(samples, truth, levels=GRID, method: str = "gaussian", per_step: bool = False,
                            per_agent: bool = False):
    """Empirical coverage of central predictive regions of the positions.

    Args:
        samples: [N, K, F, 2] predicted positions (any unit); truth: [N, F, 2] in the same unit.
        levels: [L] nominal masses in (0, 1).
        method: ``"gaussian"`` (Hotelling region of a Gaussian fit, K >= 3) or ``"rank"`` (distribution-free
            rank of the truth among the pooled K + 1 points); see the module docstring.
        per_step: return [L, F] (per future step) instead of [L] (pooled over agents and steps).
        per_agent: return [L, N] (per agent, pooled over her steps; for paired comparisons).

    Returns:
        float array [L], [L, F] or [L, N]: the fraction of (agent, step) truths inside the region of each mass.
    """
    s = np.asarray(samples, float).transpose(0, 2, 1, 3)  # [N, F, K, 2]
    y = np.asarray(truth, float)  # [N, F, 2]
    lv = np.asarray(levels, float)
    K = s.shape[2]
    if method == "gaussian":
        d2 = _mahalanobis2(y[..., None, :], s.mean(-2), _cov(s))[..., 0]  # [N, F]
        inside = d2[None] <= gaussian_threshold(lv, K)[:, None, None]  # [L, N, F]
    elif method == "rank":
        if K < 3:  # K + 1 <= 3 points in 2-D all lie at one Mahalanobis distance from their mean
            raise ValueError(f"the rank region needs K >= 3 samples, got {K}")
        pool = np.concatenate([s, y[..., None, :]], -2)  # [N, F, K+1, 2]
        d2 = _mahalanobis2(pool, pool.mean(-2), _cov(pool))  # [N, F, K+1]
        below = (d2[..., :K] < d2[..., K:]).sum(-1) + 0.5 * (d2[..., :K] == d2[..., K:]).sum(-1)  # r - 1
        inside = np.clip(lv[:, None, None] * (K + 1) - below[None], 0, 1)  # [L, N, F]
    else:
        raise ValueError(f"unknown coverage method {method!r} (gaussian or rank)")
    if per_agent:
        return inside.mean(2)
    return inside.mean(1) if per_step else inside.mean((1, 2))


def kde_nll(samples, truth, log_pdf_floor: float = LOG_PDF_FLOOR) -> dict:
    """Sample-based NLL of the truth under a Gaussian KDE of the samples (Trajectron++, Scott's rule).

    Args:
        samples: [N, K, F, 2]; truth: [N, F, 2], one unit (densities are per unit^2).

    Returns:
        ``{"nll": float (mean over agents and steps), "per_step": [F], "per_agent": [N]}``, nats.
    """
    s = np.asarray(samples, float).transpose(0, 2, 1, 3)  # [N, F, K, 2]
    y = np.asarray(truth, float)
    K = s.shape[2]
    if K < 3:
        raise ValueError(f"the KDE NLL needs K >= 3 samples, got {K}")
    bw = K ** (-2.0 / (2 + 4))  # Scott's factor squared, d = 2
    cov = _cov(s) * bw  # [N, F, 2, 2]
    d2 = _mahalanobis2(s, y, cov)  # [N, F, K]: kernel centred on each sample, evaluated at the truth
    logdet = np.linalg.slogdet(cov)[1]  # [N, F]
    logk = -0.5 * d2 - np.log(2 * np.pi) - 0.5 * logdet[..., None]
    m = logk.max(-1, keepdims=True)
    logpdf = (m[..., 0] + np.log(np.exp(logk - m).sum(-1))) - np.log(K)  # [N, F]
    nll = -np.maximum(logpdf, log_pdf_floor)
    return {"nll": float(nll.mean()), "per_step": nll.mean(0), "per_agent": nll.mean(1)}


def calibration(samples, truth, levels=GRID) -> dict:
    """Coverage (both methods, where K allows) and KDE NLL: the numbers of ``index.md``."""
    K = np.asarray(samples).shape[1]
    out = {"K": int(K), "levels": [float(x) for x in levels]}
    if K >= 3:
        out["rank"] = central_region_coverage(samples, truth, levels, "rank").tolist()
        out["gaussian"] = central_region_coverage(samples, truth, levels, "gaussian").tolist()
        out["gaussian_per_step"] = central_region_coverage(samples, truth, levels, "gaussian", per_step=True)
        out.update({f"kde_{k}": v for k, v in kde_nll(samples, truth).items() if k != "per_agent"})
    return out


# ------------------------------------------------------------------------------------ a run


def per_step_oracle(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """At each step, the sample nearest the truth: [N, K, F, 2] -> [N, 1, F, 2]. An ORACLE (it reads the truth)."""
    d = np.linalg.norm(pred - gt[:, None], axis=-1)  # [N, K, F]
    k = d.argmin(1)  # [N, F]
    return np.take_along_axis(pred, k[:, None, :, None], 1)
