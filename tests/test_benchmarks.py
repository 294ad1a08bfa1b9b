"""benchmarks/: argument errors and the markdown tables (the accuracy benchmark's training is the svi CLI,
tested in test_svi.py; the full benchmark runs for hours)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_markdown_states_the_numbers_the_average_and_what_is_missing():
    """The table carries each row's numbers, the average with its standard error and the paired difference to the
    goal lines, each run's forecast policy, and says which scenes were not run (behaviour, not wording)."""
    rows = {s: _row(s, 0.2 + i / 100, 0.35) for i, s in enumerate(("eth", "hotel", "univ", "zara1", "zara2"))}
    res = {"rows": rows, "eth_ucy_average": None, "commit": "abc1234", "budget": "quick", "command": "x",
           "machine": "test", "wall_time_s": 60.0}
    se_rows = {s: {**r, "bnsp": {**r["bnsp"], "ade_se": 0.012, "fde_se": 0.03}, "goal_gain": 1.5 if s == "eth" else 1.0,
                   "velocity_steps": 2 if s == "hotel" else 1, "bnsp_minus_goal_line": {"ade": -0.02, "ade_se": 0.004}}
               for s, r in rows.items()}
    avg = {"bnsp.ade": 0.22, "bnsp.fde": 0.35, "goal_line.ade": 0.24, "goal_line.fde": 0.35, "cv.ade": 0.5,
           "cv.fde": 1.1, "cvs.ade": 0.4, "cvs.fde": 0.8, "bnsp.ade_se": 0.006, "bnsp.fde_se": 0.01,
           "bnsp_minus_goal_line.ade": -0.02, "bnsp_minus_goal_line.ade_se": 0.002}
    md = markdown({**res, "rows": se_rows, "eth_ucy_average": avg})
    assert "0.200/0.350" in md and "0.012/0.030" in md and "-0.020 (0.004)" in md  # a row, its s.e., the paired diff
    assert "0.220/0.350" in md and "0.006/0.010" in md  # the average and its standard error
    assert "eth c = 1.5, n = 1" in md and "hotel c = 1, n = 2" in md  # each run's policy at test time
    timed = markdown({**res, "reused": False, "rows": {"zara1": {**rows["zara1"], "wall_s": {
        "load": 2.0, "phase0": 1234.0, "phase1": 300.0, "phase2": 150.0, "policy": 700.0, "test": 140.0}}}})
    assert "| zara1 | 2 | 1234 | 300 | 150 | 700 | 140 |" in timed and "runs reused: no" in timed
    partial = markdown({**res, "rows": {"zara1": rows["zara1"]}})
    assert "eth, hotel, univ, zara2" in partial and "0.230/0.350" in partial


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


def test_speed_goal_sampler_macs_by_hand_and_the_end_to_end_row(tmp_path):
    """The goal CVAE's multiply-adds by hand, and the end-to-end row of a tiny finished run: one row per stage, each
    timed stage with a positive floor and time / floor = seconds / floor."""
    import json

    from benchmarks.speed import end_to_end, end_to_end_markdown, goal_sampler_macs
    from inference import svi
    from models.goal_sampler import GoalSamplerConfig

    from conftest import TINY, write_crowd

    g = goal_sampler_macs(GoalSamplerConfig())
    assert g["code"] == (14 * 128 + 128 * 128 + 128 * 64) + 8 * (4 * 64 + 64 * 64) + 64 * 64
    assert g["posterior"] == 66 * 128 + 128 * 128 + 128 * 32 and g["code_proj"] == 64 * 128
    assert g["candidate"] == 16 * 128 + 128 * 128 + 128 * 2
    data = write_crowd(tmp_path / "crowd")
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    svi.main(["--data", str(data), "--config", str(cfg), "--phase1-steps", "2", "--phase2-steps", "2", "--out",
              str(run), "--no-progress"])
    speed = json.loads((Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "speed" / "speed.json").read_text())
    e = end_to_end(run, speed, 50e9)
    assert list(e["stages"]) == ["load", "phase0", "phase1", "phase2", "policy", "test"]
    assert e["phase_steps"] == {"phase0": TINY["phase0_steps"], "phase1": 2, "phase2": 2}
    for stage in ("phase0", "phase1", "phase2", "policy", "test"):
        r = e["stages"][stage]
        assert r["floor_s"] > 0 and abs(r["ratio_to_floor"] - r["seconds"] / r["floor_s"]) < 1e-9
    md = "\n".join(end_to_end_markdown(e))
    assert "| phase0 |" in md and "| **all** |" in md


def test_speed_dense_crowd_gives_every_agent_many_neighbours():
    import torch

    from benchmarks.speed import dense_crowd
    from bnsp_pyro.physics import PhysicsConfig, neighbours

    win = dense_crowd(200)
    assert win.pos.shape == (1, 200, 20, 2) and bool(win.scored.all())
    p, v = win.pos[:, :, 7], (win.pos[:, :, 7] - win.pos[:, :, 6]) / 0.4
    _, mask = neighbours(p, v, win.rolled, PhysicsConfig())
    assert float(mask.sum(-1).float().mean()) > 5 and torch.isfinite(win.pos).all()  # 2 m range, approaching pairs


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


def test_reforecast_sets_the_policy_and_forecasts_aside_and_needs_finished_runs(tmp_path):
    """``--reforecast`` keeps the trained weights and moves the policy, the forecasts and the scores aside (so that
    ``inference.svi --resume`` chooses the policy again and forecasts), refuses unfinished runs, and cannot go with
    ``--reuse``."""
    from benchmarks.accuracy import parse_args, set_aside_forecasts, train_all
    from bnsp_pyro.errors import DataError

    run = tmp_path / "hotel"
    (run / "oracle_gt_neighbours_best_of_20").mkdir(parents=True)
    (run / "baselines" / "goal-line").mkdir(parents=True)
    for name in ("checkpoint.pt", "goal_sampler.pt", "config.json", "policy.json", "metrics.json", "predictions.npz",
                 "test_goals.npz", "oracle_gt_neighbours_best_of_20/predictions.npz",
                 "baselines/goal-line/predictions.npz"):
        (run / name).write_text(name)
    old = set_aside_forecasts(run)
    assert sorted(p.name for p in run.iterdir()) == ["before_reforecast", "checkpoint.pt", "config.json",
                                                     "goal_sampler.pt"]
    assert (old / "oracle_gt_neighbours_best_of_20" / "predictions.npz").read_text().endswith("predictions.npz")
    assert (old / "metrics.json").read_text() == "metrics.json" and (old / "policy.json").exists()
    assert (old / "test_goals.npz").exists() and (old / "baselines" / "goal-line" / "predictions.npz").exists()
    assert (old / "config.json").read_text() == (run / "config.json").read_text() == "config.json"
    args = parse_args(["--scenes", "hotel", "--reforecast", "--runs", str(tmp_path)])
    with pytest.raises(DataError, match="needs a finished run"):
        train_all(args, tmp_path)  # the forecasts were set aside above: no longer finished
    with pytest.raises(DataError, match="pass one"):
        parse_args(["--scenes", "hotel", "--reforecast", "--reuse"])


def test_velocity_backtest_benchmark_writes_the_rules_choice_and_the_labelled_future_check(tmp_path, capsys):
    from benchmarks.velocity_backtest import main as vb_main
    from bnsp_pyro.data import load_split
    from inference.policy import history_backtest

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


def test_physics_scan_rows_and_what_a_true_endpoint_does(tmp_path):
    """The scan writes every row; to the true endpoints the force-free physics ends where the agent ended, and a
    repulsion then only moves the endpoint away from it."""
    from benchmarks import physics_scan

    out = tmp_path / "scan.json"
    res = physics_scan.main(["--data", "synthetic", "--windows", "6", "--out", str(out)])
    assert json.loads(out.read_text())["rows"] == res["rows"]
    settings = len(physics_scan.R_COL_M) * 2 * len(physics_scan.ANTICIPATION_S) * len(physics_scan.CONTACT_M)
    per_goal = 1 + (len(physics_scan.K_COL) - 1) * settings
    assert len(res["rows"]) == 2 * per_goal and 0.0 <= res["ground_truth_collision"] <= 1.0
    row = {(r["goal"], r["r_col_m"], r["approaching_only"], r["anticipation_s"], r["contact_radius_m"], r["k_col"]): r
           for r in res["rows"]}
    free = row[("true", 0.3, True, 0.0, 0.0, 0.0)]
    pushed = max((r for r in res["rows"] if r["goal"] == "true" and r["k_col"] == max(physics_scan.K_COL)),
                 key=lambda r: r["fde"])
    assert free["fde"] < 0.01 and pushed["fde"] > free["fde"] + 0.02
    assert free["fde"] < row[("cv", 0.3, True, 0.0, 0.0, 0.0)]["fde"]
