"""The Python API: load a trained run, forecast tracks, read the forces that explain the forecast.

    from inference import Forecaster

    fc = Forecaster.load("runs/zara1-20261222-120000")
    out = fc.predict(tracks, num_samples=20, seed=0)   # tracks: frame, agent_id, x, y (world units)
    out.samples, out.forces["F_col"], out.coefficients["k_col"]

``inference.predict`` is a thin CLI over :meth:`Forecaster.predict_windows`, so the API and the CLI give the same
samples for the same run, seed and windows.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bnsp_pyro.data.batch import H_OBS, T_WIN, SceneInfo, SceneWindows
from bnsp_pyro.errors import DataError
from bnsp_pyro.io import load_checkpoint
from bnsp_pyro.obstacles import grid_for_scenes
from inference.config import TrainConfig, from_dict
from inference.forecast import forecast
from inference.policy import ForecastPolicy, load_policy
from models.bnsp import BNSP

# State-dict keys of runs saved when forecast-time choices were model buffers: not weights, dropped on load.
_NOT_WEIGHTS = ("goal_gain", "velocity_steps")


@dataclass
class Forecast:
    """What :meth:`Forecaster.predict` returns (N = agents forecast, K samples, 12 future steps).

    Attributes:
        samples: float32 [K, N, 12, 2] sampled futures, world units.
        agent_id: int64 [N] the agents' ids in the tracks.
        last_frame: the last observed frame id.
        forces: ``F_goal``, ``F_col``, ``F_env`` float32 [K, N, 12, 2], model units / s^2 (each sample's forces).
        coefficients: ``k_goal`` [K, N, 12], ``k_col`` [K, N, 12, M] (NaN where no neighbour), ``k_env`` [K].
        neighbour_id: int64 [K, N, 12, M] the agent id behind each ``k_col`` slot (-1 = none).
        policy: the concrete forecast-time choices used (goal gain, initial-velocity window).
    """

    samples: np.ndarray
    agent_id: np.ndarray
    last_frame: int
    forces: dict
    coefficients: dict
    neighbour_id: np.ndarray
    policy: dict


class Forecaster:
    """A trained run, ready to forecast: its config, BNSP, goal sampler and forecast policy."""

    def __init__(self, run: Path, cfg: TrainConfig, model: BNSP, policy: ForecastPolicy, device="cpu"):
        self.run, self.cfg, self.model, self.policy, self.device = Path(run), cfg, model, policy, device
        self._sampler = None
        self._scene = None

    @classmethod
    def load(cls, run, device: str = "cpu") -> "Forecaster":
        """Load a run directory of ``python -m inference.svi`` (tensors and JSON only; no code runs)."""
        run = Path(run)
        cfg_path, ckpt_path = run / "config.json", run / "checkpoint.pt"
        for p in (cfg_path, ckpt_path):
            if not p.exists():
                raise DataError(f"{p}: missing (is {run} a run directory of python -m inference.svi?)")
        try:
            cfg = from_dict(json.loads(cfg_path.read_text()), str(cfg_path))
        except json.JSONDecodeError as err:
            raise DataError(f"{cfg_path}: not valid JSON ({err.msg} at line {err.lineno})") from None
        except DataError as err:
            raise DataError(f"{err} (the run was made by another version of bnsp-pyro: retrain it)") from None
        state = load_checkpoint(ckpt_path)
        phases = state.get("phases", {}) if isinstance(state, dict) else {}
        if "phase2" not in phases or not phases["phase2"].get("done"):
            raise DataError(f"{ckpt_path}: the run has not finished training (python -m inference.svi --resume "
                            f"--out {run})")
        model = BNSP(cfg.model)
        weights = {k: v for k, v in state["model"].items() if k not in _NOT_WEIGHTS}
        try:
            model.load_state_dict(weights)
        except RuntimeError as err:
            raise DataError(f"{ckpt_path}: does not match the run's config ({str(err).splitlines()[0]})") from None
        model.train_only()  # everything frozen
        return cls(run, cfg, model.to(device).eval(), load_policy(run), device)

    @property
    def sampler(self):
        """The run's goal sampler (loaded on first use)."""
        if self._sampler is None:
            from inference.goals import load_goal_sampler

            self._sampler = load_goal_sampler(self.run, self.cfg.goal, self.device)
        return self._sampler

    @property
    def scene(self) -> SceneInfo:
        """The scene tracks are forecast in by default: the run's test scene (its transform, map and units)."""
        if self._scene is None:
            from bnsp_pyro.data import load_split

            self._scene = load_split(self.cfg.data, "test").scenes[0]
        return self._scene

    # ------------------------------------------------------------------------------------------------ forecasting
    def predict_windows(self, windows: SceneWindows, num_samples: int = 20, seed: int = 0, goals="model",
                        residual: bool = True, policy: ForecastPolicy | None = None, ground_truth_neighbours=False,
                        goal_seed: int | None = None, chunk: int = 32, progress: bool = False, log=print):
        """K joint samples of every rolled-out agent of ``windows`` (the windows' future is read only by the
        labelled oracles: ``goals="oracle"``, ``ground_truth_neighbours``).

        Args:
            goals: ``"model"`` (the run's goal sampler), ``"oracle"``, or [K, W, A, 2] px goals.
            policy: the forecast policy (default the run's ``policy.json``).
            goal_seed: the goal draw's seed (default the run's seed: its own test goals on its test split).

        Returns:
            (pred float32 [K, W, A, 12, 2] world units, record of the scored agents (:func:`inference.forecast.forecast`),
            the resolved policy dict, where the goals came from).
        """
        pol = self.policy if policy is None else policy
        chosen = pol.resolve(windows)
        goals_from = None
        if isinstance(goals, str) and goals == "model":
            from inference.goals import draw_run_goals

            goals, goals_from = draw_run_goals(self.run, windows, self.cfg, pol, num_samples, self.device, log=log,
                                               seed=self.cfg.seed if goal_seed is None else goal_seed)
        grid = grid_for_scenes(windows.scenes, self.cfg.model.physics)
        torch.manual_seed(seed)  # the rollouts' noise, the same whether the goals were read or drawn
        pred, rec = forecast(self.model, windows, grid, num_samples, residual=residual, goals=goals, chunk=chunk,
                             device=self.device, progress=progress, record=True,
                             ground_truth_neighbours=ground_truth_neighbours, goal_gain=chosen["goal_gain"],
                             velocity_steps=chosen["velocity_steps"])
        return pred, rec, chosen, goals_from

    def predict(self, tracks, num_samples: int = 20, seed: int = 0, scene: SceneInfo | None = None,
                residual: bool = True) -> Forecast:
        """Forecast every agent observed at all of the last 8 frames of ``tracks`` (12 steps of 0.4 s).

        Args:
            tracks: a pandas DataFrame with columns ``frame, agent_id, x, y`` or an array [n, 4] in that order,
                world units of the run's data (metres for ETH/UCY). Every agent visible at the last frame is
                rolled out as a neighbour; those with a whole 8-frame history are forecast and returned.
            scene: the scene's transform and map (default the run's test scene, :attr:`scene`).
        """
        windows = tracks_window(tracks, scene or self.scene)
        pred, rec, chosen, _ = self.predict_windows(windows, num_samples, seed, residual=residual, log=lambda *a: None)
        w, a = windows.scored.nonzero(as_tuple=True)
        samples = pred[:, w, a].numpy()  # [K, N, F, 2]
        return Forecast(samples=samples, agent_id=windows.agent_id[w, a].numpy(),
                        last_frame=int(windows.frames[0, H_OBS - 1]),
                        forces={k: rec[k].numpy() for k in ("F_goal", "F_col", "F_env")},
                        coefficients={k: rec[k].numpy() for k in ("k_goal", "k_col", "k_env")},
                        neighbour_id=rec["neighbour_id"].numpy(), policy=chosen)


def tracks_window(tracks, scene: SceneInfo) -> SceneWindows:
    """One scene window from the last 8 unique frames of ``tracks`` (frame, agent_id, x, y; world units).

    Rolled out: every agent visible at the last frame; scored (forecast and returned): those visible at all 8.
    """
    arr = _as_array(tracks)
    frames = np.unique(arr[:, 0].astype(np.int64))
    if frames.size < H_OBS:
        raise DataError(f"tracks: {frames.size} distinct frames; a forecast needs the last {H_OBS}")
    obs = frames[-H_OBS:]
    sel = arr[np.isin(arr[:, 0].astype(np.int64), obs)]
    fr, ag = sel[:, 0].astype(np.int64), sel[:, 1].astype(np.int64)
    if np.unique(np.stack([fr, ag], 1), axis=0).shape[0] != fr.size:
        raise DataError("tracks: an agent appears twice in one frame")
    agents = np.unique(ag[fr == obs[-1]])
    if agents.size == 0:
        raise DataError("tracks: nobody is visible at the last frame")
    A = agents.size
    world = np.zeros((1, A, T_WIN, 2), np.float64)
    mask = np.zeros((1, A, T_WIN), bool)
    keep = np.isin(ag, agents)
    slot = np.searchsorted(agents, ag[keep])
    t = np.searchsorted(obs, fr[keep])
    world[0, slot, t] = sel[keep, 2:4]
    mask[0, slot, t] = True
    model = np.where(mask[..., None], scene.transform.to_model(world), 0.0)
    scored = mask[0, :, :H_OBS].all(-1)[None]
    if not scored.any():
        raise DataError(f"tracks: no agent is visible at all of the last {H_OBS} frames")
    frame_ids = np.concatenate([obs, obs[-1] + (obs[-1] - obs[-2]) * np.arange(1, T_WIN - H_OBS + 1)])
    return SceneWindows(pos=torch.as_tensor(model, dtype=torch.float32), world=torch.as_tensor(world, dtype=torch.float32),
                        mask=torch.as_tensor(mask), scored=torch.as_tensor(scored),
                        rolled=torch.ones((1, A), dtype=torch.bool), agent_id=torch.as_tensor(agents[None]),
                        frames=torch.as_tensor(frame_ids[None]), scene_idx=torch.zeros(1, dtype=torch.long),
                        scenes=(scene,))


def _as_array(tracks) -> np.ndarray:
    if hasattr(tracks, "columns"):  # a pandas DataFrame
        missing = [c for c in ("frame", "agent_id", "x", "y") if c not in tracks.columns]
        if missing:
            raise DataError(f"tracks: missing columns {missing} (need frame, agent_id, x, y)")
        tracks = tracks[["frame", "agent_id", "x", "y"]].to_numpy()
    arr = np.asarray(tracks, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise DataError(f"tracks: expected an array [n, 4] of frame, agent_id, x, y, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise DataError("tracks: NaN or infinite values")
    return arr
