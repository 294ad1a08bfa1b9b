"""Scratch: how much the per-step k_goal variation moves one step of the recovery crowd, against the 1 px scale.

Usage (from the repository root, at the commit that added it): python docs/measurements/recovery_guide/gmag.py
"""
import torch, pyro
from pyro import poutine
from benchmarks.recovery import recovery_split, destination_batch
from models.bnsp import BNSP
from inference.config import TrainConfig
torch.manual_seed(0); pyro.set_rng_seed(0)
win, rec, grid = recovery_split("train")
sub = win.index(torch.arange(128))
b = destination_batch(sub, rec, grid, num_windows=len(win), one_step=True)
m = BNSP(TrainConfig().model)
r = {}
with torch.no_grad():
    poutine.trace(m.guide).get_trace(b, record=r)
g = torch.stack([fg / kg[..., None] for fg, kg in zip(r["F_goal"], r["k_goal"])], -2)  # [W, A, F, 2] px/s
mag = g.norm(dim=-1)[b.future_mask]
dt = 0.4
print("scored agent-steps", mag.numel())
print("|g| px/s quantiles 10/50/90/99:", [round(float(x), 2) for x in torch.quantile(mag, torch.tensor([.1, .5, .9, .99]))])
# a k_goal sd of 0.15 1/s moves the step's position by 0.15 |g| dt^2 px
mv = 0.15 * mag * dt ** 2
print("position shift of one sd of k_goal (px) 10/50/90/99:", [round(float(x), 3) for x in torch.quantile(mv, torch.tensor([.1, .5, .9, .99]))])
print("fraction of agent-steps where it exceeds the 1 px scale:", float((mv > 1).float().mean()))
