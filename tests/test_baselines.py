"""Constant-velocity baselines and the evaluation CLI: closed forms, subprocess runs, real ETH/UCY numbers."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from bnsp_pyro.predictions import save_predictions
from inference import baselines, evaluate

REPO = Path(__file__).resolve().parents[1]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in [env.get("PYTHONPATH")] if p])
    return env


def _run(*args, cwd):
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=_env(), capture_output=True, text=True,
                          timeout=900)


def test_constant_velocity_closed_form():
    t = torch.arange(20, dtype=torch.float32)[:, None]
    world = torch.cat([0.5 * t + 1.0, -0.25 * t], -1)[None]  # [1, T, 2] straight line
    cv = baselines.constant_velocity(world)  # [1, 1, F, 2]
    assert cv.shape == (1, 1, 12, 2)
    torch.testing.assert_close(cv[0, 0], world[0, 8:])


def test_cv_sampled_rotates_keeping_speed_and_is_seeded():
    world = torch.randn(4, 3, 20, 2)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    s = baselines.constant_velocity(world, 20, math.radians(25), g())  # [4, 3, 20, F, 2]
    assert s.shape == (4, 3, 20, 12, 2)
    step = world[..., 7, :] - world[..., 6, :]
    torch.testing.assert_close((s[..., 0, :] - world[..., None, 7, :]).norm(dim=-1),
                               step.norm(dim=-1)[..., None].expand(-1, -1, 20), atol=1e-5, rtol=1e-5)
    assert torch.equal(s, baselines.constant_velocity(world, 20, math.radians(25), g()))
    ang = torch.atan2(*(s[..., 0, :] - world[..., None, 7, :]).unbind(-1)[::-1]) - torch.atan2(
        *step.unbind(-1)[::-1])[..., None]
    ang = torch.remainder(ang + math.pi, 2 * math.pi) - math.pi
    assert 15 < math.degrees(float(ang.std())) < 35  # 240 draws of N(0, 25 deg)


def _toy_folder(root: Path) -> Path:
    """A data folder with test/ holding 4 straight-line walkers over 30 frames (CV is exact)."""
    rows = []
    for s in range(30):  # sorted by frame, as the reader requires
        for aid in range(4):
            rows.append(f"{10 * s}\t{aid}\t{0.4 * s + aid:.6f}\t{0.1 * s * aid:.6f}")
    (root / "test").mkdir(parents=True)
    (root / "test" / "toy.txt").write_text("\n".join(rows) + "\n")
    return root


def test_baseline_and_evaluate_cli_subprocess(tmp_path):
    data = _toy_folder(tmp_path / "toy")
    out = tmp_path / "out"
    r = _run("inference.baselines", "--model", "cv", "--data", str(data), "--out", str(out), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    npz = out / "predictions.npz"
    assert str(npz) in r.stdout
    r = _run("inference.evaluate", str(npz), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    js = out / "predictions_metrics.json"
    assert f"wrote {js}" in r.stdout
    res = json.loads(js.read_text())
    row = res["files"][0]["all"]
    assert row["agents"] == 11 * 4 and row["ade"] == pytest.approx(0, abs=1e-5)  # 11 windows x 4 walkers
    assert res["files"][0]["meta"]["goals"] == "none" and not res["oracle"]
    # sampled, K = 5: best-of-K never worse than the sample mean
    r = _run("inference.baselines", "--model", "cv-sampled", "--num-samples", "5", "--data", str(data),
             "--out", str(tmp_path / "s"), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    res = evaluate.main([str(tmp_path / "s" / "predictions.npz"), "--json", str(tmp_path / "s.json")])
    row = res["files"][0]["all"]
    assert row["K"] == 5 and 0 < row["ade"] <= row["ade_mean"] and row["fde"] <= row["fde_mean"]


def test_cli_bad_inputs_exit_2(tmp_path, capsys):
    bad = tmp_path / "predictions.npz"
    bad.write_text("nonsense")
    r = _run("inference.evaluate", str(bad), cwd=tmp_path)
    assert r.returncode == 2 and r.stderr.startswith("error: ") and len(r.stderr.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as err:
        baselines.main(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    stderr = capsys.readouterr().err
    assert err.value.code == 2 and stderr.startswith("error: ") and len(stderr.strip().splitlines()) == 1


def _hand_file(path, goals="model", selection="best-of-k"):
    """Two windows of scene 's' (frames 0 and 10); window 0 has 3 agents, one pair 0.3 m apart at one step."""
    gt = np.zeros((4, 12, 2), np.float32)
    gt[0, :, 0], gt[1, :, 0], gt[2, :, 0], gt[3, :, 0] = 0.0, 5.0, 20.0, 40.0
    pred = np.repeat(gt[:, None], 2, 1)  # [4, K=2, 12, 2]
    pred[1, 0, 6, 0] = 0.3  # sample 0: agent 1 comes within 0.3 m of agent 0
    pred[1, 1, :, 1] = 1.0  # sample 1: agent 1 shifted by 1 m (error 1 every step)
    return save_predictions(path, pred, np.zeros((4, 8, 2)), gt, ["s", "s", "s", "s"], [0, 0, 0, 10],
                            [1, 2, 3, 1], {"units": "m", "goals": goals, "neighbours": "predicted",
                                           "selection": selection, "run_id": "hand"})


def test_evaluate_reconstructs_windows_for_collisions(tmp_path, capsys):
    res = evaluate.main([str(_hand_file(tmp_path / "a" / "predictions.npz"))])
    f = res["files"][0]
    row = f["all"]
    assert row["agents"] == 4 and row["windows"] == 1  # the frame-10 window has a single agent
    assert row["collision"] == pytest.approx((1 / 3 + 0) / 2)  # sample 0: 1 of 3 pairs; sample 1: none
    assert row["collision_gt"] == 0.0
    # agent 1: sample 0 errs 4.7 m at one step (ADE 4.7/12, FDE 0), sample 1 errs 1 m throughout (ADE 1, FDE 1)
    assert row["ade"] == pytest.approx(4.7 / 12 / 4, rel=1e-5) and row["fde"] == pytest.approx(0.0, abs=1e-7)
    assert row["ade_mean"] == pytest.approx((4.7 / 12 + 1.0) / 2 / 4, rel=1e-5)
    assert row["fde_mean"] == pytest.approx(0.5 / 4, rel=1e-5)
    assert f["experiment"] == "a" and Path(res["json"]) == tmp_path / "a" / "predictions_metrics.json"
    assert "ORACLE" not in capsys.readouterr().out


def test_evaluate_flags_oracles_and_averages_files(tmp_path, capsys):
    a = _hand_file(tmp_path / "x" / "eth" / "predictions.npz")
    b = _hand_file(tmp_path / "x" / "hotel" / "predictions.npz", goals="oracle", selection="per-step-oracle")
    res = evaluate.main([str(a), str(b)])
    out = capsys.readouterr().out
    assert "ORACLE" in out and res["oracle"] and res["average"]["oracle"]
    assert res["average"]["ade_mean"] == pytest.approx(res["files"][0]["all"]["ade_mean"])
    assert Path(res["json"]) == tmp_path / "x" / "predictions_metrics.json"
    saved = json.loads(Path(res["json"]).read_text())
    assert saved["average"]["files"] == 2 and [f["experiment"] for f in saved["files"]] == ["eth", "hotel"]


# Required result (brief): deterministic CV on the ETH/UCY test splits, metres.
CV_EXPECTED = {"eth": (181, 0.995, 2.234), "hotel": (1053, 0.323, 0.617), "univ": (24334, 0.524, 1.165),
               "zara1": (2253, 0.431, 0.960), "zara2": (5833, 0.326, 0.728)}


def test_cv_reproduces_zara1_on_real_data(real_data, tmp_path):
    res = baselines.main(["--model", "cv", "--data", "eth_ucy:zara1", "--out", str(tmp_path)])
    r = res["experiments"][0]
    n, ade, fde = CV_EXPECTED["zara1"]
    assert r["agents"] == n
    assert round(r["ade"], 3) == ade and round(r["fde"], 3) == fde
    ev = evaluate.main([r["path"]])["files"][0]["all"]
    assert round(ev["ade"], 3) == ade and round(ev["fde"], 3) == fde


def test_evaluate_never_writes_its_metrics_to_the_filesystem_root(tmp_path):
    """Files whose only common folder is ``/`` get their metrics beside the first file, not in ``/``."""
    first = str(tmp_path / "a" / "predictions.npz")
    assert evaluate.default_json_path([first, "/x/predictions.npz"]) == tmp_path / "a" / "predictions_metrics.json"
    assert evaluate.default_json_path([first, str(tmp_path / "b" / "p.npz")]) == tmp_path / "predictions_metrics.json"
