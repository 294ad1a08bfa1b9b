"""Parameter recovery: phase 1 on a crowd simulated from the model's own goal form, with truths away from the priors
(its own file, so that pytest-xdist runs its three-minute fixture beside the other files)."""
from __future__ import annotations

import pytest

pytestmark = pytest.mark.filterwarnings("ignore:.*requires_grad=False")

from bnsp_pyro.data.synthetic import RECOVERY

RECOVERY_STEPS = 400  # ~3 min on one core; the benchmark's default is 1600 (benchmarks/results/recovery)


@pytest.fixture(scope="module")
def recovery():
    """Phase 1 fitted briefly on the recovery crowd (the BNSP story with the model's goal form; truths
    k_goal ~ N(0.85, 0.15), k_env = 0.17 m^2/s^2 and k_col lognormal with mean 2 and sd 0.8 m/s^2, against the priors
    N(1.12, 0.13), N(0.10, 0.016) and the lognormal of mean 1 and sd 0.5); see benchmarks/recovery.py."""
    from benchmarks.recovery import fit_recovery

    return fit_recovery(steps=RECOVERY_STEPS, batch_size=16, seed=0, progress=False, log=lambda *a: None)


@pytest.mark.slow  # the fixture trains ~3 min on one core
def test_recovery_moves_the_coefficients_from_the_priors_towards_the_truth(recovery):
    res = recovery
    assert res["steps"] == RECOVERY_STEPS
    mu, prior, truth = res["q_k_env"]["mean"], res["prior"]["k_env"][0], res["truth"]["k_env"]
    assert mu > prior + 0.2 * (truth - prior), res["q_k_env"]  # q(k_env) left the prior, towards the truth
    assert res["truth"]["k_col_mean"] == pytest.approx(RECOVERY.k_col_mean, rel=0.05)  # the pairs' draws, off the prior


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 37 Build 5: with its truth off the prior (1.96 m/s^2), the learned k_col "
                   "moves only part of the way (1.49; docs/measurements/recovery_likelihood)")
def test_recovery_finds_k_col_off_its_prior(recovery):
    assert recovery["k_col_learned_mean"] == pytest.approx(recovery["truth"]["k_col_mean"], rel=0.2)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 37 Build 5, not met: at these 400 steps k_goal is recovered, but k_col's "
                   "truth (1.96 m/s^2) lies above the guide's draws (1.22-1.79) and q(k_env) misses its truth (0.161 +- "
                   "0.0025 against 0.17 m^2/s^2); at the benchmark's 1600 steps only q(k_env) misses (0.1626 +- 0.0032; "
                   "benchmarks/results/recovery, docs/measurements/recovery_likelihood)")
def test_recovery_criteria_of_the_issue(recovery):
    """The issue's criteria: 90% interval of q(k_env) holds the truth; mean learned k_goal within 15%."""
    assert recovery["k_env_in_interval90"], recovery["q_k_env"]
    assert recovery["k_goal_within_15pct"], (recovery["k_goal_learned_mean_all_steps"], recovery["truth"])
    # the central 90% of the guide's draws hold the simulated means of k_goal and k_col
    assert recovery["k_goal_in_interval90"], (recovery["k_goal_interval90"], recovery["truth"])
    assert recovery["k_col_in_interval90"], (recovery["k_col_interval90"], recovery["truth"])



@pytest.mark.slow
def test_learned_population_laws_recover_k_goal_and_move_k_col_towards_its_truth(recovery):
    """The product learns the coefficients' population laws (BNSPConfig.learn_population) with the one-step phase-1
    likelihood: k_goal is recovered (0.863 against 0.847 at 400 steps; its population law N(0.852, 0.096)) and k_col
    leaves its prior towards the truth (1.49 against 1.96; the truth is outside its draws and q(k_env) misses,
    0.161 +- 0.0025: test_recovery_criteria_of_the_issue, docs/measurements/recovery_likelihood)."""
    res = recovery
    truth = res["truth"]
    assert res["k_goal_within_15pct"] and res["k_goal_in_interval90"], (res["k_goal_learned_mean_all_steps"], truth)
    assert res["population"]["k_goal"][0] == pytest.approx(truth["k_goal_mean"], rel=0.15), res["population"]
    prior_mean = res["prior"]["k_col"][0]
    assert res["k_col_learned_mean"] > prior_mean + 0.2 * (truth["k_col_mean"] - prior_mean), res["k_col_learned_mean"]
