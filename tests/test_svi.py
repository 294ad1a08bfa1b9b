"""``python -m inference.svi``: the CLI as a subprocess with tiny settings, resume after a kill, bad inputs.

The data are a small user-format crowd (``frame agent_id x y`` files in ``train/ val/ test/``) simulated
by the synthetic generator, so a whole run (both phases and the test evaluation) takes seconds.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pyro
import pytest
import torch

from bnsp_pyro.data.synthetic import SyntheticConfig, simulate_record
from bnsp_pyro.predictions import load_predictions
from inference import svi

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")

# seed, simulated seconds per split: enough for 16-50 20-frame windows each
SPLITS = {"train": (1, 30.0), "val": (2, 16.0), "test": (3, 16.0)}
TINY = {"batch_size": 4, "val_windows": 4, "val_samples": 1, "test_samples": 2, "eval_every": 2,
        "checkpoint_every": 1, "eval_chunk": 16}
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # threads thrash on a busy 2-core box


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def crowd(tmp_path_factory):
    """A ``train/ val/ test/`` folder of simulated tracks (metres, frame step 10) and a tiny config."""
    root = tmp_path_factory.mktemp("crowd")
    for split, (seed, seconds) in SPLITS.items():
        rec = simulate_record(SyntheticConfig(seed=seed, duration_s=seconds))
        (root / split).mkdir()
        rows = np.column_stack([rec.frame, rec.agent_id, rec.xy_px / SyntheticConfig.px_per_m])
        np.savetxt(root / split / "plaza.txt", rows, fmt=["%d", "%d", "%.4f", "%.4f"])
    cfg = root / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    return root, cfg


def _cli(*args, timeout=120):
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
    for name in ("config.json", "checkpoint.pt", "metrics.json", "predictions.npz", "predictions_phase1.npz"):
        assert (out / name).is_file(), name
    saved = json.loads((out / "config.json").read_text())
    assert saved["phase1_steps"] == 2 and saved["batch_size"] == TINY["batch_size"]
    assert saved["data"] == str(crowd[0])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["goals"] == "oracle" and metrics["phase1"]["step"] == 2 and metrics["phase2"]["step"] == 2
    for key in ("phase1", "phase1+2"):
        assert np.isfinite(metrics["test"][key]["ade"])
    pred = load_predictions(out / "predictions.npz")
    assert pred.meta["goals"] == "oracle" and pred.meta["K"] == TINY["test_samples"]
    assert pred.pred.shape[1] == TINY["test_samples"]
    ckpt = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ckpt["phases"]["phase1"]["done"] and ckpt["phases"]["phase2"]["done"]
    assert f"run directory: {out}" in proc.stdout
    assert f"wrote {out / 'config.json'}" in proc.stdout
    assert "oracle" in proc.stdout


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
    return torch.load(run / "checkpoint.pt", weights_only=False)["model"]


def test_resume_after_a_kill_continues_from_the_checkpoint(crowd, tmp_path, monkeypatch, capsys):
    data, cfg = crowd
    n1, kill_at = 5, 3
    argv = ["--data", str(data), "--config", str(cfg), "--phase1-steps", str(n1), "--phase2-steps", "2",
            "--no-progress"]
    step = pyro.infer.SVI.step
    calls = {"n": 0}

    def killed_after(self, *args, **kwargs):  # SIGINT arriving during SVI step kill_at + 1
        if calls["n"] == kill_at:
            raise KeyboardInterrupt
        calls["n"] += 1
        return step(self, *args, **kwargs)

    run = tmp_path / "run"
    monkeypatch.setattr(pyro.infer.SVI, "step", killed_after)
    with pytest.raises(SystemExit) as exc:
        svi.main([*argv, "--out", str(run)])
    assert exc.value.code == 130
    monkeypatch.undo()
    st = torch.load(run / "checkpoint.pt", weights_only=False)["phases"]["phase1"]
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
