"""Data-parallel training (``torchrun ... -m inference.svi --distributed``): two gloo processes on CPU give
the result of one process on the same global batch, and the CLI runs end to end."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bnsp_pyro.errors import DataError
from inference import distributed

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _torchrun(*args, timeout=900):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), *map(str, args)]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, env=ENV, timeout=timeout)


def test_two_gloo_processes_equal_one_process_on_the_same_global_batch(tmp_path):
    one, two = tmp_path / "one.pt", tmp_path / "two.pt"
    proc = subprocess.run([sys.executable, "tests/ddp_worker.py", str(one)], cwd=REPO, capture_output=True,
                          text=True, env=ENV, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    proc = _torchrun("tests/ddp_worker.py", two)
    assert proc.returncode == 0, proc.stderr[-2000:]
    a, b = torch.load(one), torch.load(two)
    assert a["world"] == 1 and b["world"] == 2
    # The gradient of the global batch: DDP's average of the two halves equals the one-process gradient.
    assert a["grads"].keys() == b["grads"].keys() and len(a["grads"]) > 10
    for k, g in a["grads"].items():
        scale = float(g.abs().max())
        assert float((b["grads"][k] - g).abs().max()) <= 1e-5 * scale + 1e-12, k
    # Four alternating SVI steps: the same global ELBO at every step and the same parameters at the end.
    np.testing.assert_allclose(b["losses"], a["losses"], rtol=1e-5)
    moved = max(float((a["params"][k] - p).abs().max()) for k, p in b["params"].items())
    assert moved < 1e-4, moved
    # Rank 0 alone wrote the checkpoint.
    assert (tmp_path / "two.pt.ckpt").exists()


def test_cli_distributed_trains_and_rank0_writes_the_run(tmp_path):
    from conftest import write_crowd

    root = write_crowd(tmp_path / "crowd")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"phase0_steps": 4, "phase0_batch_size": 64, "batch_size": 4, "val_windows": 4,
                               "val_samples": 1, "test_samples": 2, "eval_every": 2, "checkpoint_every": 1,
                               "eval_chunk": 16, "test_extras": False, "goal": {"members": 1},
                               "policy_search": {"goal_gains": [1.0], "velocity_steps": [1], "latent_scales": [1.0],
                                                 "num_candidates": 40}}))
    out = tmp_path / "run"
    proc = _torchrun("-m", "inference.svi", "--distributed", "--data", root, "--config", cfg, "--phase1-steps", 2,
                     "--phase2-steps", 2, "--out", out, "--no-progress")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "data-parallel: 2 processes (cpu), global batch 4 windows = 2 per process" in proc.stdout
    assert proc.stdout.count("run directory:") == 1  # rank 1 is silent
    for f in ("config.json", "checkpoint.pt", "metrics.json", "predictions.npz", "goal_sampler.pt"):
        assert (out / f).exists(), f
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["phases"]["phase1"]["step"] == 2 and len(ck["phases"]["phase1"]["rng_torch_ranks"]) == 2
    assert not list(out.glob(".*.tmp"))


def test_distributed_without_torchrun_is_one_line(tmp_path):
    env = {k: v for k, v in ENV.items() if k not in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")}
    proc = subprocess.run([sys.executable, "-m", "inference.svi", "--distributed", "--out", str(tmp_path / "r")],
                          cwd=REPO, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "torchrun --nproc_per_node" in proc.stderr


def test_shard_is_identity_alone_and_refuses_an_uneven_split(monkeypatch):
    idx = torch.arange(6)
    assert torch.equal(distributed.shard(idx), idx)
    monkeypatch.setitem(distributed._STATE, "info", distributed.DistInfo(1, 2, 1, torch.device("cpu")))
    assert distributed.shard(idx).tolist() == [3, 4, 5]
    with pytest.raises(DataError, match="divisible by 2"):
        distributed.shard(torch.arange(5))
