"""The forecast policy's initial-velocity window from the observed histories (``inference.policy.history_backtest``,
the history rule): known answers on tracks whose annotation noise is known, and it never reads the future; and the
policy as data (JSON round trip, overrides, one-line errors)."""
from __future__ import annotations

import numpy as np
import pytest

from bnsp_pyro.data.batch import SceneInfo
from bnsp_pyro.data.tracks import tracks_from_arrays
from bnsp_pyro.data.transforms import Scale
from bnsp_pyro.data.windows import make_windows
from bnsp_pyro.errors import DataError
from inference.policy import (ForecastPolicy, gains_by_window, history_backtest, history_velocity_window, load_policy,
                              save_policy)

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
    gains = gains_by_window(rows)
    assert gains == {1: 1.0, 2: 2.0}  # at n = 2 the first of two equal scores
    pol = ForecastPolicy(goal_gains=gains)
    jittery = _windows(zigzag(0.05))
    rec = pol.resolve(jittery)
    assert (rec["velocity_steps"], rec["goal_gain"]) == (2, 2.0)
    assert rec["backtest"]["1"] > rec["backtest"]["2"]
    smooth = pol.resolve(_windows(circle))
    assert (smooth["velocity_steps"], smooth["goal_gain"]) == (1, 1.0)
    fixed = ForecastPolicy(goal_gains=gains, velocity_steps=2).resolve(_windows(circle))
    assert fixed == {"goal_gain": 2.0, "velocity_steps": 2}  # a fixed window: no backtest


def test_policy_overrides_round_trip_and_bad_files(tmp_path):
    pol = ForecastPolicy(goal_gains={1: 1.0, 2: 1.5, 4: 2.0}, latent_scale=0.8, num_candidates=500)
    save_policy(tmp_path, pol, {"note": "test"})
    assert load_policy(tmp_path) == pol
    assert pol.override(goal_gain=3.0).goal_gains == {1: 3.0, 2: 3.0, 4: 3.0}
    over = pol.override(velocity_steps=2)
    assert over.velocity_steps == 2 and over.goal_gains == {2: 1.5}
    assert pol.override(num_candidates=7).num_candidates == 7
    for text, says in (("{", "not valid JSON"), ('{"goal_gains": {"1": -1}}', "> 0"),
                       ('{"reducer": "mean"}', "reducer"), ('{"frobnicate": 1}', "unknown policy keys"),
                       ('{"goal_gains": {"x": 1}}', "integers")):
        (tmp_path / "policy.json").write_text(text)
        with pytest.raises(DataError, match=says) as e:
            load_policy(tmp_path)
        assert "policy.json" in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "policy.json").unlink()
    with pytest.raises(DataError, match="missing"):
        load_policy(tmp_path)
