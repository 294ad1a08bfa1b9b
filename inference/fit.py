"""One training loop for every phase (STYLE: "a phase is a choice of model, guide and which
parameters train").

``fit`` runs ``pyro.infer.SVI`` steps with a progress bar when stderr is a terminal (ELBO and the latest
validation metrics; in a log file or pipe, one status line per validation and at least every
``STATUS_EVERY_S`` seconds instead), evaluates on the **validation** split every ``eval_every`` steps,
keeps the best parameters by the validation score, stops early after ``patience`` evaluations without
improvement, and writes an atomic checkpoint (temporary file + ``os.replace``) every ``checkpoint_every``
steps and at the end, from which ``resume`` continues exactly: parameters, optimiser moments, step
counter, best-so-far, RNG states. The checkpoint holds tensors and plain data only and is read with
``weights_only=True`` (:mod:`bnsp_pyro.io`).
"""
from __future__ import annotations

import copy
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pyro
import torch
from pyro.infer import SVI, Trace_ELBO

from bnsp_pyro.errors import DataError
from bnsp_pyro.io import load_checkpoint, progress_bar, save_atomic  # noqa: F401 (save_atomic: re-exported)
from inference import distributed

warnings.filterwarnings("ignore", message=".*was not registered in the param store because requires_grad=False.*")

STATUS_EVERY_S = 60.0  # without a progress bar, the longest silence between two status lines of a phase


@dataclass
class PhaseSpec:
    """What one phase trains.

    Attributes:
        name: ``phase1`` / ``phase2`` (checkpoint key).
        model, guide: Pyro callables taking one batch.
        groups: parameter groups trained, cycled every ``alternate_every`` steps, e.g.
            ``[("goal",), ("collision_env",)]`` for Algorithm 1's alternation.
        lr: Adam learning rate.
        lr_overrides: ``{parameter name: lr}`` for parameters that need their own rate (names as in
            ``module.named_parameters()``, e.g. ``env_loc``: one global scalar whose gradient is as
            consistent as a network's but which must travel several prior standard deviations).
        batches: ``batches(step) -> batch`` (deterministic in ``step`` so that resuming replays the order).
        validate: ``validate() -> dict`` with a ``score`` (lower is better) and printable metrics.
    """

    name: str
    model: Callable
    guide: Callable
    groups: list
    lr: float
    batches: Callable
    validate: Callable
    num_steps: int
    alternate_every: int = 1
    eval_every: int = 50
    checkpoint_every: int = 25
    patience: int = 5
    clip_norm: float = 10.0
    lr_overrides: dict = field(default_factory=dict)
    select_best: bool = True  # keep the best validation state (False: the last, e.g. for parameter recovery)
    final_lr_ratio: float = 1.0  # lr decays by final_lr_ratio^(1/num_steps) per update of a parameter (alternating
                                 # groups update each parameter on every other step, so they end at sqrt of it)
    history: list = field(default_factory=list)


class Checkpoint:
    """The run's ``checkpoint.pt``: ``{"phase": ..., "phases": {name: state}, "model": state_dict, ...}``."""

    def __init__(self, path: Path, module: torch.nn.Module, extra: dict | None = None):
        self.path = Path(path)
        self.module = module
        self.state = {"phases": {}, "extra": extra or {}}
        if self.path.exists():
            self.state = load_checkpoint(self.path)  # weights_only=True; DataError naming the file
            if not isinstance(self.state.get("model"), dict) or not isinstance(self.state.get("phases"), dict):
                raise DataError(f"{self.path}: not a bnsp-pyro training checkpoint (it has no 'model' and "
                                f"'phases' entries)")
            self.state.setdefault("extra", {})
            try:
                self.module.load_state_dict(self.state["model"])
            except RuntimeError as err:  # another model's or an older version's parameters
                lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
                detail = " ".join(lines[1:] or lines)
                detail = detail if len(detail) <= 300 else detail[:297] + "..."
                raise DataError(f"{self.path}: its model parameters do not fit this model (written by another "
                                f"configuration or an older bnsp-pyro version?): {detail}") from None

    def phase_state(self, name: str) -> dict | None:
        return self.state["phases"].get(name)

    def save(self, name: str, phase_state: dict) -> None:
        self.state["phases"][name] = phase_state
        self.state["model"] = self.module.state_dict()
        if distributed.is_main():  # one writer when data-parallel (every rank holds the same state)
            save_atomic(self.state, self.path)


def fit(module, spec: PhaseSpec, ckpt: Checkpoint, set_groups: Callable, log: Callable = print,
        progress: bool = True) -> dict:
    """Train one phase with SVI + Trace_ELBO; returns the phase's final state dict.

    Args:
        module: the ``nn.Module`` whose parameters train (``state_dict`` is checkpointed).
        spec: the phase.
        ckpt: the run's checkpoint (resumes from ``ckpt.phase_state(spec.name)`` when present).
        set_groups: ``set_groups(*groups)`` freezes everything else.
        log: where the one-line messages go (``print``).
        progress: draw a progress bar when stderr is a terminal; without one (``progress=False`` or
            stderr a file or pipe), ``log`` gets a one-line status at each validation instead, e.g.
            ``[phase1] step 50/200 elbo 1.234e+04 val_ade 0.310 (12 s)``.
    """
    pyro.clear_param_store()
    dist_info = distributed.current()
    if dist_info is not None and not dist_info.is_main:
        log, progress = (lambda *a, **k: None), False

    def optim_args(module_name: str, param_name: str) -> dict:
        lrd = spec.final_lr_ratio ** (1.0 / max(spec.num_steps, 1))  # ClippedAdam: lr * lrd^step
        return {"lr": spec.lr_overrides.get(param_name, spec.lr), "clip_norm": spec.clip_norm, "lrd": lrd}

    optim = pyro.optim.ClippedAdam(optim_args)
    elbo = Trace_ELBO()
    if dist_info is None:
        svi = SVI(spec.model, spec.guide, optim, loss=elbo)
    else:
        # DDP registers the parameters that require grad when it is built: all of this phase's groups.
        set_groups(*sorted({g for gs in spec.groups for g in gs}))
        # (SVI ignores loss_and_grads when given an ELBO object, hence its bound ``loss`` method.)
        svi = SVI(spec.model, spec.guide, optim, loss=elbo.loss,
                  loss_and_grads=distributed.ddp_loss_and_grads(module, spec.model, spec.guide, elbo))
    st = ckpt.phase_state(spec.name)
    if st is not None and st.get("done"):
        # The checkpoint's model already holds this phase's best parameters (later phases start from them).
        log(f"[{spec.name}] already finished at step {st['step']} (best step {st['best_step']}); skipping")
        return st
    if st is None:
        st = {"step": 0, "best_score": float("inf"), "best_step": 0, "best_model": copy.deepcopy(module.state_dict()),
              "bad_evals": 0, "history": [], "done": False, "elapsed_s": 0.0}
    else:
        log(f"[{spec.name}] resuming at step {st['step']} (best validation score {st['best_score']:.4g} "
            f"at step {st['best_step']})")
        optim.set_state(st["optim"])
        ranks = st.get("rng_torch_ranks")
        if dist_info is not None and ranks is not None and len(ranks) == dist_info.world:
            torch.set_rng_state(ranks[dist_info.rank])
        else:
            torch.set_rng_state(st["rng_torch"])
    t0 = time.time() - st["elapsed_s"]
    last_val = st["history"][-1] if st["history"] else {}
    bar = progress_bar(total=spec.num_steps, initial=st["step"], desc=spec.name, progress=progress,
                       dynamic_ncols=True)
    last_status = time.time()

    def status(loss: float) -> None:  # one line for logs that are not a terminal (no bar there)
        nonlocal last_status
        vals = " ".join(f"{k} {v:.3f}" for k, v in last_val.items() if k.startswith("val_") and isinstance(v, float))
        log(f"[{spec.name}] step {st['step']}/{spec.num_steps} elbo {loss:.4g}" + (f" {vals}" if vals else "")
            + f" ({time.time() - t0:.0f} s)")
        last_status = time.time()

    def snapshot(done: bool) -> dict:
        st.update(optim=optim.get_state(), rng_torch=torch.get_rng_state(), elapsed_s=time.time() - t0, done=done)
        if dist_info is not None:
            st["rng_torch_ranks"] = distributed.all_gather(torch.get_rng_state())
        return st

    stop = False
    while st["step"] < spec.num_steps and not stop:
        step = st["step"]
        groups = spec.groups[(step // spec.alternate_every) % len(spec.groups)]
        set_groups(*groups)
        loss = svi.step(spec.batches(step))
        st["step"] = step = step + 1
        val = None
        if not torch.isfinite(torch.tensor(loss)):
            raise FloatingPointError(f"[{spec.name}] ELBO loss is {loss} at step {step}: lower the learning rate")
        bad = next((n for n, p in module.named_parameters() if p.requires_grad and not torch.isfinite(p).all()), None)
        if bad is not None:  # a non-finite gradient passed the clipping: stop before it reaches a checkpoint
            raise FloatingPointError(f"[{spec.name}] parameter {bad} became non-finite at SVI step {step} (loss "
                                     f"{loss:.4g}), stopped before it was checkpointed: lower the learning rate or "
                                     f"check the data for degenerate tracks")
        if step % spec.eval_every == 0 or step == spec.num_steps:
            if distributed.is_main():  # rank 0 validates; every rank takes the same decisions from its score
                with torch.no_grad():
                    val = spec.validate()
            val, spec.num_steps = distributed.broadcast((val, spec.num_steps))
            val = {"step": step, "loss": float(loss), **val}
            st["history"].append(val)
            last_val = val
            if val["score"] < st["best_score"] or not spec.select_best:
                st.update(best_score=val["score"], best_step=step, best_model=copy.deepcopy(module.state_dict()),
                          bad_evals=0)
            else:
                st["bad_evals"] += 1
                if st["bad_evals"] >= spec.patience:
                    log(f"[{spec.name}] early stop at step {step}: no validation improvement in "
                        f"{spec.patience} evaluations (best step {st['best_step']})")
                    stop = True
        post = {"elbo_loss": f"{loss:.4g}"}
        post.update({k: f"{v:.3f}" for k, v in last_val.items() if k.startswith("val_") and isinstance(v, float)})
        bar.set_postfix(post, refresh=False)
        bar.update(1)
        if bar.disable and not stop and (val is not None or time.time() - last_status >= STATUS_EVERY_S):
            status(loss)
        if step % spec.checkpoint_every == 0:
            ckpt.save(spec.name, snapshot(False))
    bar.close()
    module.load_state_dict(st["best_model"])
    ckpt.save(spec.name, snapshot(True))
    log(f"[{spec.name}] done: {st['step']} steps in {st['elapsed_s']:.0f} s; best validation score "
        f"{st['best_score']:.4g} at step {st['best_step']}")
    return st
