"""The Python API (``inference.Forecaster``): the README's example runs as written, and it gives the very samples
``inference.predict`` writes for the same run, seed and window."""
from __future__ import annotations

import re
import shutil

import numpy as np
import pandas as pd
import pytest

from bnsp_pyro.errors import DataError
from bnsp_pyro.predictions import load_predictions
from conftest import tiny_config, write_crowd

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")


def _walkers(path, n: int = 5, frames: int = 20):
    """One test window: ``n`` pedestrians crossing, every one present in all ``frames`` frames (metres)."""
    rows = []
    for a in range(n):
        for s in range(frames):
            t = 0.4 * s
            x = 2.0 + 1.2 * t if a % 2 == 0 else 14.0 - 1.1 * t
            y = 3.0 + 1.5 * a + 0.05 * np.sin(t + a)
            rows.append((10 * s, 10 + a, x, y))
    rows = np.round(np.asarray(sorted(rows)), 4)  # by frame, then agent; as written
    np.savetxt(path, rows, fmt=["%d", "%d", "%.4f", "%.4f"])
    return rows


@pytest.fixture(scope="module")
def api_run(tmp_path_factory):
    from inference import svi

    root = tmp_path_factory.mktemp("api")
    data = write_crowd(root / "crowd")
    shutil.rmtree(data / "test")
    (data / "test").mkdir()
    rows = _walkers(data / "test" / "walk.txt")
    run = root / "run"
    svi.main(["--data", str(data), "--config", str(tiny_config(root / "tiny.json")), "--phase1-steps", "2",
              "--phase2-steps", "2", "--out", str(run), "--no-progress"])
    return run, rows


def _readme_example() -> str:
    from bnsp_pyro.data.paths import REPO_ROOT

    text = (REPO_ROOT / "README.md").read_text()
    section = text[text.index("## Python API"):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_the_readme_example_runs_and_gives_the_samples_of_inference_predict(api_run, tmp_path, monkeypatch):
    from inference.predict import main as predict_main

    run, rows = api_run
    obs = rows[rows[:, 0] < 80]  # the first 8 frames: what a user knows at the last one
    pd.DataFrame(obs, columns=["frame", "agent_id", "x", "y"]).astype({"frame": int, "agent_id": int}).to_csv(
        tmp_path / "my_tracks.csv", index=False)
    code = _readme_example().replace('"runs/zara1"', repr(str(run)))
    assert len(code.strip().splitlines()) <= 12
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    out = scope["out"]
    K, N = 20, 5
    assert out.samples.shape == (K, N, 12, 2) and out.samples.dtype == np.float32
    assert list(out.agent_id) == [10, 11, 12, 13, 14]
    assert out.forces["F_col"].shape == (K, N, 12, 2) and out.coefficients["k_goal"].shape == (K, N, 12)
    assert out.coefficients["k_col"].shape[:3] == (K, N, 12) and out.coefficients["k_env"].shape == (K,)
    # the CLI on the same run, seed and window (the test split is that one window)
    predict_main(["--run", str(run), "--num-samples", str(K), "--seed", "0", "--out", str(tmp_path / "cli"),
                  "--no-progress", "--no-posterior"])
    p = load_predictions(tmp_path / "cli" / "predictions.npz")
    assert list(p.agent_id) == list(out.agent_id)
    np.testing.assert_array_equal(p.pred, out.samples.transpose(1, 0, 2, 3))
    # a numpy array works too, and another seed draws other samples
    again = scope["fc"].predict(obs, num_samples=K, seed=0)
    np.testing.assert_array_equal(again.samples, out.samples)
    assert not np.array_equal(scope["fc"].predict(obs, num_samples=K, seed=1).samples, out.samples)


def test_bad_tracks_and_runs_give_one_line_errors(api_run, tmp_path):
    from inference import Forecaster

    run, rows = api_run
    fc = Forecaster.load(run)
    for bad, says in ((rows[:, :3], "frame, agent_id, x, y"), (rows[rows[:, 0] < 30], "distinct frames"),
                      (np.vstack([rows, rows[-1:]]), "twice"), (pd.DataFrame({"frame": [1]}), "missing columns")):
        with pytest.raises(DataError, match=says) as e:
            fc.predict(bad)
        assert "\n" not in str(e.value)
    with pytest.raises(DataError, match="config.json"):
        Forecaster.load(tmp_path)
