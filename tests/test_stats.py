"""benchmark/stats.py against answers known in closed form: the IQM of a known set, the probability of improvement
of two normals, the optimality gap, human normalisation, and the bootstrap interval's coverage over many
simulated studies (rliable's definitions: Agarwal et al., NeurIPS 2021)."""

import math
import os
import sys

import numpy as np
import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import stats  # noqa: E402


def test_iqm_is_the_mean_of_the_middle_half():
    x = np.arange(1.0, 9.0).reshape(2, 4)  # 1..8: the middle half is 3, 4, 5, 6
    assert stats.iqm(x) == 4.5
    outliers = np.array([[0.0, 1.0, 1.0, 1e9], [1.0, 1.0, -1e9, 1.0]])
    assert stats.iqm(outliers) == 1.0  # the tails do not move it
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 22))
    import scipy.stats  # here, not at the top: every xdist worker collects every file

    assert stats.iqm(y) == pytest.approx(scipy.stats.trim_mean(y, 0.25, axis=None))  # rliable's aggregate_iqm
    batch = rng.normal(size=(7, 5, 22))
    np.testing.assert_allclose(stats.iqm(batch), [scipy.stats.trim_mean(b, 0.25, axis=None) for b in batch])


def test_mean_and_optimality_gap():
    x = np.array([[0.5, 2.0], [1.0, 0.0]])
    assert stats.mean(x) == 0.875
    assert stats.optimality_gap(x) == pytest.approx(1 - (0.5 + 1.0 + 1.0 + 0.0) / 4)  # 2.0 counts as 1


def test_probability_of_improvement_matches_mann_whitney_and_the_normal_closed_form():
    rng = np.random.default_rng(1)
    import scipy.stats

    x, y = rng.normal(1.0, 1.0, size=(5, 3)), rng.normal(0.0, 1.0, size=(4, 3))
    expected = np.mean(
        [scipy.stats.mannwhitneyu(x[:, t], y[:, t], alternative="greater").statistic / 20 for t in range(3)]
    )
    assert stats.probability_of_improvement(x, y) == pytest.approx(expected)
    assert stats.probability_of_improvement(y, x) == pytest.approx(1 - expected)
    ties = np.ones((3, 2))
    assert stats.probability_of_improvement(ties, ties) == 0.5
    # X ~ N(1, 1), Y ~ N(0, 1): P(X > Y) = Phi(1 / sqrt 2) = 0.7602
    big_x, big_y = rng.normal(1.0, 1.0, size=(2000, 2)), rng.normal(0.0, 1.0, size=(2000, 2))
    assert stats.probability_of_improvement(big_x, big_y) == pytest.approx(
        scipy.stats.norm.cdf(1 / math.sqrt(2)), abs=0.01
    )


def test_human_normalisation_and_game_names():
    assert stats.atari_game("BreakoutNoFrameskip-v4") == stats.atari_game("ALE/Breakout-v5") == "Breakout"
    assert stats.atari_game("Hopper-v4") is None
    assert stats.human_normalized(1.7, "Breakout") == 0.0 and stats.human_normalized(30.5, "Breakout") == 1.0
    assert set(stats.ATARI_RANDOM) == set(stats.ATARI_HUMAN) and len(stats.ATARI_HUMAN) == 55
    paper = (
        "Alien Assault Asterix BeamRider Centipede CrazyClimber DemonAttack Frostbite Gopher Gravitar Krull "
        "MsPacman NameThisGame Qbert Riverraid RoadRunner Seaquest StarGunner TimePilot UpNDown VideoPinball "
        "WizardOfWor Breakout Pong"
    ).split()
    assert all(stats.ATARI_HUMAN[g] > stats.ATARI_RANDOM[g] for g in paper)  # the paper's 22 games, and the smoke's


def test_stratified_resampling_keeps_each_task_s_runs_in_their_column():
    x = np.array([[1.0, 10.0, 100.0], [2.0, 20.0, 200.0], [3.0, 30.0, 300.0]])
    boot = stats.resample(x, 50, np.random.default_rng(0))
    assert boot.shape == (50, 3, 3)
    for t, allowed in enumerate(({1.0, 2.0, 3.0}, {10.0, 20.0, 30.0}, {100.0, 200.0, 300.0})):
        assert set(np.unique(boot[:, :, t])) <= allowed


def test_the_95_percent_interval_covers_the_true_iqm_about_95_percent_of_the_time():
    # 300 simulated studies of 10 runs x 5 tasks from N(mu_task, 1): the truth is the IQM of the population,
    # which for a symmetric mixture centred at mean(mu) is that mean. The percentile bootstrap is known to
    # under-cover slightly at small n: the band is [0.88, 0.99].
    rng = np.random.default_rng(2)
    mu = np.zeros(5)
    hits = 0
    for study in range(300):
        x = rng.normal(mu, 1.0, size=(10, 5))
        _, lo, hi = stats.interval(stats.iqm, x, reps=500, seed=study)
        hits += lo <= 0.0 <= hi
    assert 0.88 <= hits / 300 <= 0.99, hits


def test_intervals_of_differences_are_consistent_and_the_steps_add_up():
    rng = np.random.default_rng(3)
    a, b, c = (rng.normal(m, 1.0, size=(5, 4)) for m in (0.0, 0.5, 1.0))
    total = stats.interval(lambda x, z: stats.iqm(z) - stats.iqm(x), a, c, seed=4)
    steps = [
        stats.interval(lambda x, y, z: stats.iqm(y) - stats.iqm(x), a, b, c, seed=4),
        stats.interval(lambda x, y, z: stats.iqm(z) - stats.iqm(y), a, b, c, seed=4),
    ]
    assert steps[0][0] + steps[1][0] == pytest.approx(total[0])
    assert all(lo <= point <= hi for point, lo, hi in (total, *steps))


def test_performance_profile():
    x = np.array([[0.0, 1.0], [2.0, 3.0]])
    profile, lo, hi = stats.performance_profile(x, [-1.0, 0.5, 2.5, 5.0], reps=200)
    np.testing.assert_allclose(profile, [1.0, 0.75, 0.25, 0.0])
    assert np.all(lo <= profile + 1e-12) and np.all(profile <= hi + 1e-12)


def test_mean_se_and_the_band_of_step_curves():
    assert stats.mean_se([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1.0 / math.sqrt(3)))
    mean, se = stats.mean_se([5.0])
    assert mean == 5.0 and math.isnan(se)  # one value: no error
    # three runs read at 0, 10, 20, 30: none has a point at 0; at 10 only the first; the third has none at all
    m, se = stats.mean_band(np.array([0, 10, 20, 30]), [([10, 20], [1.0, 3.0]), ([20], [5.0]), ([], [])])
    assert np.isnan(m[0]) and m[1] == 1.0 and se[1] == 0.0
    assert m[2] == m[3] == 4.0 and se[2] == se[3] == pytest.approx(1.0)  # (3, 5): the last value held at 30
