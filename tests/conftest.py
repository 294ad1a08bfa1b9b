"""Shared fixtures. Real data comes from $BNSP_DATA (default ../shared/data); under CI it must exist."""
from __future__ import annotations

import os

import pytest
import torch

from bnsp_pyro.data.paths import data_root


@pytest.fixture(scope="session")
def real_data():
    """Path of the real data folder; fails under CI if missing, skips otherwise."""
    root = data_root()
    if not (root / "eth_ucy").is_dir():
        msg = f"real data not found at {root} (set BNSP_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    """One torch thread for the suite: on a busy 2-core machine two threads made small LSTM steps
    50-100x slower (the same reason ``TrainConfig.threads`` defaults to 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# ------------------------------------------------------------------------------------------ shared test helpers
# A small user-format crowd: seed and simulated seconds per split (16-50 20-frame windows each).
CROWD_SPLITS = {"train": (1, 30.0), "val": (2, 16.0), "test": (3, 16.0)}
# Training settings of every tiny run in the suite: a few steps of each phase, one goal sampler and a small policy
# search, so that a whole run (training, policy, test forecast) takes seconds.
TINY = {"phase0_steps": 12, "phase0_batch_size": 64, "phase0_evals": 4, "batch_size": 4, "val_windows": 4, "val_samples": 1,
        "test_samples": 2, "eval_every": 2, "checkpoint_every": 1, "eval_chunk": 16, "goal": {"members": 1},
        "policy_search": {"goal_gains": [1.0, 1.5], "velocity_steps": [1, 2], "latent_scales": [0.8, 1.0],
                          "val_windows": 16, "num_candidates": 60}}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # threads thrash on a busy 2-core box


def write_crowd(root, splits=None):
    """Write a ``train/ val/ test/`` folder of simulated tracks (metres, frame step 10) under ``root``; returns it."""
    import numpy as np

    from bnsp_pyro.data.synthetic import SyntheticConfig, simulate_record

    for split, (seed, seconds) in (splits or CROWD_SPLITS).items():
        rec = simulate_record(SyntheticConfig(seed=seed, duration_s=seconds))
        (root / split).mkdir(parents=True, exist_ok=True)
        rows = np.column_stack([rec.frame, rec.agent_id, rec.xy_px / SyntheticConfig.px_per_m])
        np.savetxt(root / split / "plaza.txt", rows, fmt=["%d", "%d", "%.4f", "%.4f"])
    return root


def tiny_config(path, **over):
    """Write :data:`TINY` (with ``over`` on top) as a JSON config file; returns its path."""
    import json

    path.write_text(json.dumps({**TINY, **over}))
    return path
