"""``python -m inference.svi``: the CLI as a subprocess with tiny settings, resume after a kill, bad inputs.

The data are a small user-format crowd (``frame agent_id x y`` files in ``train/ val/ test/``) simulated
by the synthetic generator, so a whole run (both phases and the test evaluation) takes seconds.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pyro
import pytest
import torch

from bnsp_pyro.predictions import load_predictions
from inference import svi

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")

from conftest import ENV, TINY, tiny_config, write_crowd


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    """A ``train/ val/ test/`` folder of simulated tracks (metres, frame step 10) and a tiny config."""
    root = tmp_path_factory.mktemp("crowd")
    return write_crowd(root), tiny_config(root / "tiny.json")


def _cli(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "inference.svi", *map(str, args)], capture_output=True,
                          text=True, env=ENV, timeout=timeout)


@pytest.fixture(scope="module")
def cli_run(crowd, tmp_path_factory):
    data, cfg = crowd
    out = tmp_path_factory.mktemp("runs") / "run"
    proc = _cli("--data", data, "--config", cfg, "--phase1-steps", 2, "--phase2-steps", 2, "--out", out,
                "--no-progress")
    return proc, out


def test_cli_trains_both_phases_and_writes_the_run(cli_run, crowd):
    proc, out = cli_run
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("config.json", "checkpoint.pt", "policy.json", "metrics.json", "predictions.npz",
                 "predictions_phase1.npz"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "config.json").read_text())
    assert saved["phase1_steps"] == 2 and saved["batch_size"] == TINY["batch_size"]
    assert saved["data"] == str(crowd[0])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["goals"] == "model" and metrics["phase1"]["step"] == 2 and metrics["phase2"]["step"] == 2
    for key in ("phase1", "phase1+2"):
        assert np.isfinite(metrics["test"][key]["ade"])
    from bnsp_pyro.runtime import cpu_model

    assert f"({cpu_model()})" in metrics["machine"] and "torch" in metrics["machine"]  # weights depend on the CPU
    pred = load_predictions(out / "predictions.npz")
    assert pred.meta["goals"] == "model" and pred.meta["K"] == TINY["test_samples"]
    assert pred.pred.shape[1] == TINY["test_samples"]
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["phases"]["phase1"]["done"] and ckpt["phases"]["phase2"]["done"]
    assert f"run directory: {out}" in proc.stdout
    assert f"wrote {out / 'config.json'}" in proc.stdout
    assert "ORACLE" in proc.stdout  # the oracle-goal rows of the table are labelled


def test_existing_run_dir_without_resume_is_refused(cli_run, capsys):
    proc, out = cli_run
    assert proc.returncode == 0
    before = (out / "checkpoint.pt").stat().st_mtime_ns
    with pytest.raises(SystemExit) as exc:
        svi.main(["--out", str(out), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--resume" in err[0]
    assert (out / "checkpoint.pt").stat().st_mtime_ns == before


def _params(run) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)["model"]


def _kill_svi_step(monkeypatch, at: int) -> None:
    """Make SVI step ``at + 1`` raise KeyboardInterrupt (a SIGINT arriving during it)."""
    step = pyro.infer.SVI.step
    calls = {"n": 0}

    def killed_after(self, *args, **kwargs):
        if calls["n"] == at:
            raise KeyboardInterrupt
        calls["n"] += 1
        return step(self, *args, **kwargs)

    monkeypatch.setattr(pyro.infer.SVI, "step", killed_after)


def test_resume_after_a_kill_continues_from_the_checkpoint(crowd, tmp_path, monkeypatch, capsys):
    data, cfg = crowd
    n1, kill_at = 5, 3
    argv = ["--data", str(data), "--config", str(cfg), "--phase0-steps", "0", "--phase1-steps", str(n1),
            "--phase2-steps", "2", "--no-progress"]  # phase 0's own resume is tested in test_goal_sampler.py
    run = tmp_path / "run"
    _kill_svi_step(monkeypatch, kill_at)
    with pytest.raises(SystemExit) as exc:
        svi.main([*argv, "--out", str(run)])
    assert exc.value.code == 130
    monkeypatch.undo()
    st = torch.load(run / "checkpoint.pt", weights_only=True)["phases"]["phase1"]
    assert st["step"] == kill_at and not st["done"]
    assert not (run / "metrics.json").exists()
    capsys.readouterr()

    res = svi.main([*argv, "--out", str(run), "--resume"])
    out = capsys.readouterr().out
    assert f"[phase1] resuming at step {kill_at}" in out
    assert res["phase1"]["step"] == n1 and res["phase2"]["step"] == 2
    assert (run / "metrics.json").is_file()

    # resuming replays the uninterrupted run exactly (batches, RNG, optimiser moments)
    ref = tmp_path / "ref"
    svi.main([*argv, "--out", str(ref)])
    a, b = _params(run), _params(ref)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_a_run_killed_in_phase_0_resumes_and_is_not_overwritten(crowd, tmp_path, monkeypatch, capsys):
    """Killed during phase 0 a run holds only ``goal_sampler.pt``: ``--resume`` continues it (and gives the sampler
    an uninterrupted run trains), and a plain run into that directory is refused instead of silently resuming."""
    data, cfg = crowd
    argv = ["--data", str(data), "--config", str(cfg), "--phase1-steps", "2", "--phase2-steps", "2", "--no-progress"]
    run = tmp_path / "run"
    _kill_svi_step(monkeypatch, 5)
    with pytest.raises(SystemExit) as exc:
        svi.main([*argv, "--out", str(run)])
    assert exc.value.code == 130
    monkeypatch.undo()
    assert (run / "goal_sampler.pt").exists() and not (run / "checkpoint.pt").exists()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        svi.main([*argv, "--out", str(run)])
    assert exc.value.code == 2 and "already holds a run (goal_sampler.pt)" in capsys.readouterr().err
    svi.main([*argv, "--out", str(run), "--resume"])
    ref = tmp_path / "ref"
    svi.main([*argv, "--out", str(ref)])
    a = torch.load(run / "goal_sampler.pt", weights_only=True)["model"]  # every member of the ensemble
    b = torch.load(ref / "goal_sampler.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resume_without_checkpoint_is_an_error(crowd, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        svi.main(["--data", str(crowd[0]), "--out", str(tmp_path / "empty"), "--resume", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint.pt" in err[0]


@pytest.mark.parametrize("spec, says", [("eth:zara1", "unknown data spec"), ("{tmp}/nope.txt", "no such file")])
def test_bad_data_spec_exits_2_with_one_line(spec, says, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        svi.main(["--data", spec.format(tmp=tmp_path), "--out", str(tmp_path / "run"), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and says in err[0], err


def test_cli_bad_config_subprocess_exits_2_with_one_line(tmp_path):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"batch_sizes": 4}))
    proc = _cli("--config", cfg, "--out", tmp_path / "run", "--no-progress")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown TrainConfig keys ['batch_sizes']" in lines[0], proc.stderr


def test_a_crowd_standing_on_one_spot_trains_and_forecasts(tmp_path):
    # Degenerate but legal input: four tracks that stand still on one spot (a person annotated four times).
    # The repulsion between agents on the same spot had a gradient of 1 / eps and phase 1 crashed with NaN
    # parameters inside torch.distributions; the zero residual then made phase 2 a Normal of scale 0.
    for split in ("train", "val", "test"):
        (tmp_path / split).mkdir()
        rows = [(f, a, 1.0, 1.0) for f in range(0, 400, 10) for a in range(4)]
        np.savetxt(tmp_path / split / "still.txt", rows, fmt=["%d", "%d", "%.4f", "%.4f"])
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    out = tmp_path / "run"
    svi.main(["--data", str(tmp_path), "--config", str(cfg), "--phase1-steps", "3", "--phase2-steps", "2",
              "--out", str(out), "--no-progress"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert np.isfinite(metrics["test"]["phase1+2"]["ade"])
    assert np.isfinite(load_predictions(out / "predictions.npz").pred).all()


def test_fit_stops_with_one_line_when_a_parameter_becomes_non_finite(tmp_path, capsys):
    import pyro.distributions as dist

    from bnsp_pyro.errors import cli_errors
    from inference.fit import Checkpoint, PhaseSpec, fit

    class Tiny(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.tensor(1.0))

    tiny = Tiny()

    def model(_):
        pyro.module("tiny", tiny)
        loc = (tiny.w - tiny.w.detach()).abs().sqrt()  # 0 (finite loss) with a NaN gradient
        pyro.sample("x", dist.Normal(loc, 1.0), obs=torch.tensor(0.0))

    spec = PhaseSpec("phaseX", model, lambda _: None, [("all",)], 0.01, lambda step: None,
                     lambda: {"score": 0.0}, num_steps=5)

    @cli_errors
    def main(argv=None):
        fit(tiny, spec, Checkpoint(tmp_path / "c.pt", tiny), lambda *g: None, log=lambda *a: None, progress=False)

    with pytest.raises(SystemExit) as exc:
        main([])
    assert exc.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: [phaseX] parameter w became non-finite at SVI step 1"), err
    assert not (tmp_path / "c.pt").exists()  # nothing non-finite was checkpointed


# ---------------------------------------------------------------------------------------- predict
def test_predict_writes_predictions_and_posterior(cli_run, tmp_path):
    from inference.posterior import load_posterior, select_agent
    from inference.predict import main as predict_main

    proc, run = cli_run
    assert proc.returncode == 0
    assert (run / "goal_sampler.pt").is_file()
    out = tmp_path / "pred"
    res = predict_main(["--run", str(run), "--num-samples", "3", "--out", str(out), "--no-progress"])
    p = load_predictions(out / "predictions.npz")
    assert p.meta["goals"] == "model" and p.meta["neighbours"] == "predicted" and p.meta["selection"] == "best-of-k"
    assert p.pred.shape[1:] == (3, 12, 2) and np.isfinite(p.pred).all()
    dt = load_posterior(out / "posterior.nc")
    post = dt["posterior"]
    N = p.pred.shape[0]
    assert post["k_goal"].dims == ("chain", "draw", "agent", "step") and post["k_goal"].shape == (1, 3, N, 12)
    assert post["k_col"].dims == ("chain", "draw", "agent", "step", "neighbour")
    assert post["F_goal"].dims == ("chain", "draw", "agent", "step", "xy")
    assert post["k_env"].shape == (1, 3)
    assert dt["posterior_predictive"]["pos"].shape == (1, 3, N, 12, 2)
    assert dt["observed_data"]["pos"].shape == (N, 12, 2)
    # coordinates let a user pick one pedestrian by scene, window and id
    i = select_agent(dt, str(p.scene[5]), int(p.frame[5]), int(p.agent_id[5]))
    assert i == 5
    # the force draws are coefficient times direction: F_goal is parallel to k_goal * (goal direction),
    # so |F_goal| / |k_goal| is the same for every draw that shares the state at step 1
    np.testing.assert_allclose(dt["posterior_predictive"]["pos"].values[0, :, :, :, :].transpose(1, 0, 2, 3),
                               p.pred, rtol=1e-5, atol=1e-5)
    assert res["files"][0].endswith("predictions.npz")


def test_predict_oracle_and_per_step_oracle_are_labelled(cli_run, tmp_path, capsys):
    from inference.predict import main as predict_main

    _, run = cli_run
    predict_main(["--run", str(run), "--num-samples", "4", "--goals", "oracle", "--selection", "per-step-oracle",
                  "--out", str(tmp_path), "--no-progress", "--no-posterior"])
    p = load_predictions(tmp_path / "predictions.npz")
    assert p.meta["goals"] == "oracle" and p.meta["selection"] == "per-step-oracle" and p.pred.shape[1] == 1
    assert "ORACLE" in capsys.readouterr().out


def test_predict_num_candidates_reaches_the_goal_sampler(cli_run, tmp_path, monkeypatch, capsys):
    import inference.goals as goals_mod
    from inference.policy import load_policy
    from inference.predict import main as predict_main

    _, run = cli_run
    seen = []
    orig = goals_mod.sample_goals

    def spy(sampler, hist, valid, k, policy, **kw):
        seen.append(policy.num_candidates)
        return orig(sampler, hist, valid, k, policy, **kw)

    monkeypatch.setattr(goals_mod, "sample_goals", spy)
    predict_main(["--run", str(run), "--num-samples", "3", "--num-candidates", "40", "--out", str(tmp_path / "a"),
                  "--no-progress", "--no-posterior"])
    assert seen and set(seen) == {40}
    assert load_predictions(tmp_path / "a" / "predictions.npz").meta["goal_candidates"] == 40
    seen.clear()
    predict_main(["--run", str(run), "--num-samples", "3", "--out", str(tmp_path / "b"), "--no-progress",
                  "--no-posterior"])
    own = load_policy(run).num_candidates  # the run's policy.json
    assert set(seen) == {own} and own == TINY["policy_search"]["num_candidates"]
    assert load_predictions(tmp_path / "b" / "predictions.npz").meta["goal_candidates"] == own
    for bad, says in ((["--num-candidates", "0"], ">= 1"), (["--num-candidates", "50", "--goals", "oracle"], "model")):
        with pytest.raises(SystemExit) as e:
            predict_main(["--run", str(run), "--out", str(tmp_path / "c"), "--no-progress", *bad])
        assert e.value.code == 2 and says in capsys.readouterr().err


def test_predict_bad_run_dir_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "inference.predict", "--run", str(tmp_path / "nope")],
                          capture_output=True, text=True, env=ENV)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "config.json" in proc.stderr


def test_a_run_whose_physics_lacks_a_field_is_refused_with_one_line(cli_run, tmp_path, capsys):
    """A run made before a physics field existed must not forecast under today's default for it."""
    from inference.predict import main as predict_main

    run = tmp_path / "old"
    shutil.copytree(cli_run[1], run)
    cfg = json.loads((run / "config.json").read_text())
    del cfg["model"]["physics"]["anticipation_s"]
    (run / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(SystemExit) as e:
        predict_main(["--run", str(run), "--out", str(tmp_path / "p"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    assert "missing PhysicsConfig keys ['anticipation_s']" in err[0] and "retrain it" in err[0]


def test_a_run_saved_before_the_k_col_family_loads_with_the_normal_it_was_made_with():
    from bnsp_pyro.errors import DataError
    from inference.config import TrainConfig, from_dict, to_dict
    from models.bnsp import BNSP

    assert TrainConfig().model.priors.k_col_family == "lognormal"
    d = to_dict(TrainConfig())
    del d["model"]["priors"]["k_col_family"]
    cfg = from_dict(d, "old/config.json")
    assert cfg.model.priors.k_col_family == "normal" and BNSP(cfg.model).col_net.family == "normal"
    d["model"]["priors"]["k_col_family"] = "gamma"
    with pytest.raises(DataError, match=r"old/config.json: model.priors.k_col_family must be one of"):
        from_dict(d, "old/config.json")
    del d["model"]["priors"]["k_col_family"], d["model"]["priors"]["k_col_sd"]
    with pytest.raises(DataError, match=r"missing PriorConfig keys \['k_col_sd'\]"):
        from_dict(d, "old/config.json")


def test_a_run_saved_before_the_population_laws_and_the_one_step_likelihood_loads_as_it_was_made():
    """Runs trained before ``learn_population`` and ``phase1_likelihood`` existed had fixed priors and the rollout
    likelihood: their configs load so (and their checkpoints, without population parameters), today's default is
    the learned laws with the one-step likelihood."""
    from inference.config import TrainConfig, from_dict, to_dict
    from models.bnsp import BNSP

    assert TrainConfig().model.learn_population and TrainConfig().phase1_likelihood == "one_step"
    d = to_dict(TrainConfig())
    del d["model"]["learn_population"], d["phase1_likelihood"]
    cfg = from_dict(d, "old/config.json")
    assert cfg.model.learn_population is False and cfg.phase1_likelihood == "rollout"
    assert not any("population" in n for n, _ in BNSP(cfg.model).named_parameters())
    assert {"goal_population", "col_population"} <= {n for n, _ in BNSP(TrainConfig().model).named_parameters()}


def test_goal_line_baseline_uses_the_runs_goal_sampler(cli_run, crowd, tmp_path):
    from inference.baselines import main as baselines_main

    _, run = cli_run
    data, _ = crowd
    res = baselines_main(["--model", "goal-line", "--run", str(run), "--data", str(data), "--num-samples", "3",
                          "--out", str(tmp_path)])
    p = load_predictions(tmp_path / "predictions.npz")
    assert p.meta["goals"] == "model" and p.pred.shape[1:] == (3, 12, 2)
    # straight lines at constant speed from the last observed position
    steps = np.diff(np.concatenate([p.obs[:, None, -1:].repeat(3, 1), p.pred], 2), axis=2)  # [N, K, 12, 2]
    np.testing.assert_allclose(steps, steps[:, :, :1].repeat(12, 2), atol=1e-3)
    assert np.isfinite(res["experiments"][0]["ade"])


def test_test_goals_are_kept_and_reused_by_the_baseline_and_predict(cli_run, crowd, tmp_path, monkeypatch):
    """svi keeps its test goals (test_goals.npz); the goal-line baseline and inference.predict read them when their
    key matches, and drawing them again gives the very same goals, so the file changes no number."""
    from bnsp_pyro.data import load_split
    from inference.baselines import main as baselines_main
    import inference.goals as goals_mod
    from inference.config import load_config
    from inference.goals import TEST_GOALS_FILE, draw_run_goals, goals_key, load_test_goals
    from inference.policy import load_policy
    from inference.predict import main as predict_main

    proc, run0 = cli_run
    assert proc.returncode == 0 and f"{run0 / TEST_GOALS_FILE}" in proc.stdout
    run = tmp_path / "run"
    shutil.copytree(run0, run)
    data, _ = crowd
    cfg, pol = load_config(str(run / "config.json")), load_policy(run)
    test = load_split(str(data), "test")
    K = TINY["test_samples"]
    key = goals_key(run, test, cfg.goal, pol, K, cfg.seed, cfg.eval_chunk)
    kept = load_test_goals(run, key)
    assert kept is not None and kept.shape == (K, len(test), test.num_agents, 2)
    assert load_test_goals(run, {**key, "K": K + 1}) is None and load_test_goals(run, {**key, "seed": 9}) is None
    calls = []
    orig = goals_mod.sample_goals

    def spy(*a, **kw):
        calls.append(1)
        return orig(*a, **kw)

    monkeypatch.setattr(goals_mod, "sample_goals", spy)
    g, source = draw_run_goals(run, test, cfg, pol, K, log=lambda *a: None)
    assert not calls and TEST_GOALS_FILE in source and torch.equal(g, kept)
    args = ["--model", "goal-line", "--run", str(run), "--data", str(data), "--num-samples", str(K)]
    baselines_main([*args, "--out", str(tmp_path / "line_kept")])
    predict_main(["--run", str(run), "--num-samples", str(K), "--out", str(tmp_path / "pred_kept"), "--no-progress",
                  "--no-posterior"])
    assert not calls
    p_kept = load_predictions(tmp_path / "pred_kept" / "predictions.npz")
    assert TEST_GOALS_FILE in p_kept.meta["goals_from"]
    (run / TEST_GOALS_FILE).unlink()  # now drawn again, from the run's sampler with its seed and chunks
    g2, source2 = draw_run_goals(run, test, cfg, pol, K, log=lambda *a: None)
    assert calls and "drawn" in source2 and torch.equal(g2, kept)
    baselines_main([*args, "--out", str(tmp_path / "line_drawn")])
    kept_line, drawn_line = (load_predictions(tmp_path / d / "predictions.npz") for d in ("line_kept", "line_drawn"))
    np.testing.assert_array_equal(kept_line.pred, drawn_line.pred)
    predict_main(["--run", str(run), "--num-samples", str(K), "--out", str(tmp_path / "pred_drawn"), "--no-progress",
                  "--no-posterior"])
    np.testing.assert_array_equal(load_predictions(tmp_path / "pred_drawn" / "predictions.npz").pred, p_kept.pred)
    # --goal-seed: the run's own seed is the run's goals; another seed draws other goals from the same sampler,
    # while the rollouts' noise (--seed) stays as it was
    g_same, _ = draw_run_goals(run, test, cfg, pol, K, log=lambda *a: None, seed=cfg.seed)
    g_other, source_other = draw_run_goals(run, test, cfg, pol, K, log=lambda *a: None, seed=cfg.seed + 7)
    assert torch.equal(g_same, kept) and not torch.equal(g_other, kept) and "not the run's" in source_other
    predict_main(["--run", str(run), "--num-samples", str(K), "--out", str(tmp_path / "pred_gs"), "--no-progress",
                  "--no-posterior", "--goal-seed", str(cfg.seed + 7)])
    p_gs = load_predictions(tmp_path / "pred_gs" / "predictions.npz")
    assert p_gs.meta["goal_seed"] == cfg.seed + 7 and p_kept.meta["goal_seed"] == cfg.seed
    assert "not the run's" in p_gs.meta["goals_from"] and not np.array_equal(p_gs.pred, p_kept.pred)
    np.testing.assert_array_equal(p_gs.gt, p_kept.gt)
    proc = subprocess.run([sys.executable, "-m", "inference.predict", "--run", str(run), "--goals", "oracle",
                           "--goal-seed", "3"], capture_output=True, text=True, env=ENV)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "--goal-seed" in proc.stderr


def test_goal_line_gap_diagnostic(cli_run, tmp_path):
    """``benchmarks.goal_line_gap``: the goal order is a per-agent permutation, so the straight lines' best-of-K
    numbers agree exactly between decollided and unordered goals; n = 1 is the model as trained."""
    from benchmarks.goal_line_gap import main as gap_main

    _, run = cli_run
    res = gap_main(["--run", str(run), "--velocity-steps", "1,3", "--orders", "decollided,unordered",
                    "--out", str(tmp_path / "gap.json")])
    rows = {(r["order"], r["velocity_steps"]): r for r in res["rows"]}
    assert set(rows) == {(o, n) for o in ("decollided", "unordered") for n in (1, 3)}
    for n in (1, 3):
        assert rows["decollided", n]["line_ade"] == pytest.approx(rows["unordered", n]["line_ade"], abs=1e-6)
        assert rows["decollided", n]["line_fde"] == pytest.approx(rows["unordered", n]["line_fde"], abs=1e-6)
    assert all(np.isfinite(r["bnsp_ade"]) and 0 <= r["bnsp_collision"] <= 1 for r in res["rows"])
    assert sum(b["agents"] for b in res["rows"][0]["by_speed"]) == res["num_agents"]
    assert json.loads((tmp_path / "gap.json").read_text())["rows"] == res["rows"]
    proc = subprocess.run([sys.executable, "-m", "benchmarks.goal_line_gap", "--run", str(tmp_path / "none")],
                          capture_output=True, text=True, env=ENV)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "config.json" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "benchmarks.goal_line_gap", "--run", str(run), "--orders", "random"],
                          capture_output=True, text=True, env=ENV)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "random" in proc.stderr


def test_goal_line_baseline_without_run_is_one_line(crowd, tmp_path):
    data, _ = crowd
    proc = subprocess.run([sys.executable, "-m", "inference.baselines", "--model", "goal-line", "--data", str(data),
                           "--out", str(tmp_path)], capture_output=True, text=True, env=ENV)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and "--run" in proc.stderr


def test_real_data_slice_train_predict_evaluate_and_recompute(real_data, tmp_path):
    """End to end on real files: slices of the zara1 experiment (train: crowds_zara02, val and test:
    crowds_zara01, by frame range) in the user format; train tiny, predict with the default protocol and
    with the ground-truth-neighbours oracle, evaluate, and recompute ADE/FDE from the raw test file."""
    from bnsp_pyro.metrics import ade_fde
    from inference.evaluate import main as evaluate_main
    from inference.predict import main as predict_main

    src = {"train": (real_data / "eth_ucy/zara1/train/crowds_zara02_train.txt", 0, 1200),
           "val": (real_data / "eth_ucy/zara1/val/crowds_zara02_val.txt", None, None),
           "test": (real_data / "eth_ucy/zara1/test/crowds_zara01.txt", 0, 1500)}
    data = tmp_path / "zslice"
    for split, (path, lo, hi) in src.items():
        rows = np.loadtxt(path)
        if lo is not None:
            rows = rows[(rows[:, 0] >= lo) & (rows[:, 0] < hi)]
        (data / split).mkdir(parents=True)
        np.savetxt(data / split / "zara.txt", rows, fmt=["%d", "%d", "%.6f", "%.6f"], delimiter="\t")
    cfg = tmp_path / "tiny.json"
    # 200 goal candidates per member instead of 3000: the same pipeline (pooled members, the reducer), about a
    # tenth of the goal sampling that made this the slowest test (277 s on one idle core).
    cfg.write_text(json.dumps(TINY))
    run = tmp_path / "run"
    proc = _cli("--data", data, "--config", cfg, "--phase1-steps", 2, "--phase2-steps", 2, "--out", run,
                "--no-progress", timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out, gt_out = tmp_path / "pred", tmp_path / "pred_gt"
    predict_main(["--run", str(run), "--num-samples", "4", "--out", str(out), "--no-progress", "--no-posterior"])
    predict_main(["--run", str(run), "--num-samples", "4", "--out", str(gt_out), "--no-progress", "--no-posterior",
                  "--neighbours", "ground-truth"])
    p, q = load_predictions(out / "predictions.npz"), load_predictions(gt_out / "predictions.npz")
    assert p.meta["neighbours"] == "predicted" and not p.is_oracle()
    assert q.meta["neighbours"] == "ground-truth" and q.is_oracle()
    assert np.array_equal(p.gt, q.gt) and not np.allclose(p.pred, q.pred)
    # outside check: the ground truth and observations are the raw file's rows at those frames and ids
    raw = np.loadtxt(src["test"][0])
    raw = raw[raw[:, 0] < src["test"][2]]
    lookup = {(int(f), int(a)): (x, y) for f, a, x, y in raw}
    for i in range(0, len(p), max(len(p) // 25, 1)):
        for t in range(12):
            frame = int(p.frame[i]) + 10 * (8 + t)
            np.testing.assert_allclose(p.gt[i, t], lookup[(frame, int(p.agent_id[i]))], atol=1e-5)
        np.testing.assert_allclose(p.obs[i, 0], lookup[(int(p.frame[i]), int(p.agent_id[i]))], atol=1e-5)
    res = evaluate_main([str(out / "predictions.npz"), "--json", str(tmp_path / "m.json")])
    mine = ade_fde(torch.from_numpy(p.pred), torch.from_numpy(p.gt))
    row = res["files"][0]["all"]
    assert row["ade"] == pytest.approx(float(mine["ade"])) and row["fde"] == pytest.approx(float(mine["fde"]))
    assert 0 <= row["cov95"] <= 1 and np.isfinite(row["nll_kde"])


def test_seed_ensemble_is_one_batched_sampler_and_leaves_phases_1_and_2_unchanged(cli_run, crowd, tmp_path):
    """``goal.members = 2``: phase 0 trains both members as one batched model in one file (every weight with a
    leading member dim of 2), from RNG state that is put back afterwards, so phase 1 ends with the very parameters
    of the default run (one sampler; with phase1_schedule "algorithm1" only its first stage would, the collision
    stage rolling out to the sampler's draws); the test goals then come from both members. Raising the members of a trained run and resuming is a
    one-line error, not a silent retraining."""
    proc0, out0 = cli_run
    assert proc0.returncode == 0, proc0.stderr[-2000:]
    data, _ = crowd
    cfg = tmp_path / "ens.json"
    cfg.write_text(json.dumps({**TINY, "goal": {"members": 2}}))
    out = tmp_path / "ens"
    proc = _cli("--data", data, "--config", cfg, "--phase1-steps", 2, "--phase2-steps", 2, "--out", out,
                "--no-progress")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "a seed ensemble of 2 (seeds 0..1) trained as one batched model" in proc.stdout
    g = torch.load(out / "goal_sampler.pt", weights_only=True)["model"]
    single = torch.load(out0 / "goal_sampler.pt", weights_only=True)["model"]
    assert g.keys() == single.keys()
    assert all(g[k].shape == (2, *single[k].shape[1:]) and single[k].shape[0] == 1 for k in g)
    assert not torch.equal(g["dec.0.weight"][0], g["dec.0.weight"][1])
    a = torch.load(out / "checkpoint.pt", weights_only=True)["phases"]["phase1"]["best_model"]
    b = torch.load(out0 / "checkpoint.pt", weights_only=True)["phases"]["phase1"]["best_model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert not np.array_equal(load_predictions(out / "predictions.npz").pred, load_predictions(out0 / "predictions.npz").pred)
    from inference.policy import load_selection

    assert len(load_selection(out)["key"]["goal_samplers"]) == 2  # one fingerprint per member

    up = tmp_path / "upgraded"
    shutil.copytree(out0, up)
    saved = json.loads((up / "config.json").read_text())
    (up / "config.json").write_text(json.dumps({**saved, "goal": {**saved["goal"], "members": 2}}))
    proc = _cli("--resume", "--out", up, "--no-progress")
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert "goal_sampler.pt" in proc.stderr and "do not fit" in proc.stderr


def test_the_forecast_policy_is_chosen_on_validation_saved_and_used_by_predict(cli_run, tmp_path):
    """After phase 2 the run chooses its forecast policy on validation: the goal sampler's latent scale (endpoint
    error), then the goal gain c with the lowest validation best-of-K ADE (c = 1 listed first, so it wins ties) at the
    initial-velocity window n the history rule picks on the validation histories, for every n; ``policy.json`` holds
    them. The test forecast takes n from the test histories'
    backtest (the history rule) and c at that n; ``inference.predict`` of the test split takes the same
    (``--goal-gain`` and ``--velocity-steps`` override), and the meta of both prediction files names them. No module
    of the model holds any of it."""
    from bnsp_pyro.data import load_split
    from inference.forecast import seeded_windows
    from inference.policy import history_velocity_window, load_policy, load_selection
    from inference.predict import main as predict_main

    proc, run = cli_run
    data = json.loads((run / "config.json").read_text())["data"]
    assert proc.returncode == 0, proc.stderr[-2000:]
    search, pol, sel = TINY["policy_search"], load_policy(run), load_selection(run)
    rows = sel["goal_gain"]
    val_sub = seeded_windows(load_split(data, "val"), search["val_windows"], TINY.get("seed", 0))
    n_val = history_velocity_window(val_sub, tuple(search["velocity_steps"]))[0]
    assert sel["scored_at_n"] == n_val  # the gains are scored at the n the history rule picks on validation
    assert [(r["gain"], r["velocity_steps"]) for r in rows] == [(c, n_val) for c in search["goal_gains"]]
    assert sel["num_scored"] > 0 and all(r["num_agents"] == sel["num_scored"] for r in rows)
    best = min(rows, key=lambda r: r["ade"])["gain"]
    assert pol.goal_gains == {n: best for n in search["velocity_steps"]} and pol.velocity_steps is None
    assert len({r["ade"] for r in rows}) > 1  # the gain changes the forecast
    scales = {float(k): v for k, v in sel["latent_scale"].items()}
    assert set(scales) == set(search["latent_scales"]) and pol.latent_scale == min(scales, key=scales.get)
    assert pol.num_candidates == search["num_candidates"]
    state = torch.load(run / "checkpoint.pt", weights_only=True)["model"]
    assert not any("gain" in k or "velocity" in k or "latent_scale" in k for k in state)
    n_test, backtest = history_velocity_window(load_split(data, "test"), tuple(search["velocity_steps"]))
    c_test = pol.goal_gains[n_test]
    meta = load_predictions(run / "predictions.npz").meta
    assert (meta["goal_gain"], meta["velocity_steps"]) == (c_test, n_test)
    assert meta["velocity_backtest"] == {str(k): v for k, v in backtest.items()}
    assert f"goal gain c = {c_test:g}, initial velocity over n = {n_test}" in proc.stdout

    preds = {}
    for over in ((), ("--goal-gain", "3.0"), ("--velocity-steps", "7")):
        out = tmp_path / f"over_{'_'.join(over)}"
        predict_main(["--run", str(run), "--num-samples", "3", "--out", str(out), "--no-progress", "--no-posterior",
                      *over])
        preds[over] = load_predictions(out / "predictions.npz")
    base, by_gain, by_n = preds.values()
    assert (base.meta["goal_gain"], base.meta["velocity_steps"]) == (c_test, n_test)
    assert base.meta["velocity_backtest"] == meta["velocity_backtest"]  # the same split, the same histories
    assert (by_gain.meta["goal_gain"], by_gain.meta["velocity_steps"]) == (3.0, n_test)
    assert (by_n.meta["goal_gain"], by_n.meta["velocity_steps"]) == (1.0, 7)  # no gain chosen at n = 7
    assert "velocity_backtest" not in by_n.meta
    assert not np.allclose(base.pred, by_gain.pred) and not np.allclose(base.pred, by_n.pred)


def test_a_resumed_finished_run_forecasts_the_test_split_exactly_as_the_run_did(cli_run, tmp_path):
    """``--resume`` of a run whose forecasts were taken away (``benchmarks.accuracy --reforecast``) skips every
    trained phase and the policy choice, and writes the very same test forecast: the test stage is seeded."""
    proc, run = cli_run
    assert proc.returncode == 0
    again = tmp_path / "again"
    shutil.copytree(run, again)
    for f in ("metrics.json", "predictions.npz", "predictions_phase1.npz"):
        (again / f).unlink()
    proc = _cli("--resume", "--out", again, "--no-progress")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "[policy] already chosen on validation" in proc.stdout
    a, b = load_predictions(run / "predictions.npz"), load_predictions(again / "predictions.npz")
    for k in ("pred", "obs", "gt", "scene", "frame", "agent_id"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert {**a.meta, "run_id": "again"} == b.meta


@pytest.mark.parametrize("key, value, says", [
    ("goal_gains", [], "non-empty"), ("goal_gains", [1.0, 0.0], "> 0"), ("goal_gains", ["x"], "numbers"),
    ("velocity_steps", [], "non-empty"), ("velocity_steps", [1, 8], "between 1 and 7"),
    ("velocity_steps", [1, 1.5], "integer"), ("velocity_steps", ["x"], "integer"),
    ("latent_scales", [0.0], "> 0"), ("velocity_steps", [1, 5], "backtests windows up to 4")])
def test_bad_policy_search_exits_2_with_one_line(key, value, says, tmp_path, capsys):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"policy_search": {key: value}}))
    with pytest.raises(SystemExit) as exc:
        svi.main(["--config", str(cfg), "--out", str(tmp_path / "run"), "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0] and says in err[0], err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("budget", ["demo", "quick", "default"])
def test_budgets_scale_every_phase_and_the_policy_search(budget):
    """A named budget sets every phase's steps and the policy search; explicit step flags override it."""
    from inference.config import BUDGETS, budget_config

    cfg = budget_config(budget)
    if budget != "default":
        assert cfg.phase0_steps < 9000 and cfg.phase1_steps < 200 and cfg.phase2_steps < 600
        assert cfg.policy_search.size <= 6 and cfg.goal.members == 1
    args = svi.parse_args(["--budget", budget, "--phase1-steps", "7"])
    got = svi.resolve(args)
    assert got.phase1_steps == 7 and got.phase0_steps == cfg.phase0_steps and got.policy_search == cfg.policy_search
    assert set(BUDGETS) == {"demo", "quick", "default"}


def test_the_collision_stage_rolls_out_to_sampled_goals_seeded_by_the_step():
    """phase1_schedule "algorithm1": the collision stage's batches have each agent's goal replaced by one goal-sampler
    draw (seeded by the step, so a resume replays it); nothing else in the batch changes."""
    from bnsp_pyro.data.synthetic import synthetic_split
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.config import TrainConfig
    from inference.phases import _on_sampled_goals
    from models.bnsp import rollout_batch
    from models.goal_sampler import GoalSampler, GoalSamplerConfig

    win = synthetic_split("val")
    win = win.index(torch.arange(4))
    grid = grid_for_scenes(win.scenes)
    sampler = GoalSampler(GoalSamplerConfig(hist_hidden=(16,), feat_dim=8, enc_hidden=(16,), dec_hidden=(16,),
                                            z_dim=4)).eval()
    batches = _on_sampled_goals(lambda step: rollout_batch(win, grid), sampler, TrainConfig())
    true = rollout_batch(win, grid)
    g1, again, g2 = batches(1), batches(1).goal, batches(2).goal
    real = win.rolled
    assert g1.goal.shape == true.goal.shape and torch.isfinite(g1.goal).all()
    assert not torch.allclose(g1.goal[real], true.goal[real]) and torch.equal(g1.goal, again)
    assert not torch.equal(g1.goal, g2)
    assert torch.equal(g1.hist, true.hist) and torch.equal(g1.future, true.future)


def test_phase1_likelihood_picks_one_step_batches_by_group_and_refuses_unknown_values():
    """``phase1_likelihood``: "rollout" never restarts from the observed states, "one_step" always does, and
    "one_step_collision" only on the steps the alternation gives the Collision Network + q(k_env) (odd steps at
    ``alternate_every`` 1, pairs of steps at 2) or every step of a collision-only stage; the same windows either way."""
    from dataclasses import replace

    from bnsp_pyro.data.synthetic import synthetic_split
    from bnsp_pyro.errors import DataError
    from bnsp_pyro.obstacles import grid_for_scenes
    from inference.config import TrainConfig
    from inference.phases import Data, one_step_at, phase1_batches

    win = synthetic_split("val")
    data = Data(train=win, val=win, val_sub=win, test=win, grids={"train": grid_for_scenes(win.scenes)})
    tc = TrainConfig(batch_size=4)
    kinds = {lik: [one_step_at(replace(tc, phase1_likelihood=lik), s) for s in range(4)]
             for lik in ("rollout", "one_step", "one_step_collision")}
    assert kinds == {"rollout": [False] * 4, "one_step": [True] * 4, "one_step_collision": [False, True, False, True]}
    two = replace(tc, phase1_likelihood="one_step_collision", alternate_every=2)
    assert [one_step_at(two, s) for s in range(4)] == [False, False, True, True]
    assert one_step_at(two, 0, collision_only=True)
    b = phase1_batches(replace(tc, phase1_likelihood="one_step_collision"), data, "cpu")
    goal_step, col_step = b(2), b(3)
    assert goal_step.forced is None and col_step.forced is not None
    assert torch.equal(phase1_batches(tc, data, "cpu")(3).hist, col_step.hist)  # same windows, same order
    with pytest.raises(DataError, match="phase1_likelihood"):
        one_step_at(replace(tc, phase1_likelihood="teacher"), 0)
