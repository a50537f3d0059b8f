"""The paired bootstrap against cases with a known answer."""

import numpy as np
import pytest

from experiments.stats import paired_bootstrap, room_means


def test_identical_methods_give_an_interval_around_zero():
    rooms = np.random.default_rng(0).uniform(0.3, 0.9, 12)
    interval = paired_bootstrap(rooms, rooms)
    assert interval == (0.0, 0.0, 0.0) and not interval.significant
    noisy = rooms + np.random.default_rng(1).normal(0, 0.05, 12)
    centred = paired_bootstrap(noisy - (noisy - rooms).mean(), rooms)
    assert centred.low < 0 < centred.high and not centred.significant


def test_a_constant_offset_is_the_interval():
    rooms = np.random.default_rng(2).uniform(0.3, 0.9, 6)
    interval = paired_bootstrap(rooms - 0.05, rooms)
    np.testing.assert_allclose(interval, (-0.05, -0.05, -0.05), atol=1e-12)
    assert interval.significant


def test_the_interval_holds_the_mean_and_is_reproducible():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, 8), rng.uniform(0, 1, 8)
    first, again = paired_bootstrap(a, b, seed=7), paired_bootstrap(a, b, seed=7)
    assert first == again and first.low <= first.mean <= first.high
    assert np.isclose(first.mean, np.mean(a - b))
    wider = paired_bootstrap(a, b, level=0.99, seed=7)
    assert wider.low <= first.low and wider.high >= first.high


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="same rooms"):
        paired_bootstrap([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="level"):
        paired_bootstrap([1.0], [1.0], level=1.5)


def test_room_means_average_seeds_and_need_every_record():
    records = [{"scene_mae": {"3": 1.0, "5": 2.0}}, {"scene_mae": {"3": 3.0, "5": 4.0}}]
    assert room_means(records) == {"3": 2.0, "5": 3.0}
    assert room_means(records + [{"MAE": 1.0}]) == {}


def test_rank_agreement_matches_scipy():
    # The report's Kendall τ-b and Spearman ρ (issue 17's bar) against scipy's, ties included.
    from scipy import stats as scipy_stats

    from experiments.report import _kendall_tau, _spearman_rho

    rng = np.random.default_rng(0)
    for trial in range(20):
        a = rng.integers(0, 6, size=12).astype(float)  # many ties
        b = a + rng.normal(0, 2, size=12) if trial % 2 else rng.integers(0, 4, size=12).astype(float)
        np.testing.assert_allclose(_kendall_tau(a, b), scipy_stats.kendalltau(a, b).statistic, atol=1e-12)
        np.testing.assert_allclose(_spearman_rho(a, b), scipy_stats.spearmanr(a, b).statistic, atol=1e-12)
    assert _kendall_tau([1, 2, 3], [3, 2, 1]) == -1.0
