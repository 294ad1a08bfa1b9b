"""Calibration metrics against known answers, the figure functions, and ``python -m inference.diagnostics``.

The CLI tests train a tiny run the way ``tests/test_svi.py`` does (a simulated ``train/ val/ test/``
folder and a tiny config, a few SVI steps), then run ``inference.predict`` on it.
"""
from __future__ import annotations

import subprocess
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from bnsp_pyro import plots  # noqa: E402
from inference import diagnostics as D  # noqa: E402

pytestmark = [pytest.mark.filterwarnings("ignore:.*requires_grad=False"),
              pytest.mark.filterwarnings("ignore::DeprecationWarning"),
              pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")]

SPLITS = {"train": (1, 30.0), "val": (2, 16.0), "test": (3, 16.0)}
from conftest import ENV, tiny_config, write_crowd


def make_tiny_run(root):
    """Simulated crowd folder + a 2+2-step run + ``inference.predict`` (K = 4): the run directory."""
    from inference import svi
    from inference.predict import main as predict_main

    data = write_crowd(root / "crowd", SPLITS)
    tiny_config(root / "tiny.json", test_samples=3)
    run = root / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        svi.main(["--data", str(data), "--config", str(root / "tiny.json"), "--phase1-steps", "2",
                  "--phase2-steps", "2", "--out", str(run), "--no-progress"])
        predict_main(["--run", str(run), "--num-samples", "4", "--no-progress"])
    finally:
        torch.set_num_threads(threads)
    return run


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    return make_tiny_run(tmp_path_factory.mktemp("diag"))


# ------------------------------------------------------------------------------------ calibration
def _gaussian_predictive(rng, N=200, K=20, F=12, scale=1.0):
    """Samples and truths drawn i.i.d. from one random 2-D Gaussian per (agent, step)."""
    mean = rng.normal(0, 5, (N, 1, F, 2))
    A = rng.normal(0, 1, (N, 1, F, 2, 2))
    z = rng.normal(size=(N, K + 1, F, 2))
    x = mean + np.einsum("...ij,...j->...i", A, z)
    samples, truth = x[:, :K], x[:, K]
    centre = samples.mean(1, keepdims=True)
    return centre + scale * (samples - centre), truth, A[:, 0]


@pytest.mark.parametrize("method", ["gaussian", "rank"])
@pytest.mark.parametrize("K", [5, 20])
def test_coverage_of_a_known_gaussian_equals_its_nominal_level(method, K):
    rng = np.random.default_rng(0)
    samples, truth, _ = _gaussian_predictive(rng, N=400, K=K)
    levels = np.array([0.5, 0.8, 0.95])
    cov = D.central_region_coverage(samples, truth, levels, method)
    n = truth.shape[0] * truth.shape[1]  # independent (agent, step) cells
    se = np.sqrt(levels * (1 - levels) / n)
    assert np.all(np.abs(cov - levels) < 4 * se + 1e-3), (cov, levels)
    per_step = D.central_region_coverage(samples, truth, levels, method, per_step=True)
    assert per_step.shape == (3, 12) and np.allclose(per_step.mean(1), cov)


def test_over_and_under_dispersed_samples_leave_the_diagonal():
    rng = np.random.default_rng(1)
    narrow, truth, _ = _gaussian_predictive(rng, K=20, scale=0.5)
    wide, truth2, _ = _gaussian_predictive(np.random.default_rng(1), K=20, scale=2.0)
    for method in ("gaussian", "rank"):
        assert D.central_region_coverage(narrow, truth, [0.8], method)[0] < 0.6
        assert D.central_region_coverage(wide, truth2, [0.8], method)[0] > 0.95


def test_gaussian_threshold_tends_to_chi2_and_needs_three_samples():
    q = np.array([0.5, 0.9])
    np.testing.assert_allclose(D.gaussian_threshold(q, 10 ** 6), D.gaussian_threshold(q, None), rtol=1e-4)
    np.testing.assert_allclose(D.gaussian_threshold(0.5, None), 2 * np.log(2))
    with pytest.raises(ValueError):
        D.gaussian_threshold(0.5, 2)


def test_kde_nll_of_a_known_gaussian_matches_its_expected_log_density():
    rng = np.random.default_rng(2)
    K = 800
    samples, truth, A = _gaussian_predictive(rng, N=100, K=K, F=3)
    cov = A @ np.swapaxes(A, -1, -2)  # [N, F, 2, 2]
    bw = K ** (-1 / 3)  # Scott's rule: the KDE is about N(mean, cov (1 + bw)) for a Gaussian
    expected = np.mean(np.log(2 * np.pi) + 0.5 * np.linalg.slogdet(cov * (1 + bw))[1] + 1 / (1 + bw))
    got = D.kde_nll(samples, truth)
    assert got["per_step"].shape == (3,)
    assert abs(got["nll"] - expected) < 0.15, (got["nll"], expected)


def test_calibration_dict_and_table():
    rng = np.random.default_rng(3)
    samples, truth, _ = _gaussian_predictive(rng, N=20, K=6)
    cal = D.calibration(samples, truth)
    assert cal["K"] == 6 and len(cal["gaussian"]) == len(D.GRID) and np.isfinite(cal["kde_nll"])
    assert "gaussian" not in D.calibration(samples[:, :2], truth)  # K < 3: no region
    table = D.calibration_table({"a": cal})
    assert list(table.index) == ["a"] and "gaussian 80%" in table.columns


# ------------------------------------------------------------------------------------ figures
def _agent_arrays(rng, K=6, F=12, Nn=4):
    hist = np.cumsum(rng.normal(1, 0.1, (8, 2)), 0)
    samples = hist[-1] + np.cumsum(rng.normal(1, 0.3, (K, F, 2)), 1)
    forces = {"F_goal": rng.normal(0, 3, (K, F, 2)), "F_col": rng.normal(0, 1, (K, F, 2)), "F_env": np.zeros((K, F, 2))}
    nid = np.where(rng.random((K, F, Nn)) < 0.5, rng.integers(0, 3, (K, F, Nn)), -1)
    k_col = np.where(nid >= 0, rng.normal(50, 10, (K, F, Nn)), np.nan)
    return dict(history=hist, samples=samples, forces=forces, truth=samples[0], k_goal=rng.normal(1.1, 0.1, (K, F)),
                k_col=k_col, neighbour_id=nid, k_env=rng.normal(65, 5, K),
                neighbours=hist[None] + rng.normal(0, 3, (3, 1, 2)))


def test_figure_functions_return_figures(tmp_path):
    rng = np.random.default_rng(4)
    a = _agent_arrays(rng)
    image = rng.random((60, 80))
    figs = [plots.explanation_figure(**a, title="synthetic"),
            plots.explanation_figure(**{**a, "neighbours": None, "neighbour_id": None}, image=image, image_frame=True),
            plots.aleatoric_vs_epistemic_figure(a["samples"] * 0.9, a["samples"], a["history"], a["truth"]),
            plots.coverage_figure(D.GRID, [np.asarray(D.GRID) ** 1.5, D.GRID], labels=["over", "ok"]),
            plots.force_comparison_figure({"a": a["forces"], "b": {"goal": a["forces"]["F_goal"]}}),
            plots.final_position_figure(a["samples"][None].repeat(3, 0), a["samples"][:3]),
            plots.counterfactual_figure(a["samples"], a["samples"] + 0.5, a["history"], a["truth"], removed="neighbour 3",
                                        shift=0.5, removed_history=a["neighbours"][0],
                                        force_per_step=rng.normal(5, 1, (6, 12))),
            plots.counterfactual_figure(a["samples"], a["samples"], a["history"], a["truth"], removed="the environment",
                                        shift=0.0)]
    for k, fig in enumerate(figs):
        assert isinstance(fig, Figure)
        fig.savefig(tmp_path / f"{k}.png")  # drawing (layout, aspect) raises no error
        plt.close(fig)


# ------------------------------------------------------------------------------------ a tiny run
def test_cli_writes_figures_and_index(tiny_run, capsys):
    res = D.main(["--run", str(tiny_run), "--num-agents", "2"])
    out = tiny_run / "figures"
    assert res["out"] == str(out) and len(res["agents"]) == 2
    pngs = sorted(p.name for p in out.glob("*.png"))
    for name in ("coverage.png", "k_goal_forest.png", "k_env_dist.png", "ppc_speed.png"):
        assert name in pngs
    assert sum(p.startswith("explain_") for p in pngs) == 2
    assert sum(p.startswith("aleatoric_vs_epistemic_") for p in pngs) == 2
    index = (out / "index.md").read_text()
    cf = sum(p.startswith("counterfactual_") for p in pngs)  # or a note says why not (no neighbour)
    assert cf >= 1 and cf + index.count("counterfactual skipped") == 2
    assert "## Calibration" in index and "KDE NLL" in index and "k_goal" in index
    for p in pngs:
        assert f"({p})" in index and (out / p).stat().st_size > 5000
    assert (out / "summary.csv").is_file()
    cal = res["calibration"]["phase 1+2"]
    assert cal["K"] == 4 and all(0 <= c <= 1 for c in cal["gaussian"])
    assert f"to {out}" in capsys.readouterr().out
    # the strongest collision force is picked first
    strength = D.collision_strength(D.load_run_diagnostics(tiny_run, load_data=False))
    assert res["agents"][0] == D.load_run_diagnostics(tiny_run, load_data=False).label(int(strength.argmax()))


def test_cli_explains_a_named_agent(tiny_run, tmp_path):
    ctx = D.load_run_diagnostics(tiny_run, load_data=False)
    label = ctx.label(3)
    res = D.main(["--run", str(tiny_run), "--agent", label, "--no-reforecast", "--out", str(tmp_path)])
    assert res["agents"] == [label]
    assert (tmp_path / f"explain_{label.replace(':', '_')}.png").is_file()
    assert not list(tmp_path.glob("aleatoric_vs_epistemic_*")) and not list(tmp_path.glob("counterfactual_*"))


def test_coefficient_bands_are_the_runs_learned_population_laws(tiny_run, tmp_path):
    """The grey bands behind k_goal and k_col are the laws the run learned (read from its checkpoint), not the
    configured priors; a run with fixed priors draws its config's priors."""
    import json
    import math

    from bnsp_pyro.io import load_checkpoint
    from bnsp_pyro.nets import K_COL_PRIOR_MEAN, K_COL_PRIOR_SD, K_GOAL_PRIOR_MEAN, K_GOAL_PRIOR_SD

    state = load_checkpoint(tiny_run / "checkpoint.pt")["model"]
    (a, b), (c, d) = state["goal_population"].tolist(), state["col_population"].tolist()
    assert max(abs(a), abs(b), abs(c), abs(d)) > 0  # the two training steps moved them off the prior
    laws = D.coefficient_laws(tiny_run)
    assert laws["law"] == "population law" and laws["k_col_family"] == "lognormal"
    assert laws["k_goal"] == pytest.approx((K_GOAL_PRIOR_MEAN + K_GOAL_PRIOR_SD * a, K_GOAL_PRIOR_SD * math.exp(b)))
    s0 = math.sqrt(math.log1p((K_COL_PRIOR_SD / K_COL_PRIOR_MEAN) ** 2))  # the lognormal prior's (loc, scale)
    loc, scale = math.log(K_COL_PRIOR_MEAN) - s0 ** 2 / 2 + s0 * c, s0 * math.exp(d)
    mean = math.exp(loc + scale ** 2 / 2)
    assert laws["k_col"] == pytest.approx((mean, mean * math.sqrt(math.expm1(scale ** 2))))

    ctx = D.load_run_diagnostics(tiny_run, load_data=False)
    view = D.agent_view(ctx, 0)
    assert view["k_goal_prior"] == laws["k_goal"] and view["prior_law"] == "population law"
    fig = plots.explanation_figure(**view)
    goal_axis = next(ax for ax in fig.axes if ax.get_ylabel() == "k_goal [1/s]")
    labels = goal_axis.get_legend_handles_labels()[1]
    assert "k_goal population law 90%" in labels and not any("prior" in t for t in labels)
    band = goal_axis.patches[0]  # axhspan: a rectangle spanning the axes in x, the band in data y
    lo, hi = band.get_y(), band.get_y() + band.get_height()
    m, sd = laws["k_goal"]
    assert (lo, hi) == pytest.approx((m - 1.645 * sd, m + 1.645 * sd), rel=1e-5)
    plt.close(fig)

    cfg = json.loads((tiny_run / "config.json").read_text())
    cfg["model"]["learn_population"] = False
    cfg["model"].setdefault("priors", {})["k_goal_mean"] = 0.7
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    fixed = D.coefficient_laws(tmp_path)  # no checkpoint needed: the config's priors
    assert fixed["law"] == "prior" and fixed["k_goal"] == (0.7, K_GOAL_PRIOR_SD)
    assert fixed["k_col"] == (K_COL_PRIOR_MEAN, K_COL_PRIOR_SD)


def test_unknown_agent_exits_2_with_one_line(tiny_run, capsys):
    with pytest.raises(SystemExit) as exc:
        D.main(["--run", str(tiny_run), "--agent", "nowhere:1:2"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere" in err[0]


def test_run_without_predictions_says_run_predict(tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit) as exc:
        D.main(["--run", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "inference.predict" in err[0]


def test_bad_run_dir_subprocess_exits_2_with_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "inference.diagnostics", "--run", str(tmp_path / "nope")],
                          capture_output=True, text=True, env=ENV, timeout=300)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "nope" in lines[0], proc.stderr


def test_counterfactual_for_a_named_neighbour_and_the_environment(tiny_run):
    """The default removal is the most-attributed neighbour; naming her id gives the same counterfactual, the
    environment removal keeps the same factual samples, and an id outside her window is one clear error."""
    import torch

    ctx = D.load_run_diagnostics(tiny_run)
    i = D.pick_agents(ctx, 1)[0]
    cf = D.counterfactual_for(ctx, i)
    named = D.counterfactual_for(ctx, i, remove=cf.removed)
    assert named.removed == cf.removed and torch.equal(named.counterfactual, cf.counterfactual)
    env = D.counterfactual_for(ctx, i, remove="environment")
    assert torch.equal(env.factual, cf.factual) and env.attribution is None
    from bnsp_pyro.errors import DataError

    with pytest.raises(DataError, match="is not in the window"):
        D.counterfactual_for(ctx, i, remove=987654)


def test_faithfulness_benchmark_writes_json_and_markdown(tiny_run, tmp_path, capsys):
    """``python -m benchmarks.counterfactual`` on the tiny run: every scored agent is either scored or counted as
    having fewer than two neighbours; a folder that is no run is one clear error."""
    import json

    from benchmarks.counterfactual import main as cf_main

    res = cf_main(["--run", str(tiny_run), "--out", str(tmp_path)])
    row = res["rows"][0]
    pred = D.load_run_diagnostics(tiny_run, load_data=False).pred
    assert row["agents"] + row["agents_without_two_neighbours"] == len(pred)
    assert json.loads((tmp_path / "counterfactual.json").read_text())["rows"][0]["agents"] == row["agents"]
    assert "top moves her more" in (tmp_path / "counterfactual.md").read_text()
    assert f"wrote {tmp_path / 'counterfactual.json'}" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        cf_main(["--run", str(tmp_path), "--out", str(tmp_path / "x")])
    assert err.value.code != 0 and "not a run directory" in capsys.readouterr().err
