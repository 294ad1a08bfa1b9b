"""Files of a run directory and the terminal: safe checkpoint I/O and progress bars.

A run directory holds state dicts, tensors and JSON-like values only, so that opening a run someone
shared cannot execute code: :func:`save_atomic` refuses anything else at write time, and
:func:`load_checkpoint` reads with ``torch.load(..., weights_only=True)`` (PyTorch's restricted
unpickler) and turns every failure into one :class:`~bnsp_pyro.errors.DataError` line naming the file.

:func:`progress_bar` draws a tqdm bar only when stderr is a terminal, so logs redirected to a file or
a pipe stay line-oriented (a bar there is one "line" of carriage returns, megabytes long).
"""
from __future__ import annotations

import os
import pickle
import re
import sys
import zipfile
from collections import OrderedDict
from pathlib import Path

import torch
from tqdm import tqdm

from bnsp_pyro.errors import DataError

__all__ = ["save_atomic", "load_checkpoint", "check_plain", "progress_bar", "stderr_is_terminal"]

# Values torch.load(weights_only=True) rebuilds without running code, by exact type (numpy's float64 is a
# float subclass that it refuses), besides tensors (parameters included) and the containers below.
_PLAIN_LEAVES = frozenset({str, bytes, int, float, complex, bool, type(None), torch.Size, torch.dtype,
                           torch.device})
_KEYS = frozenset({str, int, float, bool, type(None)})


def check_plain(obj, where: str = "") -> None:
    """Raise ``TypeError`` naming the first value of ``obj`` that is not a tensor or plain data.

    Plain data: ``dict`` (``OrderedDict`` included) with string/number keys, ``list``, ``tuple``,
    ``str``, numbers, ``bool``, ``None``, ``torch.Size``/``dtype``/``device``. These are what a state
    dict, an optimiser state and an RNG state are made of, and what ``weights_only=True`` loads.
    """
    if type(obj) in _PLAIN_LEAVES or isinstance(obj, torch.Tensor):
        return
    if type(obj) in (dict, OrderedDict):
        for k, v in obj.items():
            if type(k) not in _KEYS:
                raise TypeError(f"checkpoint key {where}[{k!r}] is a {type(k).__qualname__}: use str or int keys")
            check_plain(v, f"{where}[{k!r}]")
        return
    if type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            check_plain(v, f"{where}[{i}]")
        return
    raise TypeError(f"checkpoint value {where or '(top level)'} is a {type(obj).__module__}."
                    f"{type(obj).__qualname__}: a run directory holds tensors and plain data only "
                    f"(convert it with torch.as_tensor, float(), int() or .tolist() before saving)")


def save_atomic(obj, path) -> None:
    """``torch.save`` to ``path`` atomically (a crash leaves the previous file intact).

    Raises:
        TypeError: ``obj`` holds a value other than tensors and plain data (see :func:`check_plain`),
            which :func:`load_checkpoint` would refuse; nothing is written.
    """
    check_plain(obj)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_atomic` with ``torch.load(..., weights_only=True)``.

    Returns:
        the saved dict (tensors on ``map_location``).

    Raises:
        DataError: one line naming the file and the problem: missing, unreadable, truncated or not a
            PyTorch file, not a dict, or holding Python objects other than tensors and plain data (a
            pickle that could run code: it is refused before anything in it runs).
    """
    path = Path(path)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise DataError(f"{path}: no such checkpoint file") from None
    except IsADirectoryError:
        raise DataError(f"{path}: is a directory, not a checkpoint file") from None
    except PermissionError:
        raise DataError(f"{path}: permission denied reading the checkpoint") from None
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f" ({found.group(1)})" if found else ""
        raise DataError(f"{path}: refused to load: it holds Python objects other than tensors and plain "
                        f"data{what} (a checkpoint must hold state dicts, tensors and JSON-like values "
                        f"only; it may have been written by an older bnsp-pyro version or tampered with)"
                        ) from None
    except (EOFError, zipfile.BadZipFile) as err:
        raise DataError(f"{path}: the checkpoint is truncated or corrupt ({type(err).__name__}); it may "
                        f"have been copied while it was being written: copy it again or retrain") from None
    except RuntimeError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        first = first.split(". ")[0]  # torch's first sentence, e.g. "... failed finding central directory"
        raise DataError(f"{path}: the checkpoint is truncated or corrupt ({first})") from None
    except OSError as err:
        raise DataError(f"{path}: cannot read the checkpoint ({err.strerror or err})") from None
    except Exception as err:  # e.g. KeyError from the legacy loader on a file that is not a torch file
        raise DataError(f"{path}: not a PyTorch checkpoint, or a corrupt one ({type(err).__name__})") from None
    if not isinstance(state, dict):
        raise DataError(f"{path}: not a bnsp-pyro checkpoint (it holds a {type(state).__name__}, not a dict)")
    return state


def stderr_is_terminal() -> bool:
    """Whether ``sys.stderr`` is an interactive terminal (False for files, pipes, notebooks, closed streams)."""
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def progress_bar(iterable=None, progress: bool = True, **kw) -> tqdm:
    """A ``tqdm`` bar on stderr, disabled unless ``progress`` and stderr is a terminal.

    Keyword arguments go to ``tqdm`` (``total``, ``desc``, ``leave``, ...); ``disable=True`` also
    disables it. A disabled bar still iterates and accepts ``update``/``set_postfix``/``close``;
    check ``bar.disable`` to decide whether to log a line-oriented status instead.
    """
    disable = bool(kw.pop("disable", False)) or not (progress and stderr_is_terminal())
    return tqdm(iterable, disable=disable, **kw)
