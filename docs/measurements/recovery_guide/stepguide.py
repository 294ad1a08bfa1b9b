"""Scratch: the recovery fit with a guide whose q(k_goal_t) is the exact conditional posterior given the observed
step (one-step likelihood, training only), everything else the product's.

Usage (from the repository root, at the commit that added it): python docs/measurements/recovery_guide/stepguide.py STEPS OUT_DIR
"""
import inspect, json, sys, textwrap, time
from pathlib import Path
import torch, pyro
import pyro.distributions as dist
import models.bnsp as mb
import benchmarks.recovery as R

src = textwrap.dedent(inspect.getsource(mb.BNSP._rollout_steps))
lines = src.splitlines(keepends=True)
drop = [i for i, l in enumerate(lines) if "k_goal = pyro.sample(S.step_site(S.K_GOAL, t)" in l or l.strip() == "f_goal = k_goal * gdir"]
assert len(drop) == 2, drop
src = "".join(l for i, l in enumerate(lines) if i not in drop)
anchor = "        force = physics.clamp_force(f_goal + f_col + f_env, pc.max_force)\n"
ind = [l for l in src.splitlines() if "force = physics.clamp_force(" in l][0]
pad = ind[:len(ind) - len(ind.lstrip())]
new = textwrap.indent(textwrap.dedent("""
if is_guide and batch.forced is not None and getattr(self, "_cond", None) is not None:
    m0, s0 = self.goal_law()
    y = (batch.forced[..., t - 1, :] - p - v * pc.dt) / pc.dt ** 2 - f_col - f_env
    sF2 = (self.log_sigma_obs[t - 1].exp() / pc.dt ** 2) ** 2
    prec = 1 / s0 ** 2 + gdir.square().sum(-1, keepdim=True) / sF2
    mu = (m0 / s0 ** 2 + (gdir * y).sum(-1, keepdim=True) / sF2) / prec
    c = (self._cond[..., t - 1] & valid)[..., None]
    d_goal = dist.Normal(torch.where(c, mu, m0.expand_as(mu)), torch.where(c, prec.rsqrt(), s0.expand_as(mu)))
k_goal = pyro.sample(S.step_site(S.K_GOAL, t), d_goal.mask(agent_mask))
f_goal = k_goal * gdir
"""), pad)
src = src.replace(ind + "\n", new + ind + "\n", 1)
ns = dict(vars(mb))
exec(compile(src, "stepguide_rollout", "exec"), ns)


class StepGuideBNSP(mb.BNSP):
    _rollout_steps = ns["_rollout_steps"]

    def guide(self, batch, residual=False, latent_scale=1.0, record=None):
        self._cond = batch.future_mask
        try:
            return super().guide(batch, residual, latent_scale, record)
        finally:
            self._cond = None


if __name__ == "__main__":
    steps, out = int(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    R.BNSP = StepGuideBNSP
    from inference.config import TrainConfig
    res = R.fit_recovery(steps, out=out, progress=False, tc=TrainConfig(lr_goal_offset=0.01))
    m = res["_model"]
    from benchmarks.recovery import population_laws, recovery_split, destination_batch
    from pyro import poutine
    win, rec, grid = recovery_split("train")
    sub = win.index(torch.arange(128))
    pyro.set_rng_seed(8)
    b = destination_batch(sub, rec, grid, num_windows=len(win), one_step=True)
    with torch.no_grad():
        tr = poutine.trace(m.guide).get_trace(b)
    locs = torch.stack([tr.nodes[f"k_goal_{t}"]["fn"].base_dist.loc[..., 0] for t in range(1, 13)], -1)[b.future_mask]
    colm = torch.cat([tr.nodes[f"k_col_{t}"]["fn"].base_dist.mean[tr.nodes[f"k_col_{t}"]["fn"]._mask] for t in range(1, 13)])
    summary = {"q_k_env": [float(m.mu_env), float(m.sigma_env)], "population": population_laws(m),
               "step_guide_k_goal_mean_sd": [float(locs.mean()), float(locs.std())],
               "col_guide_mean": float(colm.mean()), "truth": res["truth"],
               "history": [{k: h[k] for k in ("step", "mu_env", "sigma_env") if k in h} for h in res["history"]],
               "wall_s": res["wall_time_s"]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
