"""``posterior.nc``: the posterior draws of a forecast as an ArviZ DataTree (DESIGN section 6).

Groups and variables (``chain`` = 1; ``draw`` = the K joint samples; ``agent`` = the scored agents in the
order of ``predictions.npz``, with coordinates ``scene``, ``frame`` (window's first frame) and ``agent_id``
so that one pedestrian is selected by its id; ``step`` = future step 1..12; ``neighbour`` = slot):

* ``posterior``: ``k_goal`` (chain, draw, agent, step) 1/s; ``k_col`` (chain, draw, agent, step, neighbour)
  px/s^2, NaN in empty slots; ``neighbour_id`` (same dims; -1 empty); ``k_env`` (chain, draw);
  ``F_goal``, ``F_col``, ``F_env`` (chain, draw, agent, step, xy) force vectors, px/s^2 (model units).
* ``posterior_predictive``: ``pos`` (chain, draw, agent, step, xy), world units.
* ``observed_data``: ``pos`` (agent, step, xy) the true future; ``history`` (agent, obs_step, xy), world units.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr


def build_posterior(pred: np.ndarray, obs: np.ndarray, gt: np.ndarray, scene, frame, agent_id, rec: dict,
                    meta: dict) -> "xr.DataTree":
    """Assemble the DataTree.

    Args:
        pred: [N, K, F, 2] world units (the ``predictions.npz`` layout).
        obs, gt: [N, 8, 2], [N, F, 2] world units.
        rec: the record of :func:`inference.forecast.forecast` (``k_goal`` [K, N, F], ...).
        meta: stored as attributes (units, goals, neighbours, selection, run id).
    """
    import arviz_base as az

    N, K, F, _ = pred.shape
    n_nb = rec["k_col"].shape[-1]

    def ck(x):  # [K, ...] -> [1, K, ...]
        return np.asarray(x)[None]

    posterior = {
        "k_goal": ck(rec["k_goal"]), "k_col": ck(rec["k_col"]), "neighbour_id": ck(rec["neighbour_id"]),
        "k_env": ck(rec["k_env"]), "F_goal": ck(rec["F_goal"]), "F_col": ck(rec["F_col"]), "F_env": ck(rec["F_env"]),
    }
    dims = {"k_goal": ["agent", "step"], "k_col": ["agent", "step", "neighbour"],
            "neighbour_id": ["agent", "step", "neighbour"], "k_env": [],
            "F_goal": ["agent", "step", "xy"], "F_col": ["agent", "step", "xy"], "F_env": ["agent", "step", "xy"],
            "pos": ["agent", "step", "xy"], "history": ["agent", "obs_step", "xy"]}
    coords = {"agent": np.arange(N), "step": np.arange(1, F + 1), "neighbour": np.arange(n_nb), "xy": ["x", "y"],
              "obs_step": np.arange(-obs.shape[1] + 1, 1)}
    dt = az.from_dict(
        {"posterior": posterior,
         "posterior_predictive": {"pos": np.moveaxis(pred, 1, 0)[None]},
         "observed_data": {"pos": gt, "history": obs}},
        dims=dims, coords=coords)
    extra = {"scene": ("agent", np.asarray(scene, dtype=str)), "frame": ("agent", np.asarray(frame, np.int64)),
             "agent_id": ("agent", np.asarray(agent_id, np.int64))}
    for g in ("posterior", "posterior_predictive", "observed_data"):
        dt[g] = dt[g].to_dataset().assign_coords(extra)
    dt.attrs.update({k: (v if isinstance(v, (int, float, str)) and not isinstance(v, bool) else str(v))
                     for k, v in meta.items()})
    dt.attrs["force_units"] = "px/s^2 (model units)"
    dt.attrs["position_units"] = str(meta.get("units", ""))
    return dt


def save_posterior(dt, path: Path) -> Path:
    """Write atomically (NetCDF4 via h5netcdf)."""
    import os

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    dt.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)
    return path


def load_posterior(path) -> "xr.DataTree":
    return xr.open_datatree(path, engine="h5netcdf")


def select_agent(dt, scene: str, frame: int, agent_id: int):
    """The ``agent`` index of one pedestrian in one window (``SCENE:FRAME:ID`` on the command line)."""
    post = dt["posterior"]
    hit = np.flatnonzero((post["scene"].values == scene) & (post["frame"].values == frame)
                         & (post["agent_id"].values == agent_id))
    if hit.size == 0:
        raise KeyError(f"no scored agent {agent_id} in window {scene}:{frame}")
    return int(hit[0])
