"""Worker of ``tests/test_distributed.py``, run alone or under ``torchrun``: BNSP phase 1 on a synthetic
slice with every latent at its guide mean (so that the result is a deterministic function of the global
batches). ``python tests/ddp_worker.py OUT``: the gradient of the first global batch (through
:func:`inference.distributed.ddp_loss_and_grads` when distributed), then ``STEPS`` alternating SVI steps
of :func:`inference.fit.fit`; rank 0 saves ``{"grads", "losses", "params"}`` to ``OUT``."""
from __future__ import annotations

import os
import sys

import pyro
import torch
from pyro.infer import Trace_ELBO
from pyro.poutine.messenger import Messenger

from bnsp_pyro.data.synthetic import synthetic_split
from bnsp_pyro.obstacles import grid_for_scenes
from inference import distributed
from inference.config import TrainConfig
from inference.fit import Checkpoint, PhaseSpec, fit
from inference.phases import _batcher
from models.bnsp import BNSP, rollout_batch

STEPS = 4


class AtMean(Messenger):
    """Every unobserved sample site takes its distribution's mean (reparameterised: gradients flow)."""

    def _pyro_sample(self, msg):
        fn = msg["fn"]
        if not msg["is_observed"] and msg["value"] is None and not type(fn).__name__.startswith("_Subsample"):
            msg["value"] = fn.mean


def main(out: str) -> None:
    if "RANK" in os.environ:
        distributed.init("cpu")
    torch.set_num_threads(1)
    pyro.set_rng_seed(0)
    win = synthetic_split("train").index(torch.arange(32))
    model = BNSP()
    grid = grid_for_scenes(win.scenes, model.cfg.physics)
    cfg = TrainConfig(batch_size=8, seed=0)
    batches = _batcher(win, cfg, "cpu", lambda w: rollout_batch(w, grid, num_windows=len(win)))
    guide = AtMean()(model.guide)

    # 1. the gradient of the first global batch
    model.train_only("goal", "collision_env")
    elbo = Trace_ELBO()
    if distributed.current() is None:
        elbo.differentiable_loss(model.model, guide, batches(0)).backward()
    else:
        distributed.ddp_loss_and_grads(model, model.model, guide, elbo)(None, None, batches(0))
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    for p in model.parameters():
        p.grad = None

    # 2. alternating SVI steps through fit (Algorithm 1)
    spec = PhaseSpec("phase1", model.model, guide, [("goal",), ("collision_env",)], 1e-3, batches,
                     lambda: {"score": 0.0}, num_steps=STEPS, eval_every=1, checkpoint_every=2, select_best=False,
                     lr_overrides={"env_loc": 0.05, "log_sigma_env": 0.05})
    st = fit(model, spec, Checkpoint(out + ".ckpt", model), model.train_only, log=lambda *a: None, progress=False)
    if distributed.is_main():
        torch.save({"grads": grads, "losses": [h["loss"] for h in st["history"]],
                    "params": {k: v.detach().clone() for k, v in model.state_dict().items()},
                    "world": 1 if distributed.current() is None else distributed.current().world}, out)
    distributed.shutdown()


if __name__ == "__main__":
    main(sys.argv[1])
