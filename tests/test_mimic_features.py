"""Covariates: unit conversion, outlier handling, hourly means, imputation, standardisation, the
4-hour windows, and the spurious channels."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from icil.mimic import covariates as cov
from icil.mimic import environments, features
from icil.mimic.cohort import age_years

K = {name: i for i, name in enumerate(cov.NAMES)}


def test_unit_conversion_by_item_id() -> None:
    items = np.array([678, 223761, 676, 223762, 3581, 3582, 226512, 223835, 223835, 50816, 646, 646])
    k = np.array([K["temperature"]] * 4 + [K["weight"]] * 3 + [K["fio2"]] * 3 + [K["spo2"]] * 2)
    value = np.array([98.6, 212.0, 37.0, 85.0, 220.0, 160.0, 80.0, 40.0, 0.4, 100.0, 0.97, 97.0])
    out = features.convert_units(items, k, value)
    expected = [37.0, 100.0, 37.0, (85 - 32) * 5 / 9,  # a Celsius item above 79 is taken as Fahrenheit
                220 * 0.45359237, 10 * 0.45359237, 80.0, 0.4, 0.4, 1.0, 97.0, 97.0]
    np.testing.assert_allclose(out, expected)


def test_outliers_are_dropped_and_near_outliers_clipped() -> None:
    k = np.full(5, K["heart_rate"])  # ranges 0 / 0 / 86 / 350 / 390
    out = features.apply_ranges(k, np.array([-1.0, 80.0, 360.0, 390.0, 500.0]))
    np.testing.assert_array_equal(np.isnan(out), [True, False, False, False, True])
    np.testing.assert_allclose(out[1:4], [80.0, 350.0, 350.0])
    mean_bp = features.apply_ranges(np.full(2, K["mean_bp"]), np.array([5.0, 14.5]))  # 0 / 14 / ...: clip up
    np.testing.assert_allclose(mean_bp, [14.0, 14.5])
    be = features.apply_ranges(np.full(3, K["base_excess"]), np.array([-8.0, -35.0, -41.0]))
    np.testing.assert_allclose(be[:2], [-8.0, -30.0])
    assert np.isnan(be[2])


def test_mv_gcs_total_needs_all_three_components_at_one_time() -> None:
    stay = np.array([0, 0, 0, 0, 0])
    time = np.array([1, 1, 1, 2, 2])
    item = np.array([220739, 223900, 223901, 220739, 223900])
    row, t, total = features.mv_gcs_totals(stay, time, item, np.array([4.0, 5.0, 6.0, 1.0, 1.0]))
    assert row.tolist() == [0] and t.tolist() == [1] and total.tolist() == [15.0]


def test_hourly_means_average_within_the_hour() -> None:
    x = features.hourly_means(np.array([0, 0, 0, 1]), np.array([0, 0, 2, 1]), np.array([0, 0, 0, 5]),
                              np.array([80.0, 90.0, np.nan, 3.0]), n_stays=2, hours=3)
    assert x.shape == (2, 3, 52)
    assert x[0, 0, 0] == 85.0 and np.isnan(x[0, 2, 0]) and x[1, 1, 5] == 3.0
    assert np.isfinite(x).sum() == 2


def test_imputation_forward_fill_then_stay_mean_then_training_mean() -> None:
    x = np.full((3, 4, 52), np.nan)
    x[0, 1, 0], x[0, 3, 0] = 10.0, 20.0  # stay 0: hour 0 gets the stay mean 15, hour 2 the forward fill 10
    x[1, 0, 0] = 40.0                  # stay 1 (test): its own values only
    lengths = np.array([4, 4, 2])
    train = np.array([True, False, True])
    filled = features.impute_within_stay(x, lengths)
    assert filled[0, :, 0].tolist() == [15.0, 10.0, 10.0, 20.0]
    assert filled[1, :, 0].tolist() == [40.0] * 4
    assert np.isnan(filled[2, 0, 0])
    fill = features.training_means(x, lengths, train)
    assert fill[0] == 15.0  # the measured values of training stays only (10 and 20)
    assert fill[1] == cov.COVARIATES[1].normal  # never measured: the normal value


def test_standardisation_uses_training_stays_only_and_zeroes_padding() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(5.0, 2.0, (6, 3, 52))
    x[3:] += 100.0  # test stays far away must not move the statistics
    lengths = np.array([3, 3, 2, 3, 3, 3])
    train = np.array([True, True, True, False, False, False])
    z, stats = features.impute_and_standardise(x, lengths, train)
    valid = features.valid_mask(lengths, 3)
    tz = z[valid & train[:, None]]
    np.testing.assert_allclose(tz.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(tz.std(0), 1.0, atol=1e-4)
    assert z[2, 2].tolist() == [0.0] * 52
    assert (z[3:] > 10).all()
    assert stats["mean"].shape == (52,)


def test_four_hour_windows_and_padding() -> None:
    z = np.arange(2 * 5 * 2, dtype=np.float32).reshape(2, 5, 2)  # 2 stays, 5 hours, 2 features
    lengths = np.array([5, 4])
    obs, n = features.windows(z, lengths, 4, "repeat_first")
    assert obs.shape == (2, 5, 8) and n.tolist() == [5, 4]
    assert obs[0, 0].tolist() == [0, 1] * 4
    assert obs[0, 2].tolist() == [0, 1, 0, 1, 2, 3, 4, 5]
    assert obs[0, 4].tolist() == [2, 3, 4, 5, 6, 7, 8, 9]
    zeros, _ = features.windows(z, lengths, 4, "zeros")
    assert zeros[0, 1].tolist() == [0, 0, 0, 0, 0, 1, 2, 3]
    dropped, n_drop = features.windows(z, lengths, 4, "drop")
    assert dropped.shape == (2, 2, 8) and n_drop.tolist() == [2, 1]
    assert dropped[0, 0].tolist() == obs[0, 3].tolist()


@pytest.mark.parametrize("otherwise, expected", [("opposite", 0.2), ("random", 0.2 + 0.8 / 2)])
def test_spurious_channels_agree_with_the_action_at_the_configured_rate(otherwise: str, expected: float) -> None:
    actions = np.random.default_rng(1).integers(0, 2, 20_000)
    ch = environments.spurious_channels(actions, 0.2, 20, otherwise, np.random.default_rng(2))
    assert ch.shape == (20_000, 20) and set(np.unique(ch)) <= {0.0, 1.0}
    assert abs((ch == actions[:, None]).mean() - expected) < 0.005


def test_patient_split_is_disjoint_and_sized() -> None:
    env = environments.split_patients(50, [10, 12, 8], np.random.default_rng(0))
    assert np.bincount(env[env >= 0]).tolist() == [10, 12, 8] and (env == -1).sum() == 20
    assert environments.scaled_sizes([2000, 2000, 2000], 100) == [33, 33, 33]
    assert environments.scaled_sizes([5, 5, 5], 100) == [5, 5, 5]


def test_ages_over_89_shown_as_300_are_capped() -> None:
    intime = pd.Series(pd.to_datetime(["2150-01-01", "2150-01-01", "2150-01-01"]))
    dob = pd.Series(pd.to_datetime(["2100-01-01", "1850-01-01", "2149-06-01"]))
    age = age_years(dob, intime, 91.4)
    np.testing.assert_allclose(age, [50.0, 91.4, 0.585], atol=0.01)
