"""Shared fixtures. Real data comes from $BNSP_DATA (default ../shared/data); under CI it must exist."""
from __future__ import annotations

import os

import pytest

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
