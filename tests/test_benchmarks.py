"""benchmarks/: argument errors and the markdown tables (the accuracy benchmark's training is the svi CLI,
tested in test_svi.py; the full benchmark runs for hours), and the phase-0 goal ablation on the synthetic crowd."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from benchmarks.accuracy import PAPER, markdown


def test_unknown_scene_exits_2_with_one_line():
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.accuracy", "--scenes", "zara1,mars"],
                          capture_output=True, text=True, env=env)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "mars" in proc.stderr


def _row(scene, ade, fde, units="m"):
    m = {"ade": ade, "fde": fde, "collision": 0.01, "collision_gt": 0.0, "cov95": 0.96, "nll_kde": 0.7}
    return {"scene": scene, "units": units, "bnsp": m, "goal_line": {"ade": ade + 0.02, "fde": fde},
            "baselines": {"cv": {"ade": 0.5, "fde": 1.1}, "cv-sampled": {"ade": 0.4, "fde": 0.8}},
            "paper": PAPER[scene], "paper_nsp_sfm": PAPER[scene], "paper_collision": 0.0, "train_wall_s": 600.0,
            "oracle_goals (ORACLE)": {"ade": 0.09, "fde": 0.01}}


def test_markdown_states_protocol_average_and_oracles():
    rows = {s: _row(s, 0.2 + i / 100, 0.35) for i, s in enumerate(("eth", "hotel", "univ", "zara1", "zara2"))}
    res = {"rows": rows, "eth_ucy_average": None, "commit": "abc1234", "budget": "quick", "command": "x",
           "machine": "test", "wall_time_s": 60.0}
    from benchmarks.accuracy import collect  # noqa: F401  (import check)

    md = markdown({**res, "eth_ucy_average": {"bnsp.ade": 0.22, "bnsp.fde": 0.35, "goal_line.ade": 0.24,
                                                "goal_line.fde": 0.35, "cv.ade": 0.5, "cv.fde": 1.1,
                                                "cvs.ade": 0.4, "cvs.fde": 0.8}})
    assert "commit `abc1234`, budget `quick`" in md and "predicted" in md and "validation split only" in md
    assert "**0.220/0.350**" in md and "ORACLE goals" in md
    partial = markdown({**res, "rows": {"zara1": rows["zara1"]}})
    assert "not computed: eth, hotel, univ, zara2 not run" in partial
    assert "seed ensemble" not in md and "members" not in md  # tables written before the field: nothing claimed
    ens = markdown({**res, "rows": {s: {**r, "goal_members": 3} for s, r in rows.items()}})
    assert "a seed ensemble of 3 CVAEs" in ens
    one = markdown({**res, "rows": {s: {**r, "goal_members": 1} for s, r in rows.items()}})
    assert "one CVAE, `GoalSamplerConfig.members` = 1" in one
    assert "goal gain" not in md  # runs trained before the goal-gain step: nothing claimed
    gains = markdown({**res, "rows": {s: {**r, "goal_gain": 1.5 if s == "eth" else 1.0} for s, r in rows.items()}})
    assert "forecast-time goal gain c" in gains and "eth 1.5, hotel 1, univ 1" in gains
    assert "initial velocity" not in gains  # every run at n = 1 (or chosen before n existed): the gain alone
    both = markdown({**res, "rows": {s: {**r, "goal_gain": 1.5 if s == "eth" else 1.0,
                                         "velocity_steps": 4 if s == "hotel" else 1} for s, r in rows.items()}})
    assert "`TrainConfig.goal_gains` x `TrainConfig.velocity_steps`" in both
    assert "eth c = 1.5, n = 1, hotel c = 1, n = 4, univ c = 1, n = 1" in both
    # the history rule: n from each test split's backtest, c from validation at that n, beside validation's own pair
    rule = markdown({**res, "rows": {s: {**r, "goal_gain": 2.0 if s == "hotel" else 1.0, "velocity_rule": "history",
                                         "velocity_steps": 4 if s == "hotel" else 1,
                                         "history_backtest": {"1": 0.097, "2": 0.085, "4": 0.083} if s == "hotel"
                                         else {"1": 0.05, "2": 0.07, "4": 0.1},
                                         "validation_choice": {"goal_gain": 1.25, "velocity_steps": 1}}
                                     for s, r in rows.items()}})
    mixed = markdown({**res, "rows": {s: ({**r, "goal_gain": 1.25, "velocity_steps": 1} if s == "univ" else
                                          {**r, "goal_gain": 1.0, "velocity_rule": "history", "velocity_steps": 1,
                                           "history_backtest": {"1": 0.05}, "validation_choice":
                                           {"goal_gain": 1.0, "velocity_steps": 1}}) for s, r in rows.items()}})
    assert "univ c = 1.25, n = 1 (forecast before the rule existed: the pair chosen on validation)" in mixed
    # SDD (b) under the history rule: its own NSP backtest, the SDD run's validation pair; a row without the latter
    # (a file written before it was recorded) says the backtest alone instead of failing
    sdd = {**_row("zara1", 7.5, 11.9, units="px"), "scene": "sdd", "goal_gain": 1.5, "velocity_rule": "history",
           "velocity_steps": 2, "history_backtest": {"1": 4.04, "2": 3.78}, "validation_choice":
           {"goal_gain": 1.5, "velocity_steps": 2}}
    nsp = {"scene": "sdd_nsp", "units": "px", "bnsp": {"ade": 6.65, "fde": 10.66}, "goal_gain": 1.5,
           "velocity_steps": 2, "velocity_rule": "history", "history_backtest": {"1": 4.5, "2": 4.2}}
    sdd_md = markdown({**res, "rows": {"sdd": sdd, "sdd_nsp": {**nsp, "validation_choice": sdd["validation_choice"]}}})
    assert "sdd_nsp n = 2 (backtest by n: 1: 4.5000, 2: 4.2000), c = 1.5 (validation alone: c = 1.5, n = 2)" in sdd_md
    assert "| sdd:nsp, Y-net goals, no neighbours | **6.65/10.66** |" in sdd_md
    assert "sdd_nsp n = 2 (backtest by n: 1: 4.5000, 2: 4.2000), c = 1.5;" in markdown({**res, "rows": {"sdd_nsp": nsp,
                                                                                                     "sdd": sdd}})
    assert "**n from the test split's own observed histories**" in rule and "**c chosen on validation at that n**" in rule
    assert ("hotel n = 4 (backtest by n: 1: 0.0970, 2: 0.0850, 4: 0.0830), c = 2 (validation alone: c = 1.25, n = 1)"
            in rule)
    # standard errors and the paired difference to the goal lines; n/a for rows scored before they existed
    assert "| **0.200/0.350** | n/a | 0.220/0.350 | n/a |" in md
    se_rows = {s: {**r, "bnsp": {**r["bnsp"], "ade_se": 0.012, "fde_se": 0.03},
                   "bnsp_minus_goal_line": {"ade": -0.02, "ade_se": 0.004}, "trained_on": "cpu B" if s == "eth" else "cpu A"}
               for s, r in rows.items()}
    se_avg = {"bnsp.ade": 0.22, "bnsp.fde": 0.35, "goal_line.ade": 0.24, "goal_line.fde": 0.35, "cv.ade": 0.5,
              "cv.fde": 1.1, "cvs.ade": 0.4, "cvs.fde": 0.8, "bnsp.ade_se": 0.006, "bnsp.fde_se": 0.01,
              "bnsp_minus_goal_line.ade": -0.02, "bnsp_minus_goal_line.ade_se": 0.002}
    md_se = markdown({**res, "rows": se_rows, "eth_ucy_average": se_avg, "machine": "cpu A"})
    assert "| **0.200/0.350** | 0.012/0.030 | 0.220/0.350 | -0.020 (0.004) |" in md_se
    assert "| **0.220/0.350** | 0.006/0.010 | 0.240/0.350 | -0.020 (0.002) |" in md_se
    assert "runs trained on: cpu B (eth); cpu A (hotel, univ, zara1, zara2)" in md_se
    assert "runs trained on" not in markdown({**res, "rows": {s: {**r, "trained_on": "cpu A"} for s, r in se_rows.items()},
                                              "eth_ucy_average": se_avg, "machine": "cpu A"})


def test_speed_flop_model_counts_the_paper_networks_by_hand():
    from benchmarks.speed import flop_model, predictive_flops
    from models.bnsp import BNSPConfig

    f = flop_model(BNSPConfig())
    lstm = 4 * 256 * (64 + 256)  # LSTMCell(64 -> 256) multiply-adds
    gn = 4 * 64 + lstm + 256 * 16 + (2 * 64 + 64 * 256 + 256 * 16) + (32 * 512 + 512 * 256 + 256 * 512 + 512 * 2)
    assert f["goal_net_per_agent_step"] == 2 * gn == 2 * 632_192
    assert f["collision_net_per_pair_step"] == 2 * ((4 * 64 + 64 * 256 + 256 * 16) + (32 * 512 + 512 * 256 + 256 * 512 + 512 * 2))
    assert f["cvae_decode_per_agent_step"] == 2 * ((18 * 512 + 512 * 256 + 256 * 16) + (32 * 1024 + 1024 * 512 + 512 * 1024 + 1024 * 2))
    # A pass is per-agent work x agents plus per-pair work x pairs; goal-only has no collision part.
    goal = predictive_flops(f, "goal_only", 10, 0.0, 12)
    assert goal == 10 * (12 * f["goal_net_per_agent_step"] + f["warmup_goal_per_agent"])
    forces = predictive_flops(f, "forces", 10, 7.0, 12, samples=5)
    assert forces == goal + 10 * 12 * f["collision_net_per_agent_step"] + 10 / 5 * f["warmup_collision_per_agent"] \
        + 7.0 * f["collision_net_per_pair_step"]  # 10 agent-samples of 2 agents x 5 samples
    assert predictive_flops(f, "full", 10, 7.0, 12, samples=5) == forces + 10 * 12 * f["cvae_decode_per_agent_step"]


def test_speed_dense_crowd_gives_every_agent_many_neighbours():
    import torch

    from benchmarks.speed import dense_crowd
    from bnsp_pyro.physics import PhysicsConfig, neighbours

    win = dense_crowd(200)
    assert win.pos.shape == (1, 200, 20, 2) and bool(win.scored.all())
    p, v = win.pos[:, :, 7], (win.pos[:, :, 7] - win.pos[:, :, 6]) / 0.4
    _, mask = neighbours(p, v, win.rolled, PhysicsConfig())
    assert float(mask.sum(-1).float().mean()) > 10 and torch.isfinite(win.pos).all()


def test_markdown_oracle_settings_table_is_labelled_and_apart():
    row = _row("zara1", 0.2, 0.35)
    row["oracle_settings (ORACLE)"] = {"gt_neighbours_best_of_20": {"ade": 0.19, "fde": 0.34},
                                       "gt_neighbours_per_step_oracle": {"ade": 0.05, "fde": 0.06}}
    md = markdown({"rows": {"zara1": row}, "eth_ucy_average": None, "commit": "abc1234", "budget": "quick",
                   "command": "x", "machine": "test", "wall_time_s": 60.0})
    table = md[md.index("**ORACLE evaluation settings**"):]
    assert "TRUE future" in table and "per-step-oracle" in table
    assert "| zara1 | 0.200/0.350 | 0.190/0.340 | 0.050/0.060 | 0.16/0.27 | 0.02/0.02 |" in table


def test_oracle_rows_must_name_requested_scenes():
    from benchmarks.accuracy import parse_args
    from bnsp_pyro.errors import DataError
    import pytest

    assert parse_args(["--scenes", "zara1,eth", "--oracle-rows", "eth"]).oracle_rows == ["eth"]
    with pytest.raises(DataError, match="--oracle-rows"):
        parse_args(["--scenes", "zara1", "--oracle-rows", "eth"])


def test_goal_gain_bad_arguments_exit_2_and_markdown_averages_the_gain_chosen_on_validation(tmp_path):
    from benchmarks.goal_gain import markdown as gain_md

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for extra in (["--gains", "0,1"], ["--gains", "one"], ["--val-windows", "0"], ["--splits", "train"],
                  ["--velocity-steps", "0,2"], ["--velocity-steps", "x"], []):  # [] : no run in tmp_path
        proc = subprocess.run([sys.executable, "-m", "benchmarks.goal_gain", "--runs", str(tmp_path), "--scenes", "eth",
                               *extra], capture_output=True, text=True, env=env)
        assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, (extra, proc.stderr)

    def split(a1, a2):  # best-of-20 ADE at c = 1 and c = 2 (FDE = 2 ADE)
        return {"gains": {"1": {"ade": a1, "fde": 2 * a1}, "2": {"ade": a2, "fde": 2 * a2}},
                "goal_line": {"ade": 0.5, "fde": 1.0}, "num_scored": 10}

    res = {s: {"val": split(0.1, 0.2) if i % 2 else split(0.2, 0.1), "test": split(0.3, 0.1),
               "selected": "1" if i % 2 else "2"} for i, s in enumerate(("eth", "hotel", "univ", "zara1", "zara2"))}
    md = gain_md(res, {"command": "x", "commit": "abc", "machine": "m", "wall_time_s": 60.0, "runs": "r"})
    # c = 2 chosen on eth, univ, zara2 (test 0.1), c = 1 on hotel, zara1 (test 0.3): (3 * 0.1 + 2 * 0.3) / 5 = 0.18.
    assert "c selected per experiment on validation: 0.1800/0.3600" in md
    assert "average at c = 1: 0.3000/0.6000" in md and "goal line: 0.5000/1.0000" in md


def test_train_all_resumes_a_run_killed_in_phase_0_and_appends_to_its_log(tmp_path, monkeypatch):
    """A run with only phase 0's goal sampler file (killed before phases 1-2 wrote checkpoint.pt) is resumed with
    ``--resume`` (``inference.svi`` refuses to start over it without); a run never started is trained afresh."""
    import benchmarks.accuracy as acc

    launched = []

    class Done:
        returncode = 0

        def poll(self):
            return 0

    def fake_launch(cmd, log):
        launched.append(cmd)
        return Done()

    monkeypatch.setattr(acc, "_launch", fake_launch)
    monkeypatch.setattr(acc.time, "sleep", lambda s: None)
    (tmp_path / "hotel").mkdir()
    (tmp_path / "hotel" / "goal_sampler.pt").write_text("phase 0's member 0")
    args = acc.parse_args(["--scenes", "hotel,eth", "--runs", str(tmp_path), "--out", str(tmp_path / "out")])
    acc.train_all(args, tmp_path)
    by_scene = {c[c.index("--out") + 1]: c for c in launched}
    assert "--resume" in by_scene[str(tmp_path / "hotel")] and "--resume" not in by_scene[str(tmp_path / "eth")]


def test_reforecast_sets_the_forecasts_aside_and_needs_finished_runs(tmp_path):
    """``--reforecast`` keeps the trained weights, moves the forecasts and scores aside (so that
    ``inference.svi --resume`` only forecasts), refuses unfinished runs, and cannot go with ``--reuse``."""
    import dataclasses
    import json

    from benchmarks.accuracy import _goal_members, goal_settings_changes, parse_args, set_aside_forecasts, train_all
    from bnsp_pyro.errors import DataError
    from inference.config import TrainConfig, from_dict, to_dict

    run = tmp_path / "hotel"
    (run / "oracle_gt_neighbours_best_of_20").mkdir(parents=True)
    (run / "baselines" / "goal-line").mkdir(parents=True)
    for name in ("checkpoint.pt", "goal_sampler.pt", "metrics.json", "predictions.npz", "test_goals.npz",
                 "oracle_gt_neighbours_best_of_20/predictions.npz", "baselines/goal-line/predictions.npz"):
        (run / name).write_text(name)
    today = TrainConfig()
    # a run trained with other test-time goal settings, another ensemble size (and one training setting that must stay)
    trained = dataclasses.replace(today, velocity_rule="validation", goal=dataclasses.replace(
        today.goal, num_candidates=today.goal.num_candidates + 7, kmedians_iters=today.goal.kmedians_iters + 3,
        decollide=not today.goal.decollide, z_dim=today.goal.z_dim + 1, members=today.goal.members + 2))
    (run / "config.json").write_text(json.dumps(to_dict(trained), indent=2))
    old = set_aside_forecasts(run)
    assert sorted(p.name for p in run.iterdir()) == ["before_reforecast", "checkpoint.pt", "config.json",
                                                     "goal_sampler.pt"]
    assert (old / "oracle_gt_neighbours_best_of_20" / "predictions.npz").read_text().endswith("predictions.npz")
    assert (old / "metrics.json").read_text() == "metrics.json"
    assert (old / "test_goals.npz").exists() and (old / "baselines" / "goal-line" / "predictions.npz").exists()
    # the test-time goal settings and the ensemble size are today's (--resume trains the missing members); the
    # trained ones (z_dim) and the rest of the config are kept
    assert from_dict(json.loads((old / "config.json").read_text())) == trained
    now = from_dict(json.loads((run / "config.json").read_text()))
    assert today.velocity_rule == "history"  # and the forecast's initial-velocity rule too
    assert now == dataclasses.replace(trained, velocity_rule=today.velocity_rule, goal=dataclasses.replace(
        trained.goal, num_candidates=today.goal.num_candidates, kmedians_iters=today.goal.kmedians_iters,
        decollide=today.goal.decollide, members=today.goal.members))
    assert goal_settings_changes(run) == {
        "num_candidates": [trained.goal.num_candidates, today.goal.num_candidates],
        "kmedians_iters": [trained.goal.kmedians_iters, today.goal.kmedians_iters],
        "decollide": [trained.goal.decollide, today.goal.decollide],
        "members": [trained.goal.members, today.goal.members]}
    assert _goal_members(old) == trained.goal.members and _goal_members(run) == today.goal.members  # protocol line
    # a run saved before seed ensembles existed has no members field: one sampler
    legacy = json.loads((old / "config.json").read_text())
    del legacy["goal"]["members"]
    (old / "config.json").write_text(json.dumps(legacy))
    assert goal_settings_changes(run).get("members") == (None if today.goal.members == 1 else [1, today.goal.members])
    assert _goal_members(old) == 1
    args = parse_args(["--scenes", "hotel", "--reforecast", "--runs", str(tmp_path)])
    with pytest.raises(DataError, match="needs a finished run"):
        train_all(args, tmp_path)  # the forecasts were set aside above: no longer finished
    with pytest.raises(DataError, match="pass one"):
        parse_args(["--scenes", "hotel", "--reforecast", "--reuse"])


def test_retrain_goals_sets_the_goal_sampler_aside_with_the_forecasts_and_takes_todays_goal_config(tmp_path):
    """``--retrain-goals``: the forecasts and every member's sampler file go aside (``--resume`` then trains phase 0
    again and keeps phases 1-2: checkpoint.pt stays), the run takes today's whole goal configuration (trained fields
    too), the change is reported, and the named scenes must be among --scenes and hold finished runs."""
    import dataclasses
    import json

    from benchmarks.accuracy import _retrained_lines, goal_settings_changes, parse_args, set_aside_forecasts, train_all
    from bnsp_pyro.errors import DataError
    from inference.config import TrainConfig, from_dict, to_dict
    from inference.goals import member_file

    today = TrainConfig()
    trained = dataclasses.replace(today, lr_phase1=today.lr_phase1 * 3, goal=dataclasses.replace(
        today.goal, z_dim=today.goal.z_dim + 1, scale_augment=today.goal.scale_augment + 0.25, members=2))
    run = tmp_path / "eth"
    run.mkdir()
    for name in ("checkpoint.pt", member_file(0), member_file(1), "metrics.json", "predictions.npz", "test_goals.npz"):
        (run / name).write_text(name)
    (run / "config.json").write_text(json.dumps(to_dict(trained), indent=2))
    old = set_aside_forecasts(run, retrain_goals=True)
    assert sorted(p.name for p in run.iterdir()) == ["before_reforecast", "checkpoint.pt", "config.json"]
    assert (old / member_file(0)).read_text() == member_file(0) and (old / member_file(1)).exists()
    now = from_dict(json.loads((run / "config.json").read_text()))
    assert now == dataclasses.replace(trained, goal=today.goal)  # phases 1-2 settings kept, every goal field today's
    changes = goal_settings_changes(run)
    assert changes["z_dim"] == [trained.goal.z_dim, today.goal.z_dim]
    assert changes["scale_augment"] == [trained.goal.scale_augment, today.goal.scale_augment]
    assert changes.get("members") == (None if today.goal.members == 2 else [2, today.goal.members])
    assert _retrained_lines({"eth": {"goal_sampler_retrained": True}, "sdd": {}})[0].startswith(
        "- `--retrain-goals`: eth: phases 1-2 are the earlier runs'")
    assert _retrained_lines({"sdd": {}}) == []
    args = parse_args(["--scenes", "eth,sdd", "--retrain-goals", "eth", "--reuse", "--runs", str(tmp_path)])
    assert args.retrain_goals == ["eth"]
    with pytest.raises(DataError, match="--retrain-goals needs a finished run"):
        train_all(args, tmp_path)  # set aside above: no longer finished
    with pytest.raises(DataError, match=r"--retrain-goals: \['hotel'\] not among --scenes"):
        parse_args(["--scenes", "eth", "--retrain-goals", "hotel"])


def test_velocity_backtest_benchmark_writes_the_rules_choice_and_the_labelled_future_check(tmp_path, capsys):
    from benchmarks.velocity_backtest import main as vb_main
    from bnsp_pyro.data import load_split
    from inference.forecast import history_backtest

    res = vb_main(["--specs", "synthetic", "--windows", "1,2", "--out", str(tmp_path)])
    assert [(r["spec"], r["split"]) for r in res["rows"]] == [("synthetic", s) for s in ("train", "val", "test")]
    for r in res["rows"]:
        expect = history_backtest(load_split("synthetic", r["split"]), (1, 2))
        assert r["backtest"] == {str(k): v for k, v in expect.items()}
        assert r["picked"] == min((1, 2), key=lambda n: expect[n])
        assert set(r["future_cv6 (analysis only)"]) == {"1", "2"}
    md = (tmp_path / "velocity_backtest.md").read_text()
    assert "ANALYSIS ONLY" in md and "| synthetic | test |" in md
    assert json.loads((tmp_path / "velocity_backtest.json").read_text())["windows"] == [1, 2]
    for bad, says in (("1,x", "comma-separated integers"), ("1,5", "at most 4")):
        with pytest.raises(SystemExit) as exc:
            vb_main(["--specs", "synthetic", "--windows", bad, "--out", str(tmp_path / "bad")])
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err
