"""The forecast-time initial-velocity window from the observed histories (``inference.forecast.history_backtest``,
``TrainConfig.velocity_rule = "history"``): known answers on tracks whose annotation noise is known, and it never
reads the future."""
from __future__ import annotations

import numpy as np
import pytest

from bnsp_pyro.data.batch import SceneInfo
from bnsp_pyro.data.tracks import tracks_from_arrays
from bnsp_pyro.data.transforms import Scale
from bnsp_pyro.data.windows import make_windows
from inference.forecast import (apply_velocity_rule, gain_at_window, history_backtest, history_velocity_window)
from models.bnsp import BNSP, BNSPConfig

CHOICES = (1, 2, 4)


def _windows(path, n_agents: int = 4, frames: int = 30, late: bool = False):
    """Straight walkers at 1.2 m/s (one frame = 0.4 s, frame step 10) whose positions follow ``path(s, agent)``."""
    rows = []
    for a in range(n_agents):
        for s in range(frames):
            x, y = path(s, a)
            rows.append((10 * s, a, x, y))
    if late:  # an agent that enters mid-history with wild jitter: never fully observed in a history it enters
        rows += [(10 * s, 99, 50.0 + 3.0 * (-1) ** s, 0.0) for s in range(frames - 13, frames)]
    f, a, x, y = map(np.array, zip(*rows))
    tracks = tracks_from_arrays("walk", f, a, np.stack([x, y], 1), frame_step=10)
    return make_windows(tracks, SceneInfo("walk", Scale(40.0)))


def straight(s, a):
    return 0.48 * s, 2.0 * a


def zigzag(e):  # the same walks annotated with a period-2 jitter of +-e m across the heading
    return lambda s, a: (0.48 * s, 2.0 * a + e * (-1) ** s)


def circle(s, a):  # a smooth turn: 0.48 m per step on a circle of radius 3 m
    th = 0.16 * s
    return 3.0 * np.cos(th) + 10.0 * a, 3.0 * np.sin(th)


def test_exact_extrapolation_ties_and_the_one_step_velocity_wins_the_tie():
    scores = history_backtest(_windows(straight), CHOICES)
    assert all(v == pytest.approx(0.0, abs=1e-5) for v in scores.values())
    assert history_velocity_window(_windows(straight), CHOICES)[0] == 1


def test_period_two_jitter_errs_four_times_its_size_with_one_step_and_once_with_two():
    """Jitter +-e: the one-step velocity carries 2e of noise, so predicting the next (and second next) observed
    position errs by exactly 4e; the two- and four-step means cancel it and err only by the targets' own jitter
    (2e one step ahead, 0 two steps ahead: e on average). Ties go to the shorter window."""
    e = 0.05
    scores = history_backtest(_windows(zigzag(e)), CHOICES)
    assert scores[1] == pytest.approx(4 * e, rel=1e-4)
    assert scores[2] == pytest.approx(e, rel=1e-4) and scores[4] == pytest.approx(e, rel=1e-4)
    assert history_velocity_window(_windows(zigzag(e)), CHOICES)[0] == 2
    assert history_velocity_window(_windows(zigzag(e)), (1, 4))[0] == 4


def test_a_smooth_turn_keeps_the_one_step_velocity_longer_windows_lag():
    scores = history_backtest(_windows(circle), CHOICES)
    assert scores[1] < scores[2] < scores[4]
    assert history_velocity_window(_windows(circle), CHOICES)[0] == 1


def test_only_fully_observed_histories_count_and_the_future_is_never_read():
    w = _windows(straight, late=True)
    assert bool((~w.mask[:, :, :8].all(-1) & w.mask[:, :, 7]).any())  # the late agent is there, partly observed
    scores = history_backtest(w, CHOICES)
    assert all(v == pytest.approx(0.0, abs=1e-5) for v in scores.values())  # its jitter is not counted
    w.world[:, :, 8:] = float("nan")  # poison every future position
    w.pos[:, :, 8:] = float("nan")
    assert history_backtest(w, CHOICES) == scores


def test_bad_windows_are_refused():
    with pytest.raises(ValueError, match="at most 4"):
        history_backtest(_windows(straight), (1, 5))
    w = _windows(straight)
    w.mask[:, :, 3] = False
    with pytest.raises(ValueError, match="no agent is observed at every history frame"):
        history_backtest(w, CHOICES)


def test_the_rule_sets_n_from_the_histories_and_c_from_validation_at_that_n():
    rows = [{"gain": c, "velocity_steps": n, "ade": ade} for (c, n), ade in
            {(1.0, 1): 0.30, (1.0, 2): 0.33, (2.0, 1): 0.31, (2.0, 2): 0.32, (1.5, 2): 0.32}.items()]
    assert gain_at_window(rows, 1) == 1.0
    assert gain_at_window(rows, 2) == 2.0  # the first of two equal scores
    with pytest.raises(ValueError, match="n = 4"):
        gain_at_window(rows, 4)
    m = BNSP(BNSPConfig())
    m.goal_gain.fill_(1.0)
    m.velocity_steps.fill_(1)
    jittery = _windows(zigzag(0.05))
    assert apply_velocity_rule(m, jittery, "validation", rows, (1, 2)) is None
    assert (float(m.goal_gain), int(m.velocity_steps)) == (1.0, 1)  # left as validation chose them
    rec = apply_velocity_rule(m, jittery, "history", rows, (1, 2))
    assert (rec["velocity_steps"], rec["goal_gain"]) == (2, 2.0) == (int(m.velocity_steps), float(m.goal_gain))
    assert rec["backtest"]["1"] > rec["backtest"]["2"]
    smooth = apply_velocity_rule(m, _windows(circle), "history", rows, (1, 2))
    assert (smooth["velocity_steps"], smooth["goal_gain"]) == (1, 1.0)
    with pytest.raises(ValueError, match="unknown velocity rule"):
        apply_velocity_rule(m, jittery, "test", rows, (1, 2))


def test_runs_saved_before_the_rule_keep_the_validation_choice_and_new_configs_take_the_history_rule():
    from inference.config import TrainConfig, from_dict, to_dict

    assert TrainConfig().velocity_rule == "history"
    d = to_dict(TrainConfig())
    assert from_dict(d).velocity_rule == "history"
    del d["velocity_rule"]  # a run's config.json saved before the rule existed: forecast as it was forecast
    assert from_dict(d).velocity_rule == "validation"
    assert from_dict({"data": "synthetic"}).velocity_rule == "history"  # a user's partial config: the default
