"""The random walk of u (data collection): bounds, step statistics, seeds."""

import numpy as np
import pytest

from ttnpb.config import PAPER_SIGMAS, ExplorationConfig, InputRange
from ttnpb.data.exploration import RandomWalkInput, random_walk, trial_seed

PAPER_RANGE = InputRange()  # τ in [-50, 50], f in [50, 300]
WIDE_RANGE = InputRange(tau_max=1e9, f_min=0.0, f_max=1e9)  # never clips


@pytest.mark.parametrize("setting", sorted(PAPER_SIGMAS))
def test_walk_stays_in_the_paper_bounds_and_reaches_them(setting):
    sigma_theta, sigma_z = PAPER_SIGMAS[setting]
    u = random_walk(20000, ExplorationConfig(sigma_theta, sigma_z), PAPER_RANGE, seed=1)  # (T, 3)
    assert u.shape == (20000, 3)
    assert np.all(u[:, :2] >= -50) and np.all(u[:, :2] <= 50)
    assert np.all(u[:, 2] >= 50) and np.all(u[:, 2] <= 300)
    # a random walk this long hits the clips: the bounds are really applied, not just never reached
    assert np.isclose(u[:, :2].max(), 50) and np.isclose(u[:, :2].min(), -50)
    assert np.isclose(u[:, 2].max(), 300) and np.isclose(u[:, 2].min(), 50)


def test_walk_starts_at_the_basic_input():
    u = random_walk(3, ExplorationConfig(10, 30), PAPER_RANGE, seed=0)
    np.testing.assert_array_equal(u[0], [0.0, 0.0, 200.0])
    assert not np.array_equal(u[1], u[0])


@pytest.mark.parametrize("setting", sorted(PAPER_SIGMAS))
def test_unclipped_steps_have_the_requested_statistics(setting):
    sigma_theta, sigma_z = PAPER_SIGMAS[setting]
    u = random_walk(40001, ExplorationConfig(sigma_theta, sigma_z), WIDE_RANGE, seed=2)
    steps = np.diff(u, axis=0)  # (40000, 3)
    expected = np.array([sigma_theta, sigma_theta, sigma_z])
    # standard error of a std estimate from n samples is σ/sqrt(2n) ~ 0.35 % here; allow 2 %
    np.testing.assert_allclose(steps.std(axis=0), expected, rtol=0.02)
    np.testing.assert_allclose(steps.mean(axis=0), 0.0, atol=0.03 * expected.max())
    correlation = np.corrcoef(steps.T)[np.triu_indices(3, 1)]  # the three axes step independently
    assert np.all(np.abs(correlation) < 0.03)
    lag1 = [np.corrcoef(steps[:-1, i], steps[1:, i])[0, 1] for i in range(3)]  # and steps are white
    assert np.all(np.abs(lag1) < 0.03)


def test_each_step_is_the_clipped_sum_of_the_previous_u_and_a_gaussian_step():
    config = ExplorationConfig(10, 30)
    clipped = random_walk(3000, config, PAPER_RANGE, seed=4)
    raw_steps = np.diff(random_walk(3000, config, WIDE_RANGE, seed=4), axis=0)  # same draws, no clipping
    low, high = np.array(PAPER_RANGE.low), np.array(PAPER_RANGE.high)
    np.testing.assert_allclose(clipped[1:], np.clip(clipped[:-1] + raw_steps, low, high), rtol=0, atol=1e-9)


def test_same_seed_same_walk_and_other_seed_other_walk():
    config = ExplorationConfig(3, 10)
    a = random_walk(500, config, PAPER_RANGE, seed=7)
    b = random_walk(500, config, PAPER_RANGE, seed=7)
    c = random_walk(500, config, PAPER_RANGE, seed=8)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[1:], c[1:])


def test_a_walk_is_a_prefix_of_any_longer_walk_and_can_start_late():
    config = ExplorationConfig(10, 30)
    long = random_walk(1000, config, PAPER_RANGE, seed=5)
    np.testing.assert_array_equal(random_walk(300, config, PAPER_RANGE, seed=5), long[:300])
    policy = RandomWalkInput(config, PAPER_RANGE, seed=5, first_step=600)
    continued = np.stack([policy(step, None) for step in range(400)])
    np.testing.assert_array_equal(continued, long[600:])


def test_policy_returns_owned_copies():
    policy = RandomWalkInput(ExplorationConfig(10, 30), PAPER_RANGE, seed=0)
    u = policy(3, None)
    u[:] = 1e6
    assert policy(3, None)[0] != 1e6


def test_trial_seeds_are_deterministic_and_distinct():
    seeds = {trial_seed(s, i) for s in range(20) for i in range(50)}
    assert len(seeds) == 1000
    assert trial_seed(3, 4) == trial_seed(3, 4)
    assert all(0 <= s < 2**32 for s in seeds)
    with pytest.raises(ValueError, match="seeds and trial indices"):
        trial_seed(-1, 0)
