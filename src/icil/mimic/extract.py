"""MIMIC-III folder -> the two demonstration files and the data card (stage `mimic_extract`).

Order: check every table's header, build the cohort from the small tables and split it into the
three environments (so a bad folder or an empty cohort stops before CHARTEVENTS is touched),
then stream CHARTEVENTS, LABEVENTS and PROCEDUREEVENTS_MV for the chosen stays only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from icil.config import MimicConfig
from icil.data import demos as demo_io
from icil.mimic import covariates as cov
from icil.mimic import datacard, environments, features, reader, ventilation
from icil.mimic.cohort import build_cohort, trajectory_hours
from icil.mimic.schema import USED, MimicInputError, check_folder, verify_compressed
from icil.mimic.synthetic import MARKER
from icil.seeding import derive_seed

CHART_FEATURES = cov.chart_item_map()
LAB_FEATURES = cov.lab_item_map()
NEGATIVE_LABS = frozenset(i for c in cov.COVARIATES if c.lab_may_be_negative for i in c.lab)
assert not set(CHART_FEATURES) & ventilation.ITEMS, "a covariate item is also a ventilation item"


@dataclass(frozen=True)
class Extraction:
    """The training demonstrations (environments 0, 1), the test environment's, and the data card."""

    train: demo_io.Demonstrations
    test: demo_io.Demonstrations
    card: dict[str, Any]


def _ids(df: pd.DataFrame, *cols: str) -> pd.DataFrame:
    """Rows with every id column present, the ids as int64."""
    df = df.dropna(subset=list(cols))
    return df.astype({c: "int64" for c in cols})


def _hours_since(times: pd.Series, intime: np.ndarray) -> np.ndarray:
    return np.floor((times.to_numpy() - intime) / np.timedelta64(1, "h")).astype(np.int64)


def _chart_keeper(stays: pd.DataFrame, hours: int, path: Path) -> Callable[[pd.DataFrame], dict[str, pd.DataFrame]]:
    """Per CHARTEVENTS chunk: covariate rows (stay row, hour, item, value; inside [INTIME, OUTTIME]
    and the first ``hours``) and ventilation rows (all of the stay's, for the durations logic)."""
    row_of = pd.Series(np.arange(len(stays)), index=stays.ICUSTAY_ID.to_numpy())
    intime, outtime = stays.INTIME.to_numpy(), stays.OUTTIME.to_numpy()
    feature_items, vent_items = list(CHART_FEATURES), list(ventilation.ITEMS)

    def keep(chunk: pd.DataFrame) -> dict[str, pd.DataFrame]:
        ok = chunk.ICUSTAY_ID.isin(row_of.index) & (chunk.ERROR.fillna(0) != 1)
        feat = chunk[ok & chunk.ITEMID.isin(feature_items) & chunk.VALUENUM.notna()]
        vent = chunk[ok & chunk.ITEMID.isin(vent_items) & chunk.VALUE.notna()]
        out = {}
        if len(feat):
            row = row_of.loc[feat.ICUSTAY_ID.to_numpy()].to_numpy()
            time = reader.to_times(feat.CHARTTIME, path, "CHARTTIME")
            hour = _hours_since(time, intime[row])
            inside = ((time.to_numpy() >= intime[row]) & (time.to_numpy() <= outtime[row]) & (hour < hours))
            out["features"] = pd.DataFrame({"row": row[inside], "time": time.to_numpy()[inside],
                                            "hour": hour[inside], "itemid": feat.ITEMID.to_numpy()[inside],
                                            "value": feat.VALUENUM.to_numpy()[inside]})
        if len(vent):
            out["ventilation"] = pd.DataFrame({
                "ICUSTAY_ID": vent.ICUSTAY_ID.to_numpy(), "ITEMID": vent.ITEMID.to_numpy(),
                "CHARTTIME": reader.to_times(vent.CHARTTIME, path, "CHARTTIME").to_numpy(),
                "VALUE": vent.VALUE.astype(str).to_numpy(), "ERROR": vent.ERROR.to_numpy()})
        return out

    return keep


def _lab_keeper(stays: pd.DataFrame, hours: int, before_h: float, path: Path) -> Callable[[pd.DataFrame], dict[str, pd.DataFrame]]:
    """Per LABEVENTS chunk: covariate rows of the stays' admissions in [INTIME - before_h, OUTTIME],
    values > 0 (base excess may be negative); labs before INTIME count as hour 0."""
    by_hadm = stays.reset_index(drop=True).reset_index()[["index", "HADM_ID", "INTIME", "OUTTIME"]]
    lab_items = list(LAB_FEATURES)

    def keep(chunk: pd.DataFrame) -> dict[str, pd.DataFrame]:
        lab = chunk[chunk.HADM_ID.isin(by_hadm.HADM_ID) & chunk.ITEMID.isin(lab_items) & chunk.VALUENUM.notna()]
        lab = lab[(lab.VALUENUM > 0) | lab.ITEMID.isin(list(NEGATIVE_LABS))]
        if not len(lab):
            return {}
        lab = lab.assign(CHARTTIME=reader.to_times(lab.CHARTTIME, path, "CHARTTIME"))
        m = lab.merge(by_hadm, on="HADM_ID")
        t = m.CHARTTIME.to_numpy()
        inside = (t >= m.INTIME.to_numpy() - np.timedelta64(int(before_h * 3600), "s")) & (t <= m.OUTTIME.to_numpy())
        m = m[inside]
        hour = np.maximum(_hours_since(m.CHARTTIME, m.INTIME.to_numpy()), 0)
        keep_h = hour < hours
        return {"features": pd.DataFrame({"row": m["index"].to_numpy()[keep_h], "time": m.CHARTTIME.to_numpy()[keep_h],
                                          "hour": hour[keep_h], "itemid": m.ITEMID.to_numpy()[keep_h],
                                          "value": m.VALUENUM.to_numpy()[keep_h]})}

    return keep


def _covariate_values(rows: pd.DataFrame, item_map: dict[int, int]) -> pd.DataFrame:
    """Map item ids to covariates, convert units and apply the ranges."""
    k = rows.itemid.map(item_map).to_numpy().astype(np.int64)
    value = features.convert_units(rows.itemid.to_numpy().astype(np.int64), k, rows.value.to_numpy())
    return rows.assign(k=k, value=features.apply_ranges(k, value))


def _gcs_totals(chart: pd.DataFrame) -> pd.DataFrame:
    """MetaVision GCS totals as extra covariate rows (from the components' converted values)."""
    row, time, total = features.mv_gcs_totals(chart.row.to_numpy(), chart.time.to_numpy(),
                                              chart.itemid.to_numpy().astype(np.int64), chart.value.to_numpy())
    frame = pd.DataFrame({"row": row, "time": time, "itemid": 0, "value": total})
    frame = frame.merge(chart[["row", "time", "hour"]].drop_duplicates(), on=["row", "time"])
    k = np.full(len(frame), features.GCS_TOTAL)
    return frame.assign(k=k, value=features.apply_ranges(k, frame.value.to_numpy()))


def _empty_features() -> pd.DataFrame:
    return pd.DataFrame({"row": pd.Series(dtype="int64"), "time": pd.Series(dtype="datetime64[ns]"),
                         "hour": pd.Series(dtype="int64"), "itemid": pd.Series(dtype="float64"),
                         "value": pd.Series(dtype="float64")})


def extract(folder: Path, cfg: MimicConfig, progress: bool = True,
            warn: Callable[[str], None] = print) -> Extraction:
    """Run the whole extraction on ``folder`` (see the module doc); bad input raises
    :class:`MimicInputError` naming the file, column or count before the events are read."""
    paths = check_folder(folder)
    verify_compressed(paths, progress)
    synthetic = (folder / MARKER).exists()
    limit = cfg.reader.memory_limit_mb
    small = {t: reader.read_table(paths[t], USED[t], limit, progress) for t in ("PATIENTS", "ADMISSIONS", "ICUSTAYS")}
    patients = _ids(small["PATIENTS"], "SUBJECT_ID")
    admissions = _ids(small["ADMISSIONS"], "SUBJECT_ID", "HADM_ID")
    icustays = _ids(small["ICUSTAYS"], "SUBJECT_ID", "HADM_ID", "ICUSTAY_ID")
    stays, counts = build_cohort(patients, admissions, icustays, cfg.cohort)
    if not len(stays):
        chain = "; ".join(f"{name}: {n}" for name, n in counts)
        raise MimicInputError(f"the cohort of {folder} is empty (stays left after each criterion: {chain})")
    env_cfg = cfg.environments
    sizes = list(env_cfg.sizes)
    if len(stays) < sum(sizes):
        msg = (f"{paths['ICUSTAYS']} gives {len(stays)} cohort stays, fewer than the {sum(sizes)} that "
               f"mimic.environments.sizes {sizes} asks for")
        if env_cfg.on_too_few == "error":
            raise MimicInputError(msg)
        sizes = environments.scaled_sizes(sizes, len(stays))
        if min(sizes) < 1:
            raise MimicInputError(f"{msg}; too few to give each of the 3 environments a stay")
        warn(f"warning: {msg}; using sizes {sizes} (set mimic.environments.on_too_few: error to stop instead)")
    env_all = environments.split_patients(len(stays), sizes, np.random.default_rng(derive_seed(env_cfg.seed, "mimic-split")))
    chosen = env_all >= 0
    sel = stays[chosen].reset_index(drop=True)
    env_of = env_all[chosen]
    hours = cfg.cohort.hours

    budget = [int(limit * 2**20 * reader.KEPT_SHARE)]
    # every other file is read (and so checked) before the long read of CHARTEVENTS
    labs = reader.stream(paths["LABEVENTS"], USED["LABEVENTS"], limit,
                         _lab_keeper(sel, hours, cfg.reader.lab_hours_before, paths["LABEVENTS"]), progress, budget)
    proc = reader.stream(paths["PROCEDUREEVENTS_MV"], USED["PROCEDUREEVENTS_MV"], limit,
                         lambda c: {"rows": c[c.ICUSTAY_ID.isin(sel.ICUSTAY_ID)
                                              & c.ITEMID.isin(list(ventilation.EXTUBATION_PROCEDURES))]},
                         progress, budget).get("rows")
    proc = reader.parse_times(proc, paths["PROCEDUREEVENTS_MV"]) if proc is not None else pd.DataFrame(
        {"ICUSTAY_ID": [], "STARTTIME": pd.Series(dtype="datetime64[ns]"), "ITEMID": []})
    chart = reader.stream(paths["CHARTEVENTS"], USED["CHARTEVENTS"], limit, _chart_keeper(sel, hours, paths["CHARTEVENTS"]),
                          progress, budget)

    vent_rows = chart.get("ventilation", pd.DataFrame(columns=["ICUSTAY_ID", "ITEMID", "CHARTTIME", "VALUE", "ERROR"]))
    eps = ventilation.episodes(ventilation.classify(vent_rows, proc))
    if not len(eps):
        warn(f"warning: no ventilation episode in {paths['CHARTEVENTS']} for any of the {len(sel)} stays: every "
             "action is 0 (check the file's ventilation item ids and CHARTTIME column)")
    actions = ventilation.hourly_flags(eps, sel, hours)

    chart_feat = _covariate_values(chart.get("features", _empty_features()), CHART_FEATURES)
    lab_feat = _covariate_values(labs.get("features", _empty_features()), LAB_FEATURES)
    rows = pd.concat([chart_feat, _gcs_totals(chart_feat), lab_feat], ignore_index=True)
    x = features.hourly_means(rows.row.to_numpy(), rows.hour.to_numpy(), rows.k.to_numpy(), rows.value.to_numpy(),
                              len(sel), hours)
    lengths = trajectory_hours(sel, hours)
    train = env_of < 2
    z, stats = features.impute_and_standardise(x, lengths, train)
    obs, lengths_w = features.windows(z, lengths, cfg.features.window, cfg.features.padding)
    acts = actions[:, cfg.features.window - 1:] if cfg.features.padding == "drop" else actions
    if lengths_w.min() < 2:
        raise MimicInputError(f"some trajectories have fewer than 2 steps after windowing (min {lengths_w.min()}); "
                              "raise mimic.cohort.min_icu_hours or change mimic.features.padding")
    meta = {"env": "mimic", "source": "synthetic" if synthetic else "MIMIC-III v1.4", "synthetic": synthetic,
            "n_actions": 2, "covariates": list(cov.NAMES), "window": cfg.features.window,
            "padding": cfg.features.padding, "n_channels": env_cfg.n_channels, "otherwise": env_cfg.otherwise,
            "standardisation": {k: v.tolist() for k, v in stats.items()}}
    rng = np.random.default_rng(derive_seed(env_cfg.seed, "mimic-spurious"))
    train_demos = environments.demonstrations(obs, acts, lengths_w, env_of, [0, 1], list(env_cfg.train_p),
                                              env_cfg.n_channels, env_cfg.otherwise, rng, True,
                                              {**meta, "split": "train", "spurious_p": list(env_cfg.train_p)})
    test_demos = environments.demonstrations(obs, acts, lengths_w, env_of, [2], [env_cfg.test_p],
                                             env_cfg.n_channels, env_cfg.otherwise, rng, False,
                                             {**meta, "split": "test", "spurious_p": [env_cfg.test_p]})
    card = datacard.build(counts, sizes, list(env_cfg.sizes), env_of, actions, lengths, x, train_demos, test_demos,
                          meta, n_episodes=len(eps))
    return Extraction(train_demos, test_demos, card)
