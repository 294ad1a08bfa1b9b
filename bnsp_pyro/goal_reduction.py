"""Goal reduction: from each agent's candidate goals to the K goals of a forecast, and their joint order.

A forecast needs K goals per agent. The goal sampler draws many candidates per agent (and member of its seed
ensemble); :func:`kmeans` reduces them to K centres, which cover the modes far better than K raw draws for best-of-K
metrics (Y-net's test-time sampling, SocialVAE's FPC). k-means minimises the summed *squared* distance to the
candidates, while best-of-K FDE averages the plain distance, which the k-medians iterations minimise.

Sample k of a scene rolls every agent out with its own k-th goal, so the order of each agent's K goals decides which
goals meet in one joint scene sample. :func:`order_by_bearing` sorts them by bearing in the agent's heading frame,
so that co-walkers fan out in parallel; :func:`decollide` then permutes them to lower the conflicts of the joint
samples' straight paths (:func:`path_conflict`). Neither changes any agent's own best-of-K or sample-mean metric,
only the joint samples, which the collision rate measures.

Which of these a forecast uses is the forecast policy's choice (``inference.policy.ForecastPolicy``); the fixed
sizes of the steps are the constants below. Tensor code only.
"""
from __future__ import annotations

import torch
from torch import Tensor

from bnsp_pyro.data.batch import F_FUT
from bnsp_pyro.goal_features import draw, nearest_agents

REDUCERS = ("kmeans", "kmedians")
KMEANS_ITERS = 10  # Lloyd iterations after the k-means++ initialisation
# Weiszfeld k-medians iterations after the k-means ones (the "kmedians" reducer). 20, not 40, since 2026-12-22:
# validation endpoint FDE (3000 pooled candidates, 2000 agents) moved by 0.0002-0.0005 m on zara1, eth, univ and
# SDD at 30% less reduction time (docs/measurements/kmedians_iterations.json)
KMEDIANS_ITERS = 20
DECOLLIDE_PX = 20.0  # px: two straight paths closer than this conflict (0.4 m at ETH/UCY's ~50 px/m)
DECOLLIDE_NEIGHBOURS = 8  # agents each agent's paths are checked against (nearest at the last observed frame)
DECOLLIDE_ITERS = 50  # most swap iterations of the decollide search


def reduce_candidates(candidates: Tensor, k: int, reducer: str, generator: torch.Generator | None = None) -> Tensor:
    """``candidates`` [B, N, D] -> [B, k, D] centres by ``reducer``: ``"kmeans"`` (:data:`KMEANS_ITERS` Lloyd
    iterations) or ``"kmedians"`` (then :data:`KMEDIANS_ITERS` k-medians iterations)."""
    if reducer not in REDUCERS:
        raise ValueError(f"reducer must be one of {REDUCERS}, got {reducer!r}")
    return kmeans(candidates, k, KMEANS_ITERS, generator, KMEDIANS_ITERS if reducer == "kmedians" else 0)


def order_by_bearing(goals: Tensor, origin: Tensor, R: Tensor) -> Tensor:
    """Sort each agent's goals by bearing in its heading frame: ascending angle from the heading, (-pi, pi].

    Args:
        goals: [B, K, 2] px.
        origin: [B, 2] px; R: [B, 2, 2] (:func:`bnsp_pyro.goal_features.heading_frame`).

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


def decollide(goals: Tensor, last: Tensor, valid: Tensor, pair_px: float = DECOLLIDE_PX,
              m: int = DECOLLIDE_NEIGHBOURS, iters: int = DECOLLIDE_ITERS,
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


def kmeans(x: Tensor, k: int, iters: int = KMEANS_ITERS, generator: torch.Generator | None = None,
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
    c = x[rows, draw(torch.randint, N, (B,), generator=generator, device=dev)]  # [B, D]
    centres = [c]
    d2 = (x - c[:, None]).pow(2).sum(-1)  # [B, N] squared distance to the nearest centre
    for _ in range(1, k):  # k-means++: each next centre with probability ~ d2 (loop over k, not agents)
        cum = (d2 + 1e-12).cumsum(-1)  # all-equal candidates still give a valid distribution
        u = draw(torch.rand, (B, 1), generator=generator, device=dev) * cum[:, -1:]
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

