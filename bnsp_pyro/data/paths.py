"""Where the real data lives: ``$BNSP_DATA``, default ``../shared/data`` relative to the repo root."""
from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]


def data_root() -> Path:
    """The data folder (``$BNSP_DATA`` or ``<repo>/../shared/data``)."""
    env = os.environ.get("BNSP_DATA")
    return Path(env).expanduser().resolve() if env else (REPO_ROOT / ".." / "shared" / "data").resolve()
