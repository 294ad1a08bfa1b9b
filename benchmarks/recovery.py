"""Parameter recovery: fit phase 1 on a crowd simulated with known coefficient distributions.

``python -m benchmarks.recovery [--steps N] [--likelihood L] [--fixed-priors] [--out DIR]`` (``make bench-recovery``)
simulates :data:`bnsp_pyro.data.synthetic.RECOVERY` (the BNSP story itself, with the model's own goal form and no
noise but the per-step coefficients'; ``k_goal ~ N(0.85, 0.15)`` against the prior ``N(1.12, 0.13)``, ``k_env`` = 0.17
m^2/s^2 against ``N(0.10, 0.016)``, and ``k_col`` lognormal with mean 2 and sd 0.8 m/s^2 against the prior's lognormal
of mean 1 and sd 0.5), trains phase 1 (the alternation, :func:`inference.fit.fit`; the last parameters are kept, no
model selection: recovery asks where training converges) with the simulator's destinations and arrival steps as
goals, and checks the issue's criteria. The model is the product's (``TrainConfig``'s defaults: the one-step
likelihood and learned population laws) unless ``--likelihood`` (``phase1_likelihood``) or ``--fixed-priors``
(``BNSPConfig.learn_population`` off, the paper's priors) change it.

**Partly met** (``docs/measurements/recovery_likelihood/``; 1600 steps, the default): ``k_goal`` is recovered (0.790
against 0.847, draws 0.63-0.95; its learned population law N(0.787, 0.098)) and the truth of ``k_col`` lies inside
the guide's draws (0.78-2.39), though their mean is low (1.44 against 1.96); ``q(k_env)`` misses its truth
(0.1626 ± 0.0032 against 0.17 m^2/s^2). At 400 steps the fit had not converged (k_goal 0.863, k_col's draws
1.22-1.79, below its truth). Under the paper's fixed priors nothing leaves its prior (1.09, 1.00, 0.210): every
step's coefficient is its own latent, seen by one step's data, which carry about as much information as the prior.
The guide is not what misses ``k_env`` (``docs/measurements/recovery_guide/``): a ``q(k_goal_t)`` that is the exact
conditional given the observed step leaves it at 0.1623, since one sd of the per-step ``k_goal`` moves a step by
0.016 px (median) under the 1 px observation scale. ``q(k_env)`` is a mean-field Normal beside point-estimated
population laws, too narrow for the trade-off between them.
The criteria:

* the central 90% interval of the learned ``q(k_env)`` holds the true ``k_env``;
* the central 90% of the guide's ``k_goal`` and ``k_col`` draws (one per agent-step / neighbour pair-step) hold
  the simulated means;
* the mean of the guide's ``k_goal`` means, over scored agents and all 12 future steps, is within 15% of
  the simulated mean (the mean over steps 1-9, each followed by at least 4 observed positions, is
  reported beside it: the last steps' coefficients are seen by few positions, where the prior weighs most).

Writes ``recovery.json`` and ``recovery.png`` (``q(k_env)`` against prior and truth; learned ``k_goal``
against the truth, per step; learned ``k_col`` against the truth; the learned population laws where there are
any) to ``--out`` (default ``benchmarks/results/recovery``).
"""
from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyro
import torch
from pyro import poutine

from bnsp_pyro import physics
from bnsp_pyro.data.batch import H_OBS
from bnsp_pyro.data.synthetic import RECOVERY, destination_goals, simulate, simulate_record, split_config
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.nets import k_col_law, k_col_moments, underlying_normal
from bnsp_pyro.obstacles import grid_for_scenes
from inference.config import TrainConfig
from inference.fit import Checkpoint, PhaseSpec, fit
from inference.phases import PHASE1_LIKELIHOODS, one_step_at, phase1_lr_overrides
from models import sites as S
from models.bnsp import BNSP, rollout_batch, sample_posterior_predictive

Z90 = 1.6448536269514722
INFORMED_STEPS = 9  # future steps 1..9 of 12 are followed by at least 4 observed positions


def recovery_split(split: str, sim=RECOVERY):
    """(windows, simulation record, obstacle grid) of one split of the recovery crowd."""
    cfg = split_config(split, sim)
    tracks, info = simulate(cfg, split)
    win = make_windows(tracks, info)
    return win, simulate_record(cfg), grid_for_scenes(win.scenes, TrainConfig().model.physics)


def destination_batch(win, rec, grid, observe_future=True, num_windows=None, goal_samples: int | None = None,
                      one_step: bool = False):
    """:func:`models.bnsp.rollout_batch` with the simulator's destinations and arrival steps as goals."""
    goal, steps = destination_goals(win, rec)
    if goal_samples is not None:
        goal = goal.expand(goal_samples, *goal.shape)
    return rollout_batch(win, grid, goal=goal, observe_future=observe_future, num_windows=num_windows,
                         one_step=one_step).with_goal(goal, steps)


def k_goal_means(tr, num_steps: int) -> torch.Tensor:
    """The guide's ``k_goal`` means of every agent and future step in a guide trace, [W, A, F]."""
    return torch.stack([tr.nodes[S.step_site(S.K_GOAL, t)]["fn"].base_dist.loc[..., 0]
                        for t in range(1, num_steps + 1)], -1)


def fit_recovery(steps: int = 400, batch_size: int = 16, seed: int = 0, out: Path | None = None,
                 val_windows: int = 32, eval_every: int | None = None, progress: bool = True, log=print,
                 sim=RECOVERY, tc: TrainConfig = TrainConfig(lr_goal_offset=0.01), final_lr_ratio: float = 1.0) -> dict:
    """Train phase 1 on the recovery crowd and return the criteria and the learned quantities."""
    t0 = time.time()
    pyro.set_rng_seed(seed)
    train, rec_tr, grid_tr = recovery_split("train", sim)
    val, rec_va, grid_va = recovery_split("val", sim)
    val = val.index(torch.randperm(len(val), generator=torch.Generator().manual_seed(seed))[:val_windows].sort().values)
    log(f"recovery crowd: train {train.summary()}; validation subset {val.summary()}")
    model = BNSP(tc.model)

    def batches(step):
        per_epoch = max(len(train) // batch_size, 1)
        epoch, k = divmod(step, per_epoch)
        perm = torch.randperm(len(train), generator=torch.Generator().manual_seed(seed * 100003 + epoch))
        return destination_batch(train.index(perm[k * batch_size:(k + 1) * batch_size]), rec_tr, grid_tr,
                                 num_windows=len(train), one_step=one_step_at(tc, step))

    def validate():
        rb = destination_batch(val, rec_va, grid_va, observe_future=False, goal_samples=4)
        px = sample_posterior_predictive(model, rb, residual=False, replay_model=False)  # [K, W, A, F, 2]
        err = (px - val.pos[None, :, :, H_OBS:]).norm(dim=-1).mean(-1)  # [K, W, A]
        ade = float(err.min(0).values[val.scored].mean())
        tr = poutine.trace(model.guide).get_trace(destination_batch(val, rec_va, grid_va, num_windows=len(val)))
        kg = k_goal_means(tr, model.cfg.future_steps)[val.scored].mean()
        return {"score": ade, "val_ade_px": ade, "mu_env": float(model.mu_env), "sigma_env": float(model.sigma_env),
                "k_goal_mean_val": float(kg)}

    ckpt = Checkpoint(Path(out) / "recovery_checkpoint.pt", model) if out is not None else _NoCkpt(model)
    spec = PhaseSpec("phase1", model.model, model.guide, [("goal",), ("collision_env",)], tc.lr_phase1, batches,
                     validate, steps, alternate_every=tc.alternate_every, eval_every=eval_every or max(steps // 8, 1),
                     checkpoint_every=max(steps // 4, 1), patience=10 ** 6, select_best=False,
                     final_lr_ratio=final_lr_ratio,
                     lr_overrides=phase1_lr_overrides(model, tc))
    st = fit(model, spec, ckpt, model.train_only, log=log, progress=progress)
    model.train_only()
    return {**summarise(model, train, rec_tr, grid_tr, sim.k_env), "simulated_k_col_family": sim.k_col_family,
            "steps": st["step"], "best_step": st["best_step"],
            "history": st["history"], "train_windows": len(train), "wall_time_s": time.time() - t0, "_model": model}


class _NoCkpt(Checkpoint):
    """A checkpoint that is never written (tests)."""

    def __init__(self, module):
        self.module, self.state, self.path = module, {"phases": {}, "extra": {}}, None

    def save(self, name, phase_state):
        self.state["phases"][name] = phase_state


@torch.no_grad()
def summarise(model: BNSP, win, rec, grid, k_env_true: float, num_windows: int = 128, seed: int = 8) -> dict:
    """Learned ``q(k_env)`` and the guide's ``k_goal`` / ``k_col`` means against the simulation's truth."""
    mu, sd = float(model.mu_env), float(model.sigma_env)
    sub = win.index(torch.arange(min(num_windows, len(win))))
    pyro.set_rng_seed(seed)
    tr = poutine.trace(model.guide).get_trace(destination_batch(sub, rec, grid, num_windows=len(win)))
    F = model.cfg.future_steps
    scored = k_goal_means(tr, F)[sub.scored]  # [n, F]
    col = [tr.nodes[S.step_site(S.K_COL, t)] for t in range(1, F + 1)]
    masks = [n["fn"]._mask for n in col]  # each step's real pairs
    normal = [underlying_normal(n["fn"]) for n in col]  # log k_col's Normal where the law is lognormal
    lognormal = bool(normal) and normal[0][1]
    col_means = torch.cat([n["fn"].base_dist.mean[m] for n, m in zip(col, masks)]) if col else torch.zeros(0)
    col_locs = torch.cat([d.loc[m] for (d, _), m in zip(normal, masks)]) if col else torch.zeros(0)
    col_scales = torch.cat([d.scale[m] for (d, _), m in zip(normal, masks)]) if col else torch.zeros(0)
    goal_nodes = [tr.nodes[S.step_site(S.K_GOAL, t)]["fn"].base_dist for t in range(1, F + 1)]
    goal_sds = torch.stack([d.scale[..., 0] for d in goal_nodes], -1)[sub.scored]  # [n, F]
    g = torch.Generator().manual_seed(seed)

    def interval90(loc, scale, log=False):  # central 90% of the guide's draws pooled over agent-steps (one each)
        draws = loc + scale * torch.randn(loc.shape, generator=g)
        draws = draws.exp() if log else draws
        return [float(x) for x in torch.quantile(draws.flatten(), torch.tensor([0.05, 0.95]))]
    true_kg = float(rec.k_goal.mean())
    learned_informed = float(scored[:, :INFORMED_STEPS].mean())
    learned_all = float(scored.mean())
    k_env = float(k_env_true)
    lo, hi = mu - Z90 * sd, mu + Z90 * sd
    true_kc = float(rec.k_col.mean()) if rec.k_col.size else math.nan
    kg90 = interval90(scored, goal_sds)
    kc90 = interval90(col_locs, col_scales, lognormal) if col_means.numel() else [math.nan, math.nan]
    kc = float(col_means.mean()) if col_means.numel() else math.nan
    return {
        "truth": {"k_goal_mean": true_kg, "k_goal_sd": float(rec.k_goal.std()), "k_env": k_env,
                  "k_col_mean": true_kc, "k_col_sd": float(rec.k_col.std()) if rec.k_col.size else math.nan},
        "prior": {"k_goal": [model.cfg.priors.k_goal_mean, model.cfg.priors.k_goal_sd],
                  "k_col": [model.cfg.priors.k_col_mean, model.cfg.priors.k_col_sd],
                  "k_col_family": model.cfg.priors.k_col_family,
                  "k_env": [model.cfg.priors.k_env_mean, model.cfg.priors.k_env_sd]},
        "q_k_env": {"mean": mu, "sd": sd, "interval90": [lo, hi]},
        "k_env_unit": physics.k_env_unit(model.cfg.physics),
        "k_env_in_interval90": bool(lo <= k_env <= hi),
        "k_goal_learned_mean_steps_1_to_9": learned_informed,
        "k_goal_learned_mean_all_steps": learned_all,
        "k_goal_learned_mean_per_step": scored.mean(0).tolist(),
        "k_goal_relative_error": abs(learned_all - true_kg) / true_kg,
        "k_goal_within_15pct": bool(abs(learned_all - true_kg) <= 0.15 * true_kg),
        "k_goal_interval90": kg90,
        "k_goal_in_interval90": bool(kg90[0] <= true_kg <= kg90[1]),
        "k_col_learned_mean": kc,
        "k_col_interval90": kc90,
        "k_col_in_interval90": bool(kc90[0] <= true_kc <= kc90[1]),
        "k_col_relative_error": abs(kc - true_kc) / true_kc if true_kc else math.nan,
        "population": population_laws(model),
        "_k_goal_locs": scored.flatten().numpy(),
        "_k_col_locs": col_means.numpy(),
    }


def population_laws(model: BNSP) -> dict | None:
    """The learned population laws (``learn_population``) as (mean, sd) of k_goal (1/s) and k_col (m/s^2), else None."""
    if not model.cfg.learn_population:
        return None
    gm, gs = (float(x.detach()) for x in model.goal_law())
    loc, scale = (float(x.detach()) for x in model.col_law())
    return {"k_goal": [gm, gs], "k_col": list(k_col_moments(loc, scale, model.cfg.priors.k_col_family))}


def figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 5, figsize=(25, 4.2), constrained_layout=True)
    q, pr, tru = res["q_k_env"], res["prior"], res["truth"]
    pad = 0.1 * abs(tru["k_env"])
    lo_x = min(pr["k_env"][0] - 4 * pr["k_env"][1], q["mean"] - 5 * q["sd"], tru["k_env"] - pad)
    hi_x = max(pr["k_env"][0] + 4 * pr["k_env"][1], q["mean"] + 5 * q["sd"], tru["k_env"] + pad)
    unit = res.get("k_env_unit", "px^2/s^2").replace("^2", "$^2$")
    x = np.linspace(lo_x, hi_x, 600)
    gauss = lambda x, m, s: np.exp(-0.5 * ((x - m) / s) ** 2) / (s * math.sqrt(2 * math.pi))  # noqa: E731
    ax[0].plot(x, gauss(x, *pr["k_env"]), color="grey", ls="--", label=f"prior N({pr['k_env'][0]:.3g}, {pr['k_env'][1]:.2g})")
    ax[0].plot(x, gauss(x, q["mean"], q["sd"]), color="C0", label=f"q(k_env) N({q['mean']:.3g}, {q['sd']:.2g})")
    ax[0].axvspan(*q["interval90"], color="C0", alpha=0.15, label="q central 90%")
    ax[0].axvline(tru["k_env"], color="k", label=f"truth {tru['k_env']:.3g}")
    ax[0].set(xlabel=f"k_env ({unit})", ylabel="density", title="Environment coefficient")
    ax[0].legend(fontsize=8)
    locs = res["_k_goal_locs"]
    xs = np.linspace(0.2, 1.8, 400)
    ax[1].hist(locs, bins=60, range=(0.2, 1.8), density=True, color="C0", alpha=0.5, label="guide means (agent-steps)")
    ax[1].plot(xs, gauss(xs, tru["k_goal_mean"], tru["k_goal_sd"]), color="k",
               label=f"simulated N({tru['k_goal_mean']:.2f}, {tru['k_goal_sd']:.2f})")
    ax[1].plot(xs, gauss(xs, *pr["k_goal"]), color="grey", ls="--",
               label=f"prior N({pr['k_goal'][0]:.2f}, {pr['k_goal'][1]:.2f})")
    pop = res.get("population")
    if pop:
        ax[1].plot(xs, gauss(xs, *pop["k_goal"]), color="C3",
                   label=f"learned population law N({pop['k_goal'][0]:.2f}, {pop['k_goal'][1]:.2f})")
    ax[1].set(xlabel="k_goal (1/s)", ylabel="density", title="Goal coefficient: learned vs simulated")
    ax[1].legend(fontsize=8)
    per = res["k_goal_learned_mean_per_step"]
    steps = np.arange(1, len(per) + 1)
    ax[2].plot(steps, per, "o-", label="mean guide k_goal")
    ax[2].axhline(tru["k_goal_mean"], color="k", label="simulated mean")
    ax[2].axhspan(0.85 * tru["k_goal_mean"], 1.15 * tru["k_goal_mean"], color="k", alpha=0.08, label="within 15%")
    ax[2].axhline(pr["k_goal"][0], color="grey", ls="--", label="prior mean")
    ax[2].set(xlabel="future step t", ylabel="k_goal (1/s)", title="Learned k_goal per future step")
    ax[2].legend(fontsize=8)
    hist = [h for h in res.get("history", []) if "mu_env" in h]
    if hist:
        st = np.array([h["step"] for h in hist])
        mu = np.array([h["mu_env"] for h in hist])
        sd = np.array([h["sigma_env"] for h in hist])
        ax[3].plot(st, mu, "o-", color="C0", label="q(k_env) mean, 90% band")
        ax[3].fill_between(st, mu - Z90 * sd, mu + Z90 * sd, color="C0", alpha=0.15)
        ax[3].axhline(tru["k_env"], color="C0", ls=":", label="k_env truth")
        ax[3].set(xlabel="phase-1 SVI step", ylabel=f"k_env ({unit})", title="Training trajectory")
        tw = ax[3].twinx()
        tw.plot(st, [h["k_goal_mean_val"] for h in hist], "s-", color="C3", label="mean k_goal (validation)")
        tw.axhline(tru["k_goal_mean"], color="C3", ls=":", label="k_goal simulated mean")
        kv = [h["k_goal_mean_val"] for h in hist] + [tru["k_goal_mean"], pr["k_goal"][0]]
        tw.axhline(pr["k_goal"][0], color="C3", ls="--", alpha=0.5, label="k_goal prior mean")
        tw.set_ylim(min(kv) - 0.1, max(kv) + 0.25)
        tw.set_ylabel("k_goal (1/s)", color="C3")
        h1, l1 = ax[3].get_legend_handles_labels()
        h2, l2 = tw.get_legend_handles_labels()
        ax[3].legend(h1 + h2, l1 + l2, fontsize=7, loc="upper left", ncol=2)
    kc = res.get("_k_col_locs")
    if kc is not None and len(kc):
        pk = res["prior"]["k_col"]
        lo_c = min(pk[0] - 4 * pk[1], tru["k_col_mean"] - 4 * tru["k_col_sd"], float(np.quantile(kc, 0.005)))
        hi_c = max(pk[0] + 4 * pk[1], tru["k_col_mean"] + 4 * tru["k_col_sd"], float(np.quantile(kc, 0.995)))
        xc = np.linspace(lo_c, hi_c, 400)
        ax[4].hist(kc, bins=60, range=(lo_c, hi_c), density=True, color="C1", alpha=0.5,
                   label="guide means (pair-steps)")
        fam = res["prior"].get("k_col_family", "normal")

        def law_pdf(mean, sd, family):
            loc, scale = k_col_law(mean, sd, family)
            pos = np.maximum(xc, 1e-12)
            return gauss(np.log(pos), loc, scale) / pos * (xc > 0) if family == "lognormal" else gauss(xc, loc, scale)
        sim_fam = res.get("simulated_k_col_family", "normal")
        ax[4].plot(xc, law_pdf(tru["k_col_mean"], tru["k_col_sd"], sim_fam), color="k",
                   label=f"simulated {sim_fam}, mean {tru['k_col_mean']:.2g}, sd {tru['k_col_sd']:.2g}")
        ax[4].plot(xc, law_pdf(pk[0], pk[1], fam), color="grey", ls="--", label=f"prior {fam}, mean {pk[0]:.2g}, sd {pk[1]:.2g}")
        if pop:
            ax[4].plot(xc, law_pdf(*pop["k_col"], fam), color="C3",
                       label=f"learned population law, mean {pop['k_col'][0]:.2g}, sd {pop['k_col'][1]:.2g}")
        ax[4].axvspan(*res["k_col_interval90"], color="C1", alpha=0.12, label="guide draws, central 90%")
        ax[4].set(xlabel="k_col (m/s$^2$)", ylabel="density", title="Collision coefficient: learned vs simulated")
        ax[4].legend(fontsize=8)
    else:
        ax[4].set_axis_off()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# The criteria are checked at the default: 400 steps had not converged (the validation mean of k_goal still fell, 0.85
# at 400 -> 0.78 at 800, flat after; benchmarks/results/recovery/recovery.json "history"), 1600 is twice that.
STEPS_BY_BUDGET = {"default": 1600, "demo": 200, "quick": 60}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.recovery", description=__doc__.split("\n")[0])
    ap.add_argument("--budget", choices=list(STEPS_BY_BUDGET), default="default",
                    help="named budget: phase-1 SVI steps " + ", ".join(f"{k} {v}" for k, v in STEPS_BY_BUDGET.items()))
    ap.add_argument("--steps", type=int, default=None, help="phase-1 SVI steps (overrides --budget)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--likelihood", choices=PHASE1_LIKELIHOODS, default=TrainConfig.phase1_likelihood,
                    help="phase-1 likelihood (TrainConfig.phase1_likelihood; default the product's)")
    ap.add_argument("--fixed-priors", action="store_true",
                    help="keep the paper's fixed priors (BNSPConfig.learn_population off; the product learns them)")
    ap.add_argument("--out", default="benchmarks/results/recovery")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if args.steps is None:
        args.steps = STEPS_BY_BUDGET[args.budget]
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "recovery_checkpoint.pt").unlink(missing_ok=True)
    tc = TrainConfig(lr_goal_offset=0.01)
    tc = replace(tc, phase1_likelihood=args.likelihood,
                 model=replace(tc.model, learn_population=tc.model.learn_population and not args.fixed_priors))
    res = fit_recovery(args.steps, args.batch_size, args.seed, out=out, progress=not args.no_progress, tc=tc)
    figure(res, out / "recovery.png")
    (out / "recovery_checkpoint.pt").unlink(missing_ok=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    public = {k: v for k, v in res.items() if not k.startswith("_")}
    flags = f" --likelihood {args.likelihood}" + (" --fixed-priors" if args.fixed_priors else "")
    public.update(command=f"python -m benchmarks.recovery --steps {args.steps} --batch-size {args.batch_size} "
                          f"--seed {args.seed}{flags}", commit=commit, simulator=_sim_dict(),
                  phase1_likelihood=tc.phase1_likelihood, learn_population=tc.model.learn_population)
    (out / "recovery.json").write_text(json.dumps(public, indent=2))
    q = res["q_k_env"]
    print(f"q(k_env) = N({q['mean']:.4g}, {q['sd']:.3g}), 90% [{q['interval90'][0]:.4g}, {q['interval90'][1]:.4g}] "
          f"{res['k_env_unit']}, truth {res['truth']['k_env']:.4g}: {'inside' if res['k_env_in_interval90'] else 'OUTSIDE'}")
    print(f"k_goal: learned mean (all steps) {res['k_goal_learned_mean_all_steps']:.3f}, steps 1-{INFORMED_STEPS} "
          f"{res['k_goal_learned_mean_steps_1_to_9']:.3f}, simulated {res['truth']['k_goal_mean']:.3f} "
          f"({100 * res['k_goal_relative_error']:.1f}% off)")
    print(f"k_col: learned mean {res['k_col_learned_mean']:.2f}, 90% of the guide's draws "
          f"[{res['k_col_interval90'][0]:.2f}, {res['k_col_interval90'][1]:.2f}], simulated mean "
          f"{res['truth']['k_col_mean']:.2f}: {'inside' if res['k_col_in_interval90'] else 'OUTSIDE'}")
    if res["population"]:
        pop = res["population"]
        print(f"learned population laws: k_goal N({pop['k_goal'][0]:.3f}, {pop['k_goal'][1]:.3f}) 1/s, k_col mean "
              f"{pop['k_col'][0]:.2f} sd {pop['k_col'][1]:.2f} m/s^2")
    print(f"wrote {out / 'recovery.json'}, {out / 'recovery.png'}")
    return public


def _sim_dict() -> dict:
    import dataclasses

    d = dataclasses.asdict(RECOVERY)
    d.pop("physics")
    return d


if __name__ == "__main__":
    main()
