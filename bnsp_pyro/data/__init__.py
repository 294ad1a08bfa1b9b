"""Data: track files, scene windows, ETH/UCY, SDD, user files and the synthetic crowd.

A *data spec* names a dataset (DESIGN section 7):

=====================  ==========================================================================
``synthetic``          the built-in stochastic social-force crowd (default of ``inference.svi``)
``eth_ucy:<scene>``    leave-one-out experiment ``eth|hotel|univ|zara1|zara2``; ``eth_ucy:all`` = all five
``sdd``                SDD TrajNet split in pixels (train: TrajNet train files; test: Y-net TrajNet test)
``sdd:nsp``            the NSP/BNSP SDD pickles (targets only, no neighbours; Y-net goals on test)
``PATH``               a track file (split 70/10/20 by time) or a folder with ``train/ val/ test/``
=====================  ==========================================================================
"""
from __future__ import annotations

from bnsp_pyro.data.batch import DT, F_FUT, H_OBS, T_WIN, SceneInfo, SceneWindows
from bnsp_pyro.errors import DataError

SPLITS = ("train", "val", "test")


def expand_spec(spec: str) -> list[str]:
    """Experiments named by a spec: ``eth_ucy:all`` -> the five scenes; anything else -> [spec]."""
    from bnsp_pyro.data.eth_ucy import EXPERIMENTS

    if spec == "eth_ucy:all":
        return [f"eth_ucy:{e}" for e in EXPERIMENTS]
    return [spec]


def experiment_name(spec: str) -> str:
    """A short folder-friendly name: ``eth_ucy:zara1`` -> ``zara1``, a path -> its stem."""
    from pathlib import Path

    if spec.startswith("eth_ucy:"):
        return spec.split(":", 1)[1]
    if spec in ("synthetic", "sdd"):
        return spec
    if spec == "sdd:nsp":
        return "sdd_nsp"
    return Path(spec).stem or "data"


def load_split(spec: str, split: str) -> SceneWindows:
    """Load one split (``train``/``val``/``test``) of a data spec as padded :class:`SceneWindows`.

    Raises:
        DataError: unknown spec, missing files, malformed data (one line, names the file).
    """
    if split not in SPLITS:
        raise DataError(f"{spec}: unknown split {split!r} (choose from {', '.join(SPLITS)})")
    if spec == "synthetic":
        from bnsp_pyro.data.synthetic import synthetic_split

        return synthetic_split(split)
    if spec.startswith("eth_ucy:"):
        from bnsp_pyro.data.eth_ucy import load_experiment

        exp = spec.split(":", 1)[1]
        if exp == "all":
            raise DataError("eth_ucy:all names five experiments; load them one at a time (eth_ucy:eth, ...)")
        return load_experiment(exp, split)
    if spec == "sdd" or spec.startswith("sdd:"):
        from bnsp_pyro.data import sdd

        return sdd.load_split(spec.split(":", 1)[1] if ":" in spec else "", split)
    if ":" in spec and not spec.startswith((".", "/")) and spec.split(":", 1)[0] in ("eth", "ucy", "eth-ucy", "ethucy"):
        raise DataError(f"{spec}: unknown data spec (did you mean eth_ucy:<scene>?)")
    from bnsp_pyro.data.userdata import load_user

    return load_user(spec, split)


__all__ = ["DT", "F_FUT", "H_OBS", "T_WIN", "SceneInfo", "SceneWindows", "DataError", "load_split",
           "expand_spec", "experiment_name", "SPLITS"]
