"""benchmarks/experiments: the simulator (tiny versions), the ablation switches, specs, and the CLIs' errors.

The trained-model runs themselves take minutes to hours (their results are committed under
benchmarks/results/experiments/); here an untrained BNSP (its guide outputs the priors, no repulsion yet)
stands in, which is enough to test the machinery: spawning, the time loop, stability, the metrics.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from benchmarks.experiments import common
from benchmarks.experiments import simulation as sim
from benchmarks.experiments.ablations import COEFFICIENTS, CoefficientSwitch, coefficient_of
from bnsp_pyro.data.synthetic import synthetic_split
from bnsp_pyro.errors import DataError
from bnsp_pyro.obstacles import grid_for_scenes, obstacle_points
from inference.forecast import forecast
from models import sites as S
from models.bnsp import BNSP

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
RADIUS = 7.5  # px, the SDD disc


# ---------------------------------------------------------------------------------------------- simulator
def plaza_map(rows=240, cols=320, block=(100, 80, 220, 160)) -> sim.SceneMap:
    """An open plaza with one rectangular obstacle in the middle (x0, y0, x1, y1 px)."""
    walk = np.ones((rows, cols), np.uint8)
    x0, y0, x1, y1 = block
    walk[y0:y1, x0:x1] = 0
    w = torch.as_tensor(walk != 0)
    return sim.SceneMap(name="plaza", walkable=w, clear=sim.clear_of_obstacles(w, 10.0),
                        near_walkable=sim._dilate(w, RADIUS), obstacles=obstacle_points(walk), image=None,
                        radius=RADIUS, speeds=np.array([18.0, 22.0, 25.0]))


@pytest.fixture(scope="module")
def tiny_runs():
    m = plaza_map()
    cfg = sim.SimConfig(hnp=16, duration_s=30.0, spawn_batches=4, candidates=4000)
    torch.manual_seed(0)
    model = BNSP().eval()
    runs = {name: sim.simulate(m, cfg, mdl) for name, mdl in (("bnsp", model), ("cv", None))}
    return m, cfg, {**runs, "model": model}


def test_tiny_simulation_runs_30_s_stably_and_spawns_everyone(tiny_runs):
    m, cfg, runs = tiny_runs
    steps = int(round(cfg.duration_s / 0.4))
    for name in ("bnsp", "cv"):
        res, out = runs[name]
        assert out["pos"].shape == (steps + 1, cfg.hnp, 2) and out["present"].shape == (steps + 1, cfg.hnp)
        assert res["non_finite"] == 0 and bool(torch.isfinite(out["pos"]).all()), name
        assert res["max_present"] == cfg.hnp, name  # everyone entered before anyone arrived
        assert res["agents_off_walkable_2_steps"] == 0, name
        t_in, p_in = out["entry_step"], out["entry"]
        assert bool((t_in >= 0).all())
        gap = cfg.spawn_gap * 2 * RADIUS
        d = (p_in[:, None] - p_in[None]).norm(dim=-1) + torch.eye(cfg.hnp) * 1e9
        assert bool((d[t_in[:, None] == t_in[None]] >= gap).all()), "agents of one batch entered overlapping"
        before = out["pos"][t_in]  # [A(new), A, 2]: everyone's position when the agent entered
        there = out["present"][t_in]  # [A(new), A]
        d_old = (p_in[:, None] - before).norm(dim=-1)
        assert bool((d_old[there] >= gap).all()), "an agent entered on top of someone already there"
        assert 0 <= res["mean_rate"] <= 1 and len(res["intervals"]) == 3


def test_simulation_is_reproducible_and_moves_towards_goals(tiny_runs):
    m, cfg, runs = tiny_runs
    for name, mdl in (("cv", None), ("bnsp", runs["model"])):
        _, again = sim.simulate(m, cfg, mdl)
        assert torch.equal(again["pos"], runs[name][1]["pos"]), name
    res, out = runs["bnsp"]
    sim_ = sim.Simulator(m, cfg, None)
    p0 = out["entry"]
    # After 30 s everyone is nearer to some far entrance-goal endpoint than at entry: the goal force works.
    moved = (out["pos"][-1] - p0).norm(dim=-1)
    assert float(moved.min()) > 0.5 * float(min(m.speeds)) * 10 * 0.4
    assert sim_.pairs[0].shape[0] >= cfg.hnp


def test_interval_collisions_count_pairs_present_together():
    T, A = 41, 3
    pos = torch.zeros(T, A, 2)
    pos[:, 0, 0] = torch.linspace(0, 400, T)  # agent 0 walks along x
    pos[:, 1, 0] = 200.0  # agent 1 stands where agent 0 passes at step 20 (8 s)
    pos[:, 2, 0] = 1000.0
    present = torch.ones(T, A, dtype=torch.bool)
    r = sim.interval_collisions(pos, present, RADIUS, 4.0, 12.0)
    assert r["collisions"] == 1 and r["agents"] == 3 and math.isclose(r["rate"], 1 / 3)
    assert sim.interval_collisions(pos, present, RADIUS, 0.0, 4.0)["collisions"] == 0  # before the meeting
    present[18:23, 1] = False  # agent 1 away while agent 0 passes
    assert sim.interval_collisions(pos, present, RADIUS, 4.0, 12.0)["collisions"] == 0


def test_stability_flags_agents_off_the_walkable_area():
    m = plaza_map()
    pos = torch.full((4, 2, 2), 20.0)
    pos[1:3, 1] = torch.tensor([160.0, 120.0])  # inside the obstacle block for two steps
    present = torch.ones(4, 2, dtype=torch.bool)
    s = sim.stability(pos, present, m)
    assert s["agents_off_walkable_2_steps"] == 1 and s["off_walkable_steps"] == 2 and s["non_finite"] == 0
    pos[1, 0, 0] = float("nan")
    assert sim.stability(pos, present, m)["non_finite"] == 1


def test_walkable_fractions_of_tracks_count_positions_and_runs_off_the_map():
    m = plaza_map()
    pos = torch.full((1, 3, 4, 2), 20.0)
    pos[0, 1, 1:3] = torch.tensor([160.0, 120.0])  # two consecutive steps inside the obstacle block
    pos[0, 2, 0] = torch.tensor([160.0, 120.0])  # one step only
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    mask[0, 2, 3] = False
    f = sim.walkable_fractions(m, pos, mask)
    assert f["agent_windows"] == 3 and math.isclose(f["positions"], 3 / 11, rel_tol=1e-6)
    assert math.isclose(f["agent_windows_off_2_steps"], 1 / 3, rel_tol=1e-6)
    mask[0, 1, 2] = False  # an unannotated step breaks the run
    assert sim.walkable_fractions(m, pos, mask)["agent_windows_off_2_steps"] == 0


def test_spawnable_rejects_candidates_near_others():
    crowd = sim.Crowd(p=torch.tensor([[0.0, 0.0], [500.0, 0.0]]), v=torch.zeros(2, 2), goal=torch.zeros(2, 2),
                      speed=torch.zeros(2), alive=torch.tensor([True, False]), spawned=torch.ones(2, dtype=torch.bool),
                      recent=torch.zeros(2, 8, 2))
    cand = torch.tensor([[5.0, 0.0], [500.0, 0.0], [100.0, 0.0], [104.0, 0.0]])
    ok = sim._spawnable(cand, crowd, 20.0)
    assert ok.tolist() == [False, True, True, False]  # near alive 0; dead slot ignored; later of a close pair


def test_simulation_on_coupa_0_with_its_semantic_map(real_data):
    m = sim.scene_map("coupa_0", sim.SimConfig.clearance_px)
    assert m.walkable.shape == (1093, 1980) and m.speeds.size > 10
    cfg = sim.SimConfig(hnp=10, duration_s=8.0, spawn_batches=2)
    res, out = sim.simulate(m, cfg, BNSP().eval())
    assert res["non_finite"] == 0 and res["max_present"] == 10 and res["agents_off_walkable_2_steps"] == 0
    people = sim.people_off_walkable(m)  # coupa_0's map puts many of its real people off it (issue 37's note)
    assert people["agent_windows"] > 1000 and 0.1 < people["agent_windows_off_2_steps"] < 0.5


# ---------------------------------------------------------------------------------------------- ablation switches
@pytest.fixture(scope="module")
def small_forecast():
    win = synthetic_split("test").index(torch.arange(3))
    return win, grid_for_scenes(win.scenes), BNSP().eval()


def test_coefficient_names():
    assert coefficient_of("k_goal_3") == S.K_GOAL and coefficient_of("k_col_12") == S.K_COL
    assert coefficient_of("k_env") == S.K_ENV and coefficient_of("z_residual_1") is None
    with pytest.raises(ValueError):
        CoefficientSwitch(zero=("k_mood",))


def test_means_make_the_physics_deterministic_and_zeros_switch_forces_off(small_forecast):
    win, grid, model = small_forecast
    run = lambda seed, **kw: _forecast(model, win, grid, seed, **kw)  # noqa: E731
    a, b = run(1, mean=COEFFICIENTS), run(2, mean=COEFFICIENTS)
    assert torch.allclose(a[0], b[0])  # no randomness left without residual
    assert not torch.allclose(run(1)[0], run(2)[0])  # sampled coefficients differ
    _, rec = run(1, zero=(S.K_COL, S.K_ENV))
    assert float(rec["F_col"].abs().max()) == 0 and float(rec["F_env"].abs().max()) == 0
    assert float(rec["F_goal"].abs().max()) > 0
    _, rec = run(1, mean=(S.K_GOAL,))
    kg = rec["k_goal"]  # every draw of one agent and step equal (the goal is the same ORACLE endpoint)
    assert torch.allclose(kg, kg[:1].expand_as(kg))


def _forecast(model, win, grid, seed, zero=(), mean=()):
    torch.manual_seed(seed)
    sw = CoefficientSwitch(zero, mean)
    with sw:
        pred, rec = forecast(model, win, grid, 3, residual=False, goals="oracle", record=True)  # ORACLE goals: test only
    if zero or mean:
        assert all(sw.hits[c] > 0 for c in (*zero, *mean))
    return pred, rec


# ---------------------------------------------------------------------------------------------- specs and CLIs
def test_exp_spec_round_trip_and_errors():
    spec = common.exp_spec("eth_ucy_all", "sdd", train_fraction=0.25, test_windows=300, seed=3)
    assert common.parse_exp_spec(spec) == {"train": "eth_ucy_all", "test": "sdd", "train_fraction": 0.25,
                                           "test_windows": 300, "seed": 3}
    assert common.run_name(spec, "quick") == "eth_ucy_all-frac0.25-test_sdd-quick-s3"
    for bad in ("exp:train=mars,test=sdd", "exp:train=sdd", "exp:train=sdd,test=sdd,colour=blue", "exp:oops"):
        with pytest.raises(DataError):
            common.parse_exp_spec(bad)
    with pytest.raises(DataError):
        common.exp_spec("sdd", "sdd", train_fraction=1.5)


def test_seeded_subset_is_reproducible():
    win = synthetic_split("val")
    a, b = common.seeded_subset(win, n=5, seed=1), common.seeded_subset(win, n=5, seed=1)
    assert len(a) == 5 and torch.equal(a.frame, b.frame) and torch.equal(a.frame.sort().values, a.frame)
    assert not torch.equal(a.frame, common.seeded_subset(win, n=5, seed=2).frame)
    assert len(common.seeded_subset(win, fraction=0.5)) == round(0.5 * len(win))
    assert common.load_experiment_split("synthetic", "val").summary() == win.summary()  # other specs pass through


def test_score_arrays_ultra_sampling_is_no_worse_than_best_of_k():
    g = torch.Generator().manual_seed(0)
    gt = torch.randn(6, 12, 2, generator=g)
    pred = gt[:, None] + torch.randn(6, 5, 12, 2, generator=g)
    s = common.score_arrays(pred.numpy(), gt.numpy())
    assert s["ultra_oracle"]["ade"] <= s["ade"] + 1e-9 and s["K"] == 5 and s["agents"] == 6


def test_eth_ucy_all_is_the_union_of_the_sequences(real_data):
    files = {f.name for e in common.ETH_UCY_EXPERIMENTS for f in (real_data / "eth_ucy" / e / "train").glob("*.txt")}
    assert len(files) == 8
    w = common.load_experiment_split(common.exp_spec("eth_ucy_all", "sdd", test_windows=4), "train")
    assert {s.name for s in w.scenes} == {f[:-len("_train.txt")] for f in files}  # scene_name drops _train


@pytest.mark.parametrize("module,args,needle", [
    ("simulation", ["--hnp", "50,lots"], "--hnp"),
    ("simulation", ["--hnp", "1"], "--hnp"),
    ("data_efficiency", ["--fractions", "0,0.5"], "--fractions"),
])
def test_cli_bad_arguments_exit_2_with_one_line(module, args, needle):
    proc = subprocess.run([sys.executable, "-m", f"benchmarks.experiments.{module}", *args, "--out", "/nonexistent"],
                          capture_output=True, text=True, env=ENV, timeout=600)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1 and needle in proc.stderr


def test_claims_say_when_ours_does_not_hold():
    row = lambda b, c: {"hnp": 200, "bnsp": b, "cv": c}  # noqa: E731
    bad = {"mean_rate": 0.05, "mean_collisions": 30.0, "rate_per_interval": [0.04, 0.05, 0.06], "non_finite": 0,
           "agents_off_walkable_2_steps": 2}
    good = {**bad, "mean_rate": 0.01, "mean_collisions": 10.0, "agents_off_walkable_2_steps": 0}
    text = " ".join(sim.claims([row(bad, good)], {"positions": 0.25, "agent_windows_off_2_steps": 0.3,
                                                  "agent_windows": 100}))
    assert "30% of the scene's real people (of 100" in text
    assert text.count("NOT") == 4
    assert " ".join(sim.claims([row(good, bad)])).count("NOT") == 1  # 1% worst interval is above the paper's 0.5%


def test_summary_collects_each_experiments_claims(tmp_path):
    import json

    res = {"budget": "smoke", "budget_settings": common.BUDGETS["smoke"], "commit": "abc1234", "command": "x",
           "wall_time_s": 60.0, "finished": "now", "machine": "test", "claims": ["Paper: A. Ours: B: does NOT hold."],
           "working_tree": {"modified_tracked_files": ["models/bnsp.py"], "diff_sha1": "0123456789ab"}}
    (tmp_path / "ablations.json").write_text(json.dumps(res))
    text = common.write_summary(tmp_path).read_text()
    assert "Ours: B: does NOT hold." in text and "budget `smoke`" in text and "models/bnsp.py" in text
    assert text.count("not run yet") == 3


def test_paired_verdict_needs_a_change_beyond_the_noise():
    g = np.random.default_rng(0)
    a = g.normal(10, 3, 400)
    same = common.paired(a, a + g.normal(0, 0.1, 400))
    assert common.verdict(same) == "no measurable change"
    assert common.verdict(common.paired(a, a - 1 + g.normal(0, 0.1, 400))) == "better"
    assert common.verdict(common.paired(a, a + 1 + g.normal(0, 0.1, 400))) == "worse"


def test_paired_comparisons_refuse_files_of_other_agents(tmp_path):
    from bnsp_pyro.predictions import save_predictions

    def write(name, ids):
        n = len(ids)
        path = tmp_path / name
        save_predictions(path, pred=np.zeros((n, 2, 12, 2), np.float32), obs=np.zeros((n, 8, 2), np.float32),
                         gt=np.zeros((n, 12, 2), np.float32), scene=["s"] * n, frame=np.arange(n), agent_id=np.asarray(ids),
                         meta={"units": "px", "K": 2, "goals": "model", "neighbours": "predicted",
                               "selection": "best-of-k", "run_id": name})
        return path

    a, b, c = write("a.npz", [1, 2, 3]), write("b.npz", [1, 2, 3]), write("c.npz", [1, 3, 2])
    common.check_same_agents(a, b)
    with pytest.raises(DataError, match="c.npz"):
        common.check_same_agents(a, b, c)


def _tiny_run(tmp_path, test_samples: int):
    """A 2-step ``inference.svi`` run on a simulated crowd in ``tmp_path/crowd``; returns its run directory."""
    import json

    from conftest import write_crowd
    from inference import svi

    write_crowd(tmp_path / "crowd", {"train": (1, 24.0), "val": (2, 12.0), "test": (3, 12.0)})
    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"phase0_steps": 4, "phase0_batch_size": 32, "batch_size": 4, "val_windows": 4,
                               "val_samples": 1, "test_samples": test_samples, "eval_every": 2, "checkpoint_every": 2,
                               "test_extras": False, "goal": {"members": 1},
                               "policy_search": {"goal_gains": [1.0], "velocity_steps": [1], "latent_scales": [1.0],
                                                 "num_candidates": 40}}))
    svi.main(["--data", str(tmp_path / "crowd"), "--config", str(cfg), "--phase1-steps", "2", "--phase2-steps", "2",
              "--out", str(tmp_path / "run"), "--no-progress"])
    return tmp_path / "run"


def test_simulation_command_end_to_end_on_a_tiny_run(real_data, tmp_path):
    """``python -m benchmarks.experiments.simulation --run DIR``: a 2-step svi run on a simulated crowd drives
    a 4-second simulation on coupa_0; the command writes its JSON, markdown, plot, GIF and summary."""
    _tiny_run(tmp_path, test_samples=2)
    out = tmp_path / "results"
    res = sim.main(["--run", str(tmp_path / "run"), "--hnp", "4,8", "--seeds", "1", "--duration", "4",
                    "--budget", "smoke", "--out", str(out), "--no-progress"])
    assert [r["hnp"] for r in res["table"]] == [4, 8] and len(res["claims"]) == 5
    for name in ("simulation.json", "simulation.md", "simulation.png", "simulation.gif", "README.md"):
        assert (out / name).stat().st_size > 0, name
    md = (out / "simulation.md").read_text()
    assert "| 8 |" in md and "budget `smoke`" in md and "## Against the paper" in md
    assert math.isnan(res["table"][0]["bnsp"]["rate_per_interval"][2])  # 8-16 s lies beyond a 4-second run


def test_part_metrics_have_known_answers(small_forecast):
    """Each ablation's own metric on forecasts with known answers: the truth itself K times (tiny spread) covers
    it, and its collision rate is the ground truth's; every sample on an obstacle pixel is off the map."""
    from benchmarks.experiments.ablations import PART_METRIC, part_changes, part_metrics
    from bnsp_pyro.metrics import collision_rate
    from bnsp_pyro.predictions import model_to_world

    win, _, _ = small_forecast
    K = 6
    gt = win.world[:, :, 8:]  # [W, A, F, 2]
    noise = torch.randn(K, *gt.shape, generator=torch.Generator().manual_seed(0)) * 1e-3
    pred = gt.expand(K, *gt.shape) + noise
    own, units = part_metrics(win, pred)
    assert own["cov95"] > 0.8 and units["cov95"].shape == (int(win.scored.sum()),)
    ref = collision_rate(gt[:, :win.scored.shape[1]], win.scored, float(win.scenes[0].collision_radius))["rate"]
    assert own["collision"] == pytest.approx(float(ref), abs=1e-9)
    last = win.world[:, :win.scored.shape[1], 7]  # [W, A, 2] the last observed positions
    ref_apart = collision_rate(gt[:, :win.scored.shape[1]], win.scored, float(win.scenes[0].collision_radius),
                               start=last)["rate"]
    assert own["collision_apart"] == pytest.approx(float(ref_apart), abs=1e-9, nan_ok=True)
    assert units["collision_apart"].shape == units["collision"].shape
    walk = np.asarray(win.scenes[0].walkable) != 0
    r, c = np.argwhere(~walk)[0]  # an obstacle pixel of the map
    blocked = torch.tensor([c + 0.5, r + 0.5], dtype=torch.float32).expand(K, *gt.shape[:3], 2)
    own_b, units_b = part_metrics(win, model_to_world(win, blocked, window_dim=1))
    assert own_b["off_map"] == pytest.approx(1.0) and own["off_map"] < 0.5
    assert own_b["cov95"] < own["cov95"] and own_b["nll"] > own["nll"]
    ch = part_changes({"full (all forces + aleatoric + epistemic)": units, **{n: units_b for n in PART_METRIC}})
    assert ch["no environment term"]["off_map"]["diff"] > 0 and set(ch["no aleatoric part (coefficients at their means)"]) == {"cov95", "nll"}
    assert set(ch["no collision term"]) == {"collision", "collision_apart"}
    # one block for all: no second block to resample, so no standard error; the same diffs
    one = {"window": np.zeros(len(win), dtype=np.int64), "agent": np.zeros(int(win.scored.sum()), dtype=np.int64)}
    ch1 = part_changes({"full (all forces + aleatoric + epistemic)": units, **{n: units_b for n in PART_METRIC}}, one)
    assert np.isnan(ch1["no environment term"]["off_map"]["se"])
    assert ch1["no environment term"]["off_map"]["diff"] == ch["no environment term"]["off_map"]["diff"]


def test_data_efficiency_pairs_the_fractions_over_time_blocks(tmp_path):
    """Two forecasts of the same 200 consecutive one-agent windows (10 blocks), the second worse by its block's own
    amount: the change's standard error is that of 10 block values, not of 200 independent agents."""
    from benchmarks.experiments import data_efficiency
    from bnsp_pyro.predictions import save_predictions

    g = np.random.default_rng(1)
    n = 200
    gt = np.cumsum(np.full((n, 12, 2), 0.4), 1)
    offset = np.repeat(g.uniform(0.0, 1.0, 10), 20)  # per block
    rows = []
    for f, extra in ((1.0, 0.0), (0.5, 1.0)):
        pred = gt[:, None] + np.array([1.0, 0.0]) * (0.1 + extra * offset)[:, None, None, None] * np.ones((n, 3, 12, 2))
        path = save_predictions(tmp_path / f"{f}.npz", pred=pred, obs=np.zeros((n, 8, 2)), gt=gt, scene=["biwi_eth"] * n,
                                frame=np.arange(n) * 10, agent_id=np.ones(n, dtype=np.int64),
                                meta={"units": "m", "goals": "model", "neighbours": "predicted", "selection": "best-of-k",
                                      "run_id": str(f)})
        rows.append({"fraction": f, "file": str(path)})
    ch = data_efficiency.paired_changes(rows)["1 -> 0.5"]["best_of_20"]
    block_means = offset.reshape(10, 20)[:, 0]
    assert ch["diff"] == pytest.approx(offset.mean(), rel=1e-4)
    assert ch["se"] == pytest.approx(block_means.std() / np.sqrt(10), rel=0.1)


def test_paired_changes_resample_whole_blocks():
    """20 blocks of 10 agents whose change is their block's: the block bootstrap's standard error is that of a mean
    of 20 values (population sd / sqrt(20)), where treating the 200 agents as independent would give sqrt(10) times
    less; consecutive windows fall in blocks one window span (20 steps) long."""
    g = np.random.default_rng(0)
    v = g.normal(size=20)
    d = np.repeat(v, 10)
    blocks = np.repeat(np.arange(20), 10)
    se = common.paired(np.zeros(200), d, blocks)["se"]
    assert se == pytest.approx(v.std() / np.sqrt(20), rel=0.1)
    assert common.paired(np.zeros(200), d)["se"] < se / 2.5
    win = synthetic_split("test")
    wb, first = common.window_blocks(win), win.frames[:, 0].numpy()
    assert wb.shape == (len(win),) and len(np.unique(wb)) > 1
    step = np.diff(np.unique(first)).min()
    for b in np.unique(wb):  # every block spans less than 20 steps of one scene
        here = wb == b
        assert first[here].max() - first[here].min() < 20 * step and len(np.unique(win.scene_idx.numpy()[here])) == 1


def test_ablations_of_a_finished_run_on_its_whole_test_split(tmp_path):
    """``python -m benchmarks.experiments.ablations --run DIR``: every switch on a 2-step svi run of a simulated
    crowd, its whole test split, written to DIR/ablations with the run's data and units."""
    from benchmarks.experiments import ablations
    from bnsp_pyro.data import load_split

    run = _tiny_run(tmp_path, test_samples=4)  # K >= 3 for the Gaussian coverage region
    res = ablations.main(["--run", str(run), "--no-progress"])
    test = load_split(str(tmp_path / "crowd"), "test")
    assert res["data"] == str(tmp_path / "crowd") and res["units"] == "m"
    assert res["test_windows"] == len(test) and res["agents"] == test.num_scored  # the whole split
    assert set(res["rows"]) == set(ablations.VARIANTS)
    assert "no collision term -> " not in "".join(res["claims"]) and any("no collision term" in c for c in res["claims"])
    for name in ("ablations.json", "ablations.md", "ablations.png"):
        assert (run / "ablations" / name).stat().st_size > 0, name
    assert "the whole test split" in (run / "ablations" / "ablations.md").read_text()
    assert not (run / "ablations" / "README.md").exists()  # the experiments' summary is not rewritten
    # a labelled seeded subset, with one switch beside the full model; the same agents' full rows match
    sub = ablations.main(["--run", str(run), "--no-progress", "--switches", "collision", "--test-windows", "3",
                          "--out", str(tmp_path / "sub")])
    assert set(sub["rows"]) == {ablations.FULL, "no collision term"}
    assert sub["test_windows"] == 3 and sub["subset_of"] == len(test) and sub["agents"] < test.num_scored
    assert "collision" in sub["part_metrics"]["no collision term"]
    assert "a seeded subset of 3 of the" in (tmp_path / "sub" / "ablations.md").read_text()
    for bad in (["--switches", "gravity"], ["--test-windows", "0"]):
        with pytest.raises(DataError):
            ablations.parse_args(["--run", str(run), *bad])


def test_the_image_edge_is_a_wall_in_the_simulated_scene():
    """``border_points`` lie in a band just outside the image, and with them the disc pushes someone heading out over
    an edge back in (without them nothing acts there: a plaza open to the edge has no obstacle points)."""
    from bnsp_pyro import physics

    walk = np.ones((120, 200), bool)  # all walkable: no obstacle inside the image
    pts = sim.border_points(walk, 30.0)
    outside = (pts[:, 0] < 0) | (pts[:, 0] >= 200) | (pts[:, 1] < 0) | (pts[:, 1] >= 120)
    assert len(pts) and outside.all() and pts.min() >= -30 and pts[:, 0].max() < 230 and pts[:, 1].max() < 150
    assert len(obstacle_points(walk)) == 0
    cfg, ppm = physics.PhysicsConfig(), 30.0
    pos, vel = torch.tensor([[100.0, 5.0], [195.0, 60.0]]), torch.tensor([[0.0, -40.0], [40.0, 0.0]])  # out: top, right
    q = torch.as_tensor(pts)[None].expand(2, -1, -1)
    f = physics.environment_direction(pos, vel, q, torch.ones(q.shape[:2], dtype=torch.bool), cfg, px_per_m=ppm)
    assert f[0, 1] > 0 and f[1, 0] < 0  # pushed back into the image
