"""Speed and scale of BNSP-SFM against the hardware's floor and the reference code's figures.

``python -m benchmarks.speed [--budget full|quick|smoke] [--threads N] [--data eth_ucy:zara1]``
(``make bench-speed``) writes ``benchmarks/results/speed/speed.{json,md,png}``:

* **matmul**: this machine's float32 matrix-multiply rate (best of a few 2048^3 products) at the
  benchmark's thread count. It is the roofline every figure below is divided by.
* **floor**: floating-point operations the model needs, counted from the layer dims of the config (a
  multiply-add = 2 flops): per predicted agent-step the Goal Network (embed, LSTM, feature, goal encoder,
  decoder), the Collision Network's agent part (embed, LSTM, feature) plus its encoder+decoder per *real*
  neighbour pair, and the CVAE decoder (E4 + D6) with the residual; per rolled-out agent the history
  warm-up of both LSTMs (the Collision Network's once per agent: it sees only the history, the same in
  every sample; the Goal Network's per sample, since it sees the sample's goal). The pair count is measured on the data (an untimed counting pass). The floor
  time is ``flops / matmul rate``; every timing comes with ``time / floor``. Training's floor counts
  forward + backward as 3x the forward's flops.
* **predictive**: sampling the whole test split of ``--data`` (every rolled-out agent, K = 20, 12
  steps, oracle goals so that the goal sampler's cost is excluded; its cost is timed separately), as
  trajectories per second, for three configurations: ``full`` (three forces + residual CVAE),
  ``forces`` (three forces, no residual: the reference code's full-force pass) and ``goal_only`` (the
  Goal Network only: the reference code's goal-network-only pass). The networks have the paper's sizes and
  their initial (random) weights; the cost does not depend on the weights.
* **training**: phase-1 and phase-2 SVI steps (``Trace_ELBO``, ``ClippedAdam``) at several batch sizes, as
  agent-windows per second, with peak resident memory (each configuration in its own subprocess).
* **scaling**: the cost of one rollout step (the difference of a 12-step and a 2-step predictive pass,
  divided by 10, so the history warm-up cancels) against agents per window (10, 50, 200, 1000, with a
  dense crowd so that every agent has up to 25 neighbours) and against the neighbour cap (1, 5, 10, 25 at
  200 agents), plotted.

The reference code's figures (2 cores, float64, random weights; quoted from the issue that set the
targets, not measured here) are shown beside ours.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
import warnings
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.provenance import git_commit

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results" / "speed"
K = 20
# Reference code (authors' implementation) on a 2-core machine, float64, random weights, as stated in the
# issue that set these targets: trajectories (of 12 steps) per second and agent-windows per second.
REFERENCE = {"predictive_goal_only_traj_per_s": 3800.0, "predictive_forces_traj_per_s": 230.0,
             "train_goal_agent_windows_per_s": 1000.0, "train_forces_agent_windows_per_s": 180.0}
BUDGETS = {
    # test-window stride (1 = the whole split), timed repeats, training steps, batch sizes, scaling agents
    "full": dict(stride=1, repeats=1, train_steps=4, batch_sizes=(8, 16, 32), agents=(10, 50, 200, 1000)),
    "quick": dict(stride=8, repeats=1, train_steps=3, batch_sizes=(16,), agents=(10, 50, 200, 1000)),
    "smoke": dict(stride=100, repeats=1, train_steps=1, batch_sizes=(4,), agents=(10, 50)),
}
WORKER_TIMEOUT_S = 1800


# ------------------------------------------------------------------------------------------ flops
def mlp_macs(dims) -> int:
    return sum(a * b for a, b in zip(dims[:-1], dims[1:]))


def lstm_macs(inp: int, hid: int) -> int:
    return 4 * hid * (inp + hid)


def flop_model(cfg) -> dict:
    """Flops (2 per multiply-add) of the model's networks, from the dims of a :class:`BNSPConfig`."""
    g, c, v = cfg.goal_net, cfg.col_net, cfg.cvae
    gn_lstm = g.state_dim * g.embed_dim + lstm_macs(g.embed_dim, g.rnn_dim)
    cn_lstm = c.state_dim * c.embed_dim + lstm_macs(c.embed_dim, c.rnn_dim)
    gn_step = (gn_lstm + g.rnn_dim * g.feat_dim + mlp_macs((g.goal_input_dim, *g.goal_hidden, g.feat_dim))
               + mlp_macs((2 * g.feat_dim, *g.dec_hidden, 2)))
    cn_agent = cn_lstm + c.rnn_dim * c.feat_dim
    cn_pair = mlp_macs((c.neighbour_input_dim, *c.neighbour_hidden, c.feat_dim)) + mlp_macs((2 * c.feat_dim, *c.dec_hidden, 2))
    cvae_decode = (mlp_macs((2 * v.history_len + 2, *v.cond_hidden, v.feat_dim))
                   + mlp_macs((v.z_dim + v.feat_dim, *v.dec_hidden, 2)))
    cvae_encode = mlp_macs((2, *v.residual_hidden, v.feat_dim)) + mlp_macs((2 * v.feat_dim, *v.latent_hidden, 2 * v.z_dim))
    warm = cfg.history_steps - 2  # LSTM warm-up steps on the history (the guide's loop)
    f = {
        "goal_net_per_agent_step": 2 * gn_step,
        "collision_net_per_agent_step": 2 * cn_agent,
        "collision_net_per_pair_step": 2 * cn_pair,
        "cvae_decode_per_agent_step": 2 * cvae_decode,
        "cvae_encode_per_residual": 2 * cvae_encode,
        "warmup_goal_per_agent": 2 * warm * gn_lstm,
        "warmup_collision_per_agent": 2 * warm * cn_lstm,
    }
    return f


def predictive_flops(f: dict, config: str, agent_samples: int, pair_steps: float, steps: int,
                     samples: int = K) -> float:
    """Flops of a predictive pass: ``agent_samples`` = rolled agents x ``samples``, ``pair_steps`` = real
    (agent, neighbour, step, sample) pairs."""
    per_agent = f["goal_net_per_agent_step"] * steps + f["warmup_goal_per_agent"]
    if config in ("full", "forces"):
        per_agent += f["collision_net_per_agent_step"] * steps
    if config == "full":
        per_agent += f["cvae_decode_per_agent_step"] * steps
    total = agent_samples * per_agent
    if config in ("full", "forces"):
        # the Collision Network's warm-up sees only the history: once per agent, not per sample
        total += pair_steps * f["collision_net_per_pair_step"] + agent_samples / samples * f["warmup_collision_per_agent"]
    return float(total)


# ------------------------------------------------------------------------------------ one scene, end to end
def goal_sampler_macs(gcfg) -> dict:
    """Multiply-adds of the goal CVAE per agent: the history code (E_h and the neighbour encoder over M slots), the
    guide's encoder, and one decoded candidate (the c-part of its first layer is shared by an agent's candidates)."""
    M = gcfg.social_neighbours
    code = mlp_macs((2 * 7, *gcfg.hist_hidden, gcfg.feat_dim))
    if M > 0:
        code += M * mlp_macs((4, *gcfg.nbr_hidden)) + gcfg.nbr_hidden[-1] * gcfg.feat_dim
    h0 = gcfg.dec_hidden[0]
    return {"code": code, "posterior": mlp_macs((2 + gcfg.feat_dim, *gcfg.enc_hidden, 2 * gcfg.z_dim)),
            "code_proj": gcfg.feat_dim * h0, "candidate": gcfg.z_dim * h0 + mlp_macs((*gcfg.dec_hidden, 2))}


def end_to_end(run: Path, speed: dict, rate_1thread: float) -> dict:
    """The "one scene, end to end" row: each stage's wall seconds of a finished ``inference.svi`` run (its
    ``metrics.json["wall_s"]``) beside the floor of that stage's matrix products at the one-thread matmul rate.

    The flops are counted from the run's config, the phases' step counts in its checkpoints and its data: phase 0
    ``steps x members x batch x 3 x`` (the goal CVAE's forward, the history code twice: guide and model) plus the
    validations' candidates; phase 1 ``steps x`` the phase-1 step flops of this benchmark's batch-16 training row
    plus its validations (K = 5, oracle goals, no residual); phase 2 the teacher-forced residuals of the training
    split plus ``steps x`` the phase-2 step flops; the policy the latent-scale endpoints, the goal candidates of
    the validation subset and one forecast per searched gain; the test pass the residuals, the goal candidates and
    the K = 20 forecast of every rolled-out agent. Real neighbour pairs per agent-step are those this benchmark's
    predictive pass counted. The k-means/k-medians reduction is elementwise work and is not in any floor.
    """
    import torch

    from bnsp_pyro.data import load_split
    from bnsp_pyro.io import load_checkpoint
    from inference.config import from_dict
    from inference.forecast import seeded_windows
    from inference.phases import COLLISION_PHASE, test_split

    cfg = from_dict(json.loads((run / "config.json").read_text()), str(run / "config.json"))
    metrics = json.loads((run / "metrics.json").read_text())
    wall = metrics["wall_s"]
    f = speed["flops"]
    pairs = speed["predictive"]["configs"]["full"]["pairs_per_agent_step"]
    tr = next(t for t in speed["training"] if t["batch_size"] == DEFAULT_BATCH and t.get("processes", 1) == 1)
    rate2 = speed["matmul_gflops"] * 1e9  # the training row's floors are at that rate
    step1, step2 = tr["phase1"]["floor_s"] * rate2, tr["phase2"]["floor_s"] * rate2  # flops per SVI step
    splits = {s: load_split(cfg.data, s) for s in ("train", "val", "test")}
    steps = {p: s["step"] for p, s in load_checkpoint(run / "checkpoint.pt")["phases"].items()}
    steps["phase0"] = load_checkpoint(run / "goal_sampler.pt")["phases"]["phase0"]["step"]
    # Phase 1's two stages (Algorithm 1's order) each roll out both networks: every step is counted at the floor of
    # one phase-1 SVI step.
    steps["phase1"] += steps.pop(COLLISION_PHASE, 0)
    g = goal_sampler_macs(cfg.goal)
    S = max(int(cfg.goal.members), 1)
    K = cfg.test_samples

    def forecast_flops(w, k, config="full"):
        rolled = int(w.rolled.sum())
        return predictive_flops(f, config, rolled * k, pairs * rolled * k * 12, 12, samples=k)

    def teacher_forced(w):  # one step of the physics from every true state (phase 2's residuals)
        scored = int(w.scored.sum())
        return scored * 12 * (f["goal_net_per_agent_step"] + f["collision_net_per_agent_step"]
                              + pairs * f["collision_net_per_pair_step"])

    def candidates_flops(agents, n):
        return 2 * agents * (S * (g["code"] + g["code_proj"]) + n * g["candidate"])

    val_sub = seeded_windows(splits["val"], cfg.val_windows, cfg.seed)
    n_val = 1 + len(metrics["phase1"]["history"])  # validations of phase 1 (plus the best's)
    evals0 = max(cfg.phase0_steps // cfg.phase0_evals, 1)
    pol = cfg.policy_search
    pol_sub = seeded_windows(splits["val"], pol.val_windows, cfg.seed)
    test_w = test_split(cfg, type("D", (), {"test": splits["test"]})())
    flops = {
        "phase0": steps["phase0"] * S * cfg.phase0_batch_size * 3 * 2 * (2 * g["code"] + g["posterior"] + g["code_proj"]
                                                                          + g["candidate"])
                  + (steps["phase0"] // evals0) * candidates_flops(2000, 200),
        "phase1": steps["phase1"] * step1 + n_val * forecast_flops(val_sub, cfg.val_samples, "forces"),
        "phase2": teacher_forced(splits["train"]) + teacher_forced(val_sub) + steps["phase2"] * step2,
        "policy": len(pol.latent_scales) * candidates_flops(2000, 200)
                  + candidates_flops(int(pol_sub.rolled.sum()), pol.num_candidates)
                  + (len(pol.goal_gains) if len(pol.goal_gains) > 1 else 0) * forecast_flops(pol_sub, K),
        "test": teacher_forced(test_w) + candidates_flops(int(test_w.rolled.sum()), pol.num_candidates)
                + forecast_flops(test_w, K),
    }
    rows = {}
    for stage in ("load", "phase0", "phase1", "phase2", "policy", "test"):
        r = {"seconds": float(wall[stage])}
        if stage in flops:
            r.update(gflop=flops[stage] / 1e9, floor_s=flops[stage] / rate_1thread,
                     ratio_to_floor=float(wall[stage]) / (flops[stage] / rate_1thread))
        rows[stage] = r
    total_flops = sum(flops.values())
    return {"run": str(run), "data": cfg.data, "threads": 1, "matmul_gflops_1thread": rate_1thread / 1e9,
            "phase_steps": steps, "goal_members": S, "test_rolled_agents": int(test_w.rolled.sum()),
            "stages": rows, "total_s": float(metrics["wall_time_s"]),
            "total_floor_s": total_flops / rate_1thread,
            "total_ratio_to_floor": float(metrics["wall_time_s"]) / (total_flops / rate_1thread)}


def end_to_end_markdown(e: dict) -> list[str]:
    st = e["phase_steps"]
    lines = ["", f"## One scene, end to end ({e['data']}, `{e['run']}`)", "",
             f"Each stage of one `inference.svi` run (one torch thread; {e['goal_members']} goal sampler(s); SVI steps "
             f"run: phase 0 {st['phase0']}, phase 1 {st['phase1']}, phase 2 {st['phase2']}; {e['test_rolled_agents']} "
             f"rolled-out test agents), beside the floor of its matrix products at this machine's one-thread matmul "
             f"rate ({e['matmul_gflops_1thread']:.0f} GFLOP/s; counts in `benchmarks.speed.end_to_end`; the k-means "
             "reduction of the goal candidates is elementwise work, in no "
             "floor)." + (f" The rate was measured at a one-minute load average of {e['load_average_1min']:.1f} on "
                          f"{e['cores']} cores: with every core busy the one thread gets less than a core, the rate reads low "
                          "and the floors long." if "load_average_1min" in e else ""), "", "| stage | seconds | GFLOP | floor s | time / floor |", "|---|---|---|---|---|"]
    for stage, r in e["stages"].items():
        if "floor_s" in r:
            lines.append(f"| {stage} | {r['seconds']:.0f} | {r['gflop']:.0f} | {r['floor_s']:.0f} | "
                         f"{r['ratio_to_floor']:.1f} |")
        else:
            lines.append(f"| {stage} | {r['seconds']:.0f} | | | |")
    lines.append(f"| **all** | **{e['total_s']:.0f}** | | {e['total_floor_s']:.0f} | "
                 f"{e['total_ratio_to_floor']:.1f} |")
    return lines


# ------------------------------------------------------------------------------------------ helpers
def matmul_rate(n: int = 2048, reps: int = 5) -> float:
    """Best float32 ``n x n @ n x n`` rate, GFLOP/s, at torch's current thread count."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    best = math.inf
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _model_cfg(config: str):
    from models.bnsp import BNSPConfig

    if config == "goal_only":
        return BNSPConfig(use_collision=False, use_environment=False)
    return BNSPConfig()


class PairCounter:
    """Context manager counting real neighbour pairs (``nmask`` of valid agents) of every
    ``physics.neighbours`` call the model makes; untimed passes only."""

    def __init__(self):
        self.pairs = 0

    def __enter__(self):
        import models.bnsp as mb

        self._mod, self._orig = mb.physics, mb.physics.neighbours

        def counting(*a, **kw):
            idx, mask = self._orig(*a, **kw)
            self.pairs += int(mask.sum())
            return idx, mask

        self._mod.neighbours = counting
        return self

    def __exit__(self, *exc):
        self._mod.neighbours = self._orig


# ------------------------------------------------------------------------------------------ workers
def work_predictive(data: str, stride: int, repeats: int, seed: int) -> dict:
    import pyro
    import torch

    from bnsp_pyro.data import load_split
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.forecast import forecast
    from models.bnsp import BNSP

    win = load_split(data, "test")
    if stride > 1:
        win = win.index(torch.arange(0, len(win), stride))
    out = {"data": data, "split": "test", "windows": len(win), "rolled_agents": int(win.rolled.sum()),
           "scored_agents": int(win.scored.sum()), "K": K, "steps": 12, "configs": {}}
    rss0 = _maxrss_mib()
    for config in ("goal_only", "forces", "full"):
        cfg = _model_cfg(config)
        pyro.set_rng_seed(seed)
        model = BNSP(cfg)
        grid = grid_for_scenes(win.scenes, cfg.physics)
        residual = config == "full"
        # Untimed: real pairs per agent-step, counted on every ~40th window (a spread-out subset).
        sub = win.index(torch.arange(0, len(win), max(len(win) // 40, 1)))
        with PairCounter() as pc:
            forecast(model, sub, grid, K, residual=residual)
        pairs_per_agent_step = pc.pairs / max(int(sub.rolled.sum()) * K * 12, 1)
        times = []
        for _ in range(repeats):
            pyro.set_rng_seed(seed)
            t = time.perf_counter()
            forecast(model, win, grid, K, residual=residual)
            times.append(time.perf_counter() - t)
        s = min(times)
        agent_samples = out["rolled_agents"] * K
        out["configs"][config] = {"seconds": s, "traj_per_s": agent_samples / s,
                                  "pairs_per_agent_step": pairs_per_agent_step,
                                  "pair_steps": pairs_per_agent_step * agent_samples * 12,
                                  "use_collision": cfg.use_collision, "use_environment": cfg.use_environment,
                                  "residual": residual}
    # The goal sampler's cost, for completeness (the passes above use oracle goals).
    from inference.goals import model_goals
    from inference.policy import ForecastPolicy
    from models.goal_sampler import GoalSampler, GoalSamplerConfig

    sampler = GoalSampler(GoalSamplerConfig())
    gfn = model_goals(sampler, ForecastPolicy(), seed=seed)
    t = time.perf_counter()
    for s0 in range(0, len(win), 32):
        gfn(win.index(torch.arange(s0, min(s0 + 32, len(win)))), K)
    out["goal_sampler_seconds"] = time.perf_counter() - t
    out["maxrss_mib"] = {"after_load": rss0, "peak": _maxrss_mib()}
    return out


def work_training(data: str, batch_size: int, steps: int, seed: int) -> dict:
    """Phase-1 and phase-2 SVI step times at global batch ``batch_size``. Under ``torchrun`` (``RANK`` set)
    each process takes its shard of the same global batches and the gradients are averaged by DDP
    (:mod:`inference.distributed`); rank 0 reports (its step times include the gradient all-reduce)."""
    import pyro
    import torch
    from pyro.infer import SVI, Trace_ELBO

    from bnsp_pyro.data import load_split
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference import distributed
    from inference.config import TrainConfig
    from models.bnsp import BNSP, rollout_batch
    from models.residual import residual_guide, residual_model, teacher_forced

    warnings.filterwarnings("ignore", message=".*requires_grad=False.*")
    info = distributed.init("cpu") if "RANK" in os.environ else None
    tc = TrainConfig()
    win = load_split(data, "train")
    grid = grid_for_scenes(win.scenes, tc.model.physics)
    pyro.set_rng_seed(seed)
    model = BNSP(tc.model)
    perm = torch.randperm(len(win), generator=torch.Generator().manual_seed(seed)).repeat(1 + (steps + 1) * batch_size // len(win))
    global_idx = [perm[k * batch_size:(k + 1) * batch_size] for k in range(steps + 1)]
    batches = [win.index(i) for i in global_idx]  # global batches: the counts (and floors) are global
    local = batches if info is None else [win.index(distributed.shard(i)) for i in global_idx]
    rss0 = _maxrss_mib()
    out = {"data": data, "batch_size": batch_size, "steps": steps,
           "processes": 1 if info is None else info.world, "threads_per_process": torch.get_num_threads()}

    def make_svi(m, g, lr, groups):
        optim = pyro.optim.ClippedAdam({"lr": lr, "clip_norm": 10.0})
        if info is None:
            return SVI(m, g, optim, loss=Trace_ELBO())
        model.train_only(*groups)  # DDP registers every parameter this phase trains
        elbo = Trace_ELBO()
        return SVI(m, g, optim, loss=elbo.loss, loss_and_grads=distributed.ddp_loss_and_grads(model, m, g, elbo))

    def run(svi, items, groups, counter=None):
        times = []
        for k, item in enumerate(items):
            if groups:
                model.train_only(*groups[k % len(groups)])
            t = time.perf_counter()
            loss = svi.step(item)
            times.append(time.perf_counter() - t)
            if not math.isfinite(loss):
                raise FloatingPointError(f"{data}: non-finite ELBO")
        return times[1:]  # the first step warms up

    pyro.clear_param_store()
    svi1 = make_svi(model.model, model.guide, tc.lr_phase1, ("goal", "collision_env"))
    items = [rollout_batch(b, grid, num_windows=len(win)) for b in batches]
    with PairCounter() as pc:  # the guide and teacher forcing count; one extra untimed forward of the guide
        import pyro.poutine as poutine
        for it in items[1:]:  # global batches: the pair count is global
            poutine.trace(model.guide).get_trace(it)
    if info is not None:  # this rank's shards
        items = [rollout_batch(b, grid, num_windows=len(win)) for b in local]
    t1 = run(svi1, items, [("goal",), ("collision_env",)])
    rss1 = _maxrss_mib()
    rolled = sum(int(b.rolled.sum()) for b in batches[1:])
    scored = sum(int(b.scored.sum()) for b in batches[1:])
    slots = sum(b.rolled.numel() for b in batches[1:])
    res = [teacher_forced(model, b, grid) for b in local]
    pyro.clear_param_store()
    svi2 = make_svi(lambda d: residual_model(model, d), lambda d: residual_guide(model, d), tc.lr_phase2, ("cvae",))
    model.train_only("cvae")
    t2 = run(svi2, res, None)
    out.update({
        "rolled_agents_per_step": rolled / steps, "scored_agents_per_step": scored / steps,
        "agent_slots_per_step": slots / steps, "pairs_per_step": pc.pairs / steps,
        "phase1": {"step_s": sum(t1) / steps, "rolled_agents_per_s": rolled / sum(t1)},
        "phase2": {"step_s": sum(t2) / steps, "scored_agents_per_s": scored / sum(t2),
                   "residuals_per_s": scored * 12 / sum(t2)},
        "maxrss_mib": {"after_load": rss0, "after_phase1": rss1, "peak": _maxrss_mib()},
    })
    return out


def dense_crowd(num_agents: int, spacing_px: float = 18.0, seed: int = 0):
    """One window of ``num_agents`` walking right on a jittered square lattice (``spacing_px`` apart, so
    that everyone has many neighbours within 100 px), as :class:`SceneWindows` in pixels."""
    import torch

    from bnsp_pyro.data.batch import SceneInfo, SceneWindows
    from bnsp_pyro.data.transforms import Scale

    g = torch.Generator().manual_seed(seed)
    side = math.ceil(math.sqrt(num_agents))
    ij = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1).reshape(-1, 2)[:num_agents]
    start = ij.float() * spacing_px + torch.rand(num_agents, 2, generator=g) * 4.0
    vel = torch.tensor([40.0, 0.0]) + torch.randn(num_agents, 2, generator=g) * 5.0  # px/s
    t = torch.arange(20, dtype=torch.float32)[:, None, None] * 0.4
    pos = (start[None] + vel[None] * t).permute(1, 0, 2)[None]  # [1, A, 20, 2]
    A = num_agents
    scene = SceneInfo(name="dense_crowd", transform=Scale(1.0), unit="px", collision_radius=7.5)
    return SceneWindows(pos=pos, world=pos.clone(), mask=torch.ones(1, A, 20, dtype=torch.bool),
                        scored=torch.ones(1, A, dtype=torch.bool), rolled=torch.ones(1, A, dtype=torch.bool),
                        agent_id=torch.arange(A)[None], frames=torch.zeros(1, dtype=torch.long),
                        scene_idx=torch.zeros(1, dtype=torch.long), scenes=[scene])


def work_scaling(agents: list[int], caps: list[int], seed: int) -> dict:
    import pyro
    import torch

    from bnsp_pyro.obstacles import grid_for_scenes
    from models.bnsp import BNSP, BNSPConfig, rollout_batch, sample_posterior_predictive

    def step_cost(A: int, cap: int, samples: int = 1) -> dict:
        base = BNSPConfig()
        cfg_phys = dataclasses.replace(base.physics, max_neighbours=cap)
        win = dense_crowd(A, seed=seed)
        grid = grid_for_scenes(win.scenes, cfg_phys)
        res = {}
        for F in (2, 12):
            cfg = dataclasses.replace(base, physics=cfg_phys, future_steps=F)
            pyro.set_rng_seed(seed)
            m = BNSP(cfg)
            rb = rollout_batch(win, grid, observe_future=False)
            rb = rb.with_goal(rb.goal.expand(samples, *rb.goal.shape))
            sample_posterior_predictive(m, rb, residual=True, replay_model=False)  # warm-up
            reps = max(1, min(5, 2000 // A))
            best = math.inf
            for _ in range(reps):
                t = time.perf_counter()
                sample_posterior_predictive(m, rb, residual=True, replay_model=False)
                best = min(best, time.perf_counter() - t)
            res[F] = best
            if F == 12:
                with PairCounter() as pc:
                    sample_posterior_predictive(m, rb, residual=True, replay_model=False)
                res["pairs_per_agent_step"] = pc.pairs / (A * samples * 12)
        per_step = (res[12] - res[2]) / 10
        return {"agents": A, "max_neighbours": cap, "step_s": per_step, "agent_steps_per_s": A * samples / per_step,
                "pairs_per_agent_step": res["pairs_per_agent_step"], "pass12_s": res[12], "pass2_s": res[2]}

    out = {"by_agents": [step_cost(A, 25) for A in agents],
           "by_neighbours": [step_cost(200, c) for c in caps]}
    return out


# ------------------------------------------------------------------------------------------ driver
def _subprocess(args: list[str], threads: int, procs: int = 1) -> dict:
    """A worker in its own process at ``threads`` torch threads; with ``procs > 1``, ``procs`` one-thread
    processes under ``torchrun --standalone`` (rank 0 reports)."""
    if procs > 1:
        threads = 1
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(procs)]
    else:
        launch = [sys.executable]
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    cmd = [*launch, "-m", "benchmarks.speed", "--threads", str(threads), *args]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=WORKER_TIMEOUT_S)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RuntimeError(f"worker {' '.join(args)} ({procs} process(es)) failed: {last}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def analyse(res: dict) -> dict:
    """Attach floors and ratios (time / floor) to the raw timings."""
    rate = res["matmul_gflops"] * 1e9
    f = res["flops"]
    p = res["predictive"]
    for name, c in p["configs"].items():
        fl = predictive_flops(f, name, p["rolled_agents"] * K, c["pair_steps"], 12)
        c["flops"] = fl
        c["floor_s"] = fl / rate
        c["ratio_to_floor"] = c["seconds"] / c["floor_s"]
        c["flop_per_traj"] = fl / (p["rolled_agents"] * K)
    ref = REFERENCE
    p["vs_reference"] = {
        "forces_speedup": p["configs"]["forces"]["traj_per_s"] / ref["predictive_forces_traj_per_s"],
        "goal_only_speedup": p["configs"]["goal_only"]["traj_per_s"] / ref["predictive_goal_only_traj_per_s"],
        "full_speedup_vs_reference_forces": p["configs"]["full"]["traj_per_s"] / ref["predictive_forces_traj_per_s"],
    }
    for t in res["training"]:
        # phase-1 forward: GN + CN per agent-step over the 12 steps, warm-ups, pairs; x3 for backward.
        fwd = (t["rolled_agents_per_step"] * ((f["goal_net_per_agent_step"] + f["collision_net_per_agent_step"]) * 12
                                             + f["warmup_goal_per_agent"] + f["warmup_collision_per_agent"])
               + t["pairs_per_step"] * f["collision_net_per_pair_step"])
        t["phase1"]["floor_s"] = 3 * fwd / rate
        t["phase1"]["ratio_to_floor"] = t["phase1"]["step_s"] / t["phase1"]["floor_s"]
        fwd2 = t["scored_agents_per_step"] * 12 * (f["cvae_decode_per_agent_step"] + f["cvae_encode_per_residual"])
        t["phase2"]["floor_s"] = 3 * fwd2 / rate
        t["phase2"]["ratio_to_floor"] = t["phase2"]["step_s"] / t["phase2"]["floor_s"]
    res["targets"] = targets(res)
    return res


DEFAULT_BATCH = 16  # TrainConfig.batch_size


def targets(res: dict) -> list[dict]:
    """The issue's speed targets, each with the measured value and whether it holds."""
    p = res["predictive"]["configs"]
    out = [
        {"target": "full predictive pass within 2.5x of its floor", "value": p["full"]["ratio_to_floor"],
         "holds": p["full"]["ratio_to_floor"] <= 2.5},
        {"target": "forces (no residual) >= 10x the reference full-force pass (230 traj/s)",
         "value": p["forces"]["traj_per_s"] / REFERENCE["predictive_forces_traj_per_s"],
         "holds": p["forces"]["traj_per_s"] >= 10 * REFERENCE["predictive_forces_traj_per_s"]},
        {"target": "goal network only > the reference's 3,800 traj/s", "value": p["goal_only"]["traj_per_s"],
         "holds": p["goal_only"]["traj_per_s"] > REFERENCE["predictive_goal_only_traj_per_s"]},
    ]
    for t in res["training"]:
        if t["batch_size"] != DEFAULT_BATCH or "floor_s" not in t["phase1"]:
            continue
        how = (f"{t['threads_per_process']} thread(s)" if t["processes"] == 1
               else f"data-parallel, {t['processes']} processes x {t['threads_per_process']} thread")
        r = t["phase1"]["ratio_to_floor"]
        out.append({"target": f"phase-1 training (batch {DEFAULT_BATCH}, {how}) within 4x of its floor", "value": r,
                    "holds": r <= 4.0})
    return out


def markdown(res: dict) -> str:
    p = res["predictive"]
    m = res["machine"]
    lines = [
        "# Speed (`benchmarks/speed.py`)", "",
        f"Commit `{res['commit']}`, {res['date']}, command `{res['command']}`, budget `{res['budget']}`, "
        f"wall {res['wall_s']:.0f} s.",
        f"Machine: {m['nproc']} cores, torch {m['torch']}, {m['threads']} torch thread(s), load average "
        f"{m['loadavg_start']:.2f} at start and {m['loadavg_end']:.2f} at the end (other jobs on the machine "
        "make every timing slower, not faster).",
        f"Matrix-multiply rate at {m['threads']} thread(s): **{res['matmul_gflops']:.0f} GFLOP/s** (float32, "
        f"2048^3, best of 5, measured at the start and at the end: {res['matmul_gflops_start_end'][0]:.0f} and "
        f"{res['matmul_gflops_start_end'][1]:.0f}; the larger is used). Floors are flops / this rate.", "",
        "## Flops the model needs (from the config's layer dims; 1 multiply-add = 2 flops)", "",
        "| part | MFLOP |", "|---|---|",
    ]
    for k, v in res["flops"].items():
        lines.append(f"| {k.replace('_', ' ')} | {v / 1e6:.3f} |")
    lines += [
        "", f"## Predictive sampling: {p['data']} test, {p['windows']} windows, {p['rolled_agents']} rolled-out agents "
        f"({p['scored_agents']} scored), K = {K}, 12 steps, oracle goals (goal sampler timed apart: "
        f"{p['goal_sampler_seconds']:.1f} s for K = {K} goals of every agent)", "",
        "| configuration | seconds | trajectories/s | real pairs per agent-step | GFLOP | floor s | time / floor | "
        "reference code traj/s | speed-up |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    refmap = {"goal_only": REFERENCE["predictive_goal_only_traj_per_s"], "forces": REFERENCE["predictive_forces_traj_per_s"],
              "full": None}
    for name, c in p["configs"].items():
        ref = refmap[name]
        lines.append(f"| {name} | {c['seconds']:.1f} | {c['traj_per_s']:.0f} | {c['pairs_per_agent_step']:.2f} | "
                     f"{c['flops'] / 1e9:.0f} | {c['floor_s']:.1f} | {c['ratio_to_floor']:.2f} | "
                     f"{ref if ref else '(none: no residual there)'} | "
                     f"{c['traj_per_s'] / ref if ref else c['traj_per_s'] / REFERENCE['predictive_forces_traj_per_s']:.1f}x |")
    lines += ["", "`goal_only` = Goal Network only (no collision or environment term, no residual); `forces` = the three "
              "forces, no residual (the reference code's full-force pass); `full` = forces + residual CVAE (its speed-up "
              "is against the reference full-force pass, which has no residual).",
              f"Peak resident memory of the predictive worker: {p['maxrss_mib']['peak']:.0f} MiB.", "",
              "## Training (agent-windows per second; floor = 3 x forward flops / matmul rate)", "",
              "| data | batch | processes x threads | rolled agents/step | phase 1 s/step | phase 1 rolled agents/s | "
              "time / floor | phase 2 s/step | phase 2 scored agents/s | time / floor | peak MiB (one process) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in res["training"]:
        pt = f"{t['processes']} x {t['threads_per_process']}"
        lines.append(f"| {t['data']} | {t['batch_size']} | {pt} | {t['rolled_agents_per_step']:.0f} | {t['phase1']['step_s']:.3f} | "
                     f"{t['phase1']['rolled_agents_per_s']:.0f} | {t['phase1']['ratio_to_floor']:.2f} | "
                     f"{t['phase2']['step_s']:.3f} | {t['phase2']['scored_agents_per_s']:.0f} | "
                     f"{t['phase2']['ratio_to_floor']:.2f} | {t['maxrss_mib']['peak']:.0f} |")
    lines += ["", f"Reference code training: {REFERENCE['train_goal_agent_windows_per_s']:.0f} (goal network) and "
              f"{REFERENCE['train_forces_agent_windows_per_s']:.0f} (forces) agent-windows/s. A `2 x 1` row is "
              "data-parallel training (`torchrun --nproc_per_node 2 -m inference.svi --distributed`: each process one "
              "torch thread and half of each global batch, gradients averaged by DDP over gloo); its floor is the same "
              "global batch's flops over the same matrix-multiply rate as every other row.", "",
              "## One rollout step (full model, K = 1), dense crowd", "",
              "| agents | neighbour cap | real pairs per agent | ms per step | agent-steps/s |", "|---|---|---|---|---|"]
    for r in res["scaling"]["by_agents"] + res["scaling"]["by_neighbours"]:
        lines.append(f"| {r['agents']} | {r['max_neighbours']} | {r['pairs_per_agent_step']:.1f} | {r['step_s'] * 1e3:.1f} | "
                     f"{r['agent_steps_per_s']:.0f} |")
    lines += ["", "![scaling](speed.png)", "", "## The issue's targets", "", "| target | measured | holds |", "|---|---|---|"]
    for t in res["targets"]:
        lines.append(f"| {t['target']} | {t['value']:.2f} | {'yes' if t['holds'] else '**no**'} |")
    if res.get("end_to_end"):
        lines += end_to_end_markdown(res["end_to_end"])
    lines.append("")
    return "\n".join(lines)


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ba = res["scaling"]["by_agents"]
    ax[0].loglog([r["agents"] for r in ba], [r["step_s"] * 1e3 for r in ba], "o-", label="measured")
    a0 = ba[0]
    xs = [r["agents"] for r in ba]
    ax[0].loglog(xs, [a0["step_s"] * 1e3 * x / a0["agents"] for x in xs], "k--", lw=0.8, label="linear in agents")
    ax[0].set(xlabel="agents in the window", ylabel="ms per rollout step", title="one step vs agents (cap 25)")
    ax[0].legend()
    bn = res["scaling"]["by_neighbours"]
    ax[1].plot([r["max_neighbours"] for r in bn], [r["step_s"] * 1e3 for r in bn], "o-")
    ax[1].set(xlabel="neighbour cap", ylabel="ms per rollout step", title="one step vs neighbours (200 agents)")
    p = res["predictive"]["configs"]
    names = list(p)
    ax[2].bar(names, [p[n]["traj_per_s"] for n in names], label="measured")
    ax[2].bar(names, [p[n]["traj_per_s"] * p[n]["ratio_to_floor"] for n in names], fill=False, edgecolor="k",
              label="floor (matmul rate)")
    refs = [REFERENCE["predictive_goal_only_traj_per_s"], REFERENCE["predictive_forces_traj_per_s"], float("nan")]
    ax[2].plot(names, refs, "r*", ms=12, label="reference code (quoted)")
    ax[2].set_yscale("log")
    ax[2].set(ylabel="trajectories / s (K=20, 12 steps)", title=f"predictive, {res['predictive']['data']} test")
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.speed", description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=sorted(BUDGETS), default="full")
    ap.add_argument("--data", default="eth_ucy:zara1", help="data spec of the predictive and training figures")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ddp-procs", type=int, default=None,
                    help="also time data-parallel training at batch 16 with this many 1-thread processes under "
                         "torchrun (default: --threads when it is > 1; 0 = off)")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder for speed.json, speed.md, speed.png")
    ap.add_argument("--end-to-end", type=Path, default=None, metavar="RUN",
                    help="only add the 'one scene, end to end' row: the stage seconds of the finished default-budget "
                         "inference.svi run RUN (e.g. runs/accuracy/zara1) beside their flop floors, into the "
                         "existing speed.json and speed.md")
    ap.add_argument("--worker", choices=["predictive", "training", "scaling", "matmul"], help=argparse.SUPPRESS)
    ap.add_argument("--arg", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    import torch

    from bnsp_pyro.runtime import tune_allocator

    torch.set_num_threads(args.threads)
    tune_allocator()
    b = BUDGETS[args.budget]
    if args.worker:
        r = {"matmul": lambda: {"gflops": matmul_rate()},
             "predictive": lambda: work_predictive(args.data, b["stride"], b["repeats"], args.seed),
             "training": lambda: work_training(args.data, args.arg, b["train_steps"], args.seed),
             "scaling": lambda: work_scaling(list(b["agents"]), [1, 5, 10, 25], args.seed)}[args.worker]()
        if os.environ.get("RANK", "0") == "0":  # under torchrun, rank 0 reports
            print(json.dumps(r))
        return r

    from models.bnsp import BNSPConfig

    if args.end_to_end is not None:
        return add_end_to_end(args)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    common = ["--budget", args.budget, "--data", args.data, "--seed", str(args.seed)]
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    if load0 > 0.5:
        log(f"[speed] warning: load average {load0:.2f} before starting: other jobs share the cores, timings will be "
            "slow (with more threads than idle cores, much slower)")
    log(f"[speed] matmul rate at {args.threads} thread(s) ...")
    gflops = _subprocess(["--worker", "matmul", *common], args.threads)["gflops"]
    log(f"[speed] {gflops:.0f} GFLOP/s; predictive pass on {args.data} test (budget {args.budget}) ...")
    pred = _subprocess(["--worker", "predictive", *common], args.threads)
    training = []
    for bs in b["batch_sizes"]:
        log(f"[speed] training, batch {bs} ...")
        training.append(_subprocess(["--worker", "training", "--arg", str(bs), *common], args.threads))
    procs = (args.threads if args.threads > 1 else 0) if args.ddp_procs is None else args.ddp_procs
    if procs > 1:
        bs = DEFAULT_BATCH if DEFAULT_BATCH in b["batch_sizes"] else b["batch_sizes"][0]
        log(f"[speed] training, batch {bs}, data-parallel: {procs} processes x 1 thread (torchrun, gloo) ...")
        training.append(_subprocess(["--worker", "training", "--arg", str(bs), *common], 1, procs))
    log("[speed] rollout-step scaling ...")
    scaling = _subprocess(["--worker", "scaling", *common], args.threads)
    gflops_end = _subprocess(["--worker", "matmul", *common], args.threads)["gflops"]
    log(f"[speed] matmul rate again at the end: {gflops_end:.0f} GFLOP/s (floors use the larger of the two)")
    res = {
        "benchmark": "speed", "commit": git_commit(), "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": "python -m benchmarks.speed " + " ".join(argv if argv is not None else sys.argv[1:]),
        "budget": args.budget,
        "machine": {"nproc": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "torch": torch.__version__, "threads": args.threads, "loadavg_start": load0,
                    "loadavg_end": os.getloadavg()[0]},
        "matmul_gflops": max(gflops, gflops_end), "matmul_gflops_start_end": [gflops, gflops_end], "flops": flop_model(BNSPConfig()), "reference_code_quoted": REFERENCE,
        "predictive": pred, "training": training, "scaling": scaling, "wall_s": time.perf_counter() - t0,
    }
    res = analyse(res)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "speed.json").write_text(json.dumps(res, indent=2) + "\n")
    figure(res, args.out / "speed.png")
    md = markdown(res)
    (args.out / "speed.md").write_text(md)
    print(md)
    print(f"wrote {args.out / 'speed.json'}, {args.out / 'speed.md'}, {args.out / 'speed.png'} ({res['wall_s']:.0f} s)")
    return res


def add_end_to_end(args) -> dict:
    """``--end-to-end RUN``: the end-to-end row of a finished run, merged into the existing ``speed.json``/``.md``."""
    from bnsp_pyro.errors import DataError

    run = args.end_to_end
    for name in ("config.json", "metrics.json", "checkpoint.pt", "goal_sampler.pt"):
        if not (run / name).exists():
            raise DataError(f"{run / name}: missing: --end-to-end needs a finished inference.svi run with a goal sampler")
    path = args.out / "speed.json"
    if not path.exists():
        raise DataError(f"{path}: missing: run python -m benchmarks.speed first (the row reuses its flop counts)")
    res = json.loads(path.read_text())
    load = os.getloadavg()[0]  # the rate is only a floor's yardstick if the cores were free when it was measured
    rate = _subprocess(["--worker", "matmul", "--budget", "smoke"], 1)["gflops"] * 1e9
    res["end_to_end"] = end_to_end(run, res, rate)
    res["end_to_end"].update(load_average_1min=load, cores=os.cpu_count())
    res["end_to_end"]["command"] = "python -m benchmarks.speed --end-to-end " + str(run)
    path.write_text(json.dumps(res, indent=2) + "\n")
    md = markdown(res)
    (args.out / "speed.md").write_text(md)
    print("\n".join(end_to_end_markdown(res["end_to_end"])))
    print(f"wrote {path}, {args.out / 'speed.md'}")
    return res


if __name__ == "__main__":
    from bnsp_pyro.errors import DataError as _DataError

    try:
        main()
    except _DataError as err:
        sys.exit(f"error: {err}")
