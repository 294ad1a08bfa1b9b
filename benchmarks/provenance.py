"""What every benchmark records about where its numbers came from: the commit, and paths relative to the
repository (results must not name this machine's absolute paths)."""
from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def git_commit(short: bool = False) -> str:
    """HEAD's commit, with ``-dirty`` when tracked files differ from it; ``unknown`` outside git."""
    try:
        cmd = ["git", "rev-parse", *(["--short"] if short else []), "HEAD"]
        out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True).stdout.strip()
        return out + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def repo_relative(path) -> str:
    """``path`` relative to the repository root when it lies inside it, else as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def from_repo(path) -> Path:
    """Inverse of :func:`repo_relative`: a recorded relative path resolved against the repository root."""
    p = Path(path)
    return p if p.is_absolute() else REPO / p
