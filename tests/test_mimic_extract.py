"""End to end on a small synthetic cohort in both file styles: cohort counts, shapes (228 per step),
label prevalence, spurious-channel agreement, units after conversion."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from icil.config import MimicConfig, MimicSyntheticConfig
from icil.mimic import covariates as cov
from icil.mimic.extract import Extraction, extract
from icil.mimic.schema import TABLES, table_path
from icil.mimic.synthetic import MARKER, generate

SIZES = [40, 40, 40]


def config(**env: object) -> MimicConfig:
    cfg = MimicConfig()
    cfg.environments.sizes = list(SIZES)
    for k, v in env.items():
        setattr(cfg.environments, k, v)
    return cfg


@pytest.fixture(scope="module")
def cohorts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = {}
    for style in ("upper_gz", "lower_csv"):
        folder = tmp_path_factory.mktemp(style)
        generate(folder, MimicSyntheticConfig(n_subjects=160, file_style=style, seed=3))
        out[style] = folder
    return out


@pytest.fixture(scope="module")
def extracted(cohorts: dict[str, Path]) -> dict[str, Extraction]:
    return {style: extract(folder, config(), progress=False) for style, folder in cohorts.items()}


def test_both_file_styles_are_written_as_the_release_and_the_demo_are(cohorts: dict[str, Path]) -> None:
    gz = table_path(cohorts["upper_gz"], "CHARTEVENTS")
    csv = table_path(cohorts["lower_csv"], "CHARTEVENTS")
    assert gz.name == "CHARTEVENTS.csv.gz" and csv.name == "CHARTEVENTS.csv"
    for table, columns in TABLES.items():
        assert list(pd.read_csv(table_path(cohorts["upper_gz"], table), nrows=0).columns) == list(columns)
        assert list(pd.read_csv(table_path(cohorts["lower_csv"], table), nrows=0).columns) == [c.lower() for c in columns]
    assert (cohorts["upper_gz"] / MARKER).exists()


def test_a_cohort_written_again_later_has_the_same_bytes(cohorts: dict[str, Path], tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """The gzip headers carry no write time, so the stage's output hashes the same on every run."""
    monkeypatch.setattr(time, "time", lambda: 2_000_000_000.0)  # a run at another time
    generate(tmp_path, MimicSyntheticConfig(n_subjects=160, file_style="upper_gz", seed=3))
    first = cohorts["upper_gz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in first.iterdir())
    for path in first.iterdir():
        assert (tmp_path / path.name).read_bytes() == path.read_bytes(), path.name


def test_both_file_styles_extract_to_the_same_arrays(extracted: dict[str, Extraction]) -> None:
    a, b = extracted["upper_gz"], extracted["lower_csv"]
    np.testing.assert_array_equal(a.train.observations, b.train.observations)
    np.testing.assert_array_equal(a.test.actions, b.test.actions)
    assert a.card == b.card


def independent_cohort_size(folder: Path) -> int:
    """The cohort criteria written out again, directly on the raw tables."""
    pat, adm, icu = (pd.read_csv(table_path(folder, t)).rename(columns=str.upper)
                     for t in ("PATIENTS", "ADMISSIONS", "ICUSTAYS"))
    for df, cols in ((pat, ["DOB"]), (adm, ["ADMITTIME"]), (icu, ["INTIME", "OUTTIME"])):
        for c in cols:
            df[c] = pd.to_datetime(df[c])
    first_adm = adm.sort_values("ADMITTIME").drop_duplicates("SUBJECT_ID").HADM_ID
    icu = icu[icu.HADM_ID.isin(first_adm)].sort_values("INTIME").drop_duplicates("HADM_ID")
    icu = icu.dropna(subset=["OUTTIME"])
    icu = icu.merge(pat[["SUBJECT_ID", "DOB"]], on="SUBJECT_ID")
    age = (icu.INTIME - icu.DOB).dt.days / 365.2425
    los = (icu.OUTTIME - icu.INTIME).dt.total_seconds() / 3600
    return int(((age >= 18) & (icu.FIRST_CAREUNIT != "NICU") & (los >= 12)).sum())


def test_cohort_counts(cohorts: dict[str, Path], extracted: dict[str, Extraction]) -> None:
    card = extracted["upper_gz"].card
    counts = [c["stays"] for c in card["cohort"]]
    raw_stays = len(pd.read_csv(table_path(cohorts["upper_gz"], "ICUSTAYS")))
    assert counts[0] == raw_stays
    assert all(a >= b for a, b in itertools.pairwise(counts)) and counts[0] > counts[-1]
    assert counts[-1] == independent_cohort_size(cohorts["upper_gz"])
    assert card["sizes_used"] == SIZES
    assert [e["patients"] for e in card["environments"]] == SIZES


def test_shapes_are_228_per_step(extracted: dict[str, Extraction]) -> None:
    ex = extracted["upper_gz"]
    train, test = ex.train, ex.test
    assert train.obs_dim == 228 and test.obs_dim == 228 and train.states.shape[1] == 208
    assert train.n_envs == 2 and test.n_envs == 1
    assert train.episodes_per_env().tolist() == SIZES[:2] and len(test.episode_env) == SIZES[2]
    lengths = train.episode_lengths
    assert (lengths >= 12).all() and (lengths <= 24).all()
    assert len(train.actions) == int((lengths - 1).sum())  # T - 1 transitions per trajectory
    assert len(test.actions) == int(test.episode_lengths.sum())  # every test hour
    # the state is the last 4 hours of the covariates, oldest first: o_t's newest hour is o_{t+1}'s previous
    first = np.flatnonzero(train.episode_ids == 0)
    np.testing.assert_array_equal(train.states[first[1], 104:156], train.states[first[2], 52:104])
    np.testing.assert_array_equal(train.next_observations[first[0]], train.observations[first[1]])
    assert set(np.unique(train.observations[:, 208:])) <= {0.0, 1.0}


def test_label_prevalence(extracted: dict[str, Extraction]) -> None:
    ex = extracted["upper_gz"]
    envs = ex.card["environments"]
    for e in envs:
        assert 0.05 < e["ventilated_hour_fraction"] < 0.6, e
        assert e["ever_ventilated_fraction"] >= e["ventilated_hour_fraction"]
    assert envs[2]["ventilated_hour_fraction"] == pytest.approx(ex.test.actions.mean())
    assert ex.card["ventilation_episodes"] > 0


@pytest.mark.parametrize("otherwise", ["opposite", "random"])
def test_spurious_channels_agree_with_the_action_at_the_configured_rates(cohorts: dict[str, Path],
                                                                         otherwise: str) -> None:
    ex = extract(cohorts["upper_gz"], config(otherwise=otherwise), progress=False)
    for demos, probs in ((ex.train, [0.1, 0.2]), (ex.test, [0.8])):
        same = demos.observations[:, 208:] == demos.actions[:, None]
        for e, p in enumerate(probs):
            rate = same[demos.env_ids == e].mean()
            expected = p if otherwise == "opposite" else p + (1 - p) / 2
            assert abs(rate - expected) < 0.02, (e, rate, expected)


def test_units_after_conversion_and_outlier_removal(extracted: dict[str, Extraction]) -> None:
    stats = extracted["upper_gz"].train.meta["standardisation"]
    mean = dict(zip(cov.NAMES, stats["mean"]))
    assert 35.5 < mean["temperature"] < 38.5  # degF rows converted
    assert 0.21 <= mean["fio2"] <= 1.0  # % rows converted to a fraction
    assert 40 < mean["weight"] < 150  # lb rows converted to kg
    assert 60 < mean["heart_rate"] < 130  # 500 bpm rows dropped
    assert mean["base_excess"] < 3  # negative base excess kept
    assert all(np.isfinite(stats["std"])) and min(stats["std"]) > 0
