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
