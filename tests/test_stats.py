"""The paired bootstrap against cases with a known answer."""

import numpy as np
import pytest

from experiments import report
from experiments.stats import paired_bootstrap, resample_counts, resampled_means, room_means, room_weights
from pcal_jax.metrics import METRIC_NAMES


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


# ------------------------------------------------------------------ the bar's figures over rooms

SETTINGS = [("online", "dataset_shift"), ("online", "low_light"), ("online", "white_balance")]


def _records(rooms, *, images=None, datasets=None):
    """Cells of three target-split settings whose rooms' MAEs are ``rooms[room](paper MAE) -> MAE``."""
    paper = report.load_paper_rows("aggregated")
    records = []
    for key in SETTINGS:
        for method, row in paper[key].items():
            scene = {room: float(f(row["MAE"])) for room, f in rooms.items()}
            pooled = float(np.mean(list(scene.values())))
            record = {"protocol": key[0], "shift": key[1], "method": method, **{m: pooled for m in METRIC_NAMES},
                      "num_images": 10, "scene_mae": scene}
            if images is not None:
                record["scene_images"] = images
            if datasets is not None:
                record["per_dataset"] = {name: {"rooms": [room]} for room, name in datasets.items()}
            records.append(record)
    return records


AGREES = lambda mae: mae  # noqa: E731  (the paper's own values: τ = ρ = 1)
REVERSED = lambda mae: 2.0 - mae  # noqa: E731  (every setting's ranking reversed: τ = -1)


def test_two_rooms_that_disagree_span_the_whole_tau_range():
    # Resamples of 2 rooms: AA (p = 1/4, τ = 1), BB (1/4, τ = -1), AB (1/2): the 95 % interval is (-1, 1).
    spread = report.agreement_intervals(_records({"a": AGREES, "b": REVERSED}))
    assert spread["kendall_tau"] == (-1.0, 1.0) and spread["weighted_by"] == "rooms"
    assert spread["spearman_rho"][1] == 1.0  # AA: ours' relative changes are the paper's


def test_each_target_data_set_keeps_its_rooms_in_every_resample():
    # One room per data set: every stratified resample is the sample itself, so the interval is the point.
    # Pooled, (m + 3 - 2m) / 2 reverses every ranking: τ = -1; unstratified draws would reach +1 (room a twice).
    records = _records({"a": AGREES, "b": lambda m: 3 - 2 * m}, datasets={"a": "stanford", "b": "omniscenes"})
    assert report.paper_agreement(records)["kendall_tau"] == pytest.approx(-1.0)
    assert report.agreement_intervals(records)["kendall_tau"] == pytest.approx((-1.0, -1.0))


def test_identical_rooms_give_the_point_estimate():
    records = _records({"a": lambda m: m * m, "b": lambda m: m * m, "c": lambda m: m * m}, images={"a": 1, "b": 2, "c": 3})
    point = report.paper_agreement(records)
    spread = report.agreement_intervals(records)
    assert spread["weighted_by"] == "images"
    assert spread["kendall_tau"] == pytest.approx((point["kendall_tau"],) * 2)
    assert spread["spearman_rho"] == pytest.approx((point["spearman_rho"],) * 2)


def test_a_resample_weighs_each_room_by_its_draws_and_images():
    per_room = {"a": 1.0, "b": 2.0}
    rooms, images = ["a", "b", "c"], np.asarray([1.0, 3.0, 5.0])  # "c": not evaluated for this method
    counts = np.asarray([[1, 1, 1], [2, 0, 0], [0, 2, 1], [0, 0, 3]])
    got = resampled_means(per_room, rooms, images, counts)
    np.testing.assert_allclose(got[:3], [(1 + 3 * 2) / 4, 1.0, 2.0])
    assert np.isnan(got[3])


def test_resample_counts_draw_every_room_count_times():
    counts = resample_counts(5, 200, np.random.default_rng(0))
    assert counts.shape == (200, 5) and (counts.sum(axis=1) == 5).all() and (counts >= 0).all()
    assert 0.8 < counts.mean(axis=0).min() <= counts.mean(axis=0).max() < 1.2  # each room 1 draw on average


def test_older_records_without_rooms_or_images():
    records = _records({"a": AGREES, "b": REVERSED})
    assert room_weights(records) == {}
    assert report.agreement_intervals([{k: v for k, v in r.items() if k != "scene_mae"} for r in records]) is None


def test_methods_better_than_no_adaptation_are_counted_here_and_in_the_paper():
    # Room values 2 - MAE reverse every ranking: a method better than no adaptation in the paper is
    # worse here, and the reverse; the oracle (gt_training) is not counted.
    records = _records({"a": REVERSED})
    paper = report.load_paper_rows("aggregated")
    there = sum(paper[k][m]["MAE"] < paper[k]["no_adaptation"]["MAE"] for k in SETTINGS for m in paper[k]
                if m not in ("no_adaptation", "gt_training"))
    pairs = sum(len(paper[k]) - 2 for k in SETTINGS)
    assert report.paper_agreement(records)["beats_none"] == (pairs - there, there, pairs)
    assert report.paper_agreement(_records({"a": AGREES}))["beats_none"] == (there, there, pairs)
