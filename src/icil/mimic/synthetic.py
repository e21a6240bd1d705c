"""A synthetic cohort written in exactly MIMIC-III v1.4's schema (every column of the eight tables,
CareVue and MetaVision item ids, either file style), for tests and as the pipeline's default source.

Physiology: each ICU stay has a latent severity z_t (an AR(1) process, lowered by ventilation);
every covariate's hourly mean is its normal value plus a loading times z_t, a per-patient offset
and, while ventilated, ventilator effects (set respiratory rate, FiO2, "ET/Trach" verbal GCS).
The clinician intubates with probability sigmoid(-4.5 + 1.8 z_t) per hour and extubates (after
at least 4 hours) with probability sigmoid(-2 - 1.5 z_t), so ventilation depends on the state.
Every hard case of ``shared/research/mimic.md`` §6 is present (see :data:`HARD_CASES`).
A ``SYNTHETIC.json`` marker in the folder labels everything derived from it as synthetic.
"""

from __future__ import annotations

import gzip
import io
import json
from pathlib import Path

import numpy as np
import pandas as pd

from icil.config import MimicSyntheticConfig
from icil.mimic import covariates as cov
from icil.mimic import ventilation as vent
from icil.mimic.schema import TABLES, file_name

MARKER = "SYNTHETIC.json"
HARD_CASES = (
    "temperatures in degF (678, 223761) and FiO2 in % (3420, 223835, 50816); weights in lb and oz",
    "values beyond the outlier bounds (heart rate 500) and between outlier and valid bounds (360)",
    "MetaVision rows with ERROR = 1 (features and ventilator settings); non-numeric VALUE rows",
    "labs 3 h before INTIME (kept, hour 0) and 10 h before (dropped); labs without HADM_ID",
    "negative base excess; patients over 89 with DOB 300 years before the first admission",
    "several admissions and ICU stays per subject; NICU stays; minors; stays < 12 h and > 240 h; no OUTTIME",
    "ventilator mode text ('Other/Remarks', 'Other'), O2 devices with trailing spaces, setting gaps > 8 h",
    "extubation by CHARTEVENTS 640 and by PROCEDUREEVENTS_MV 227194/225468/225477; isolated setting rows",
    "ventilation episodes crossing INTIME and OUTTIME",
)
CARE_UNITS = ("MICU", "SICU", "CCU", "CSRU", "TSICU")
SCALES = {"temperature": 0.6, "ph": 0.05, "spo2": 1.5, "fio2": 0.05, "gcs_total": 2.0, "gcs_eye": 0.6,
          "gcs_verbal": 0.8, "gcs_motor": 0.6, "base_excess": 3.0, "cvp": 3.0, "inr": 0.3}
LOADINGS = {"heart_rate": 1.2, "respiratory_rate": 1.5, "spo2": -1.5, "temperature": 0.5, "gcs_total": -1.0,
            "gcs_eye": -1.0, "gcs_verbal": -1.0, "gcs_motor": -1.0, "lactate": 1.5, "ph": -1.0, "pao2": -1.0,
            "paco2": 1.0, "wbc": 0.8, "systolic_bp": -0.5, "mean_bp": -0.5, "creatinine": 0.5, "bun": 0.5,
            "base_excess": -1.0, "bicarbonate": -0.5, "fio2": 1.0}
VITALS = ("heart_rate", "systolic_bp", "diastolic_bp", "mean_bp", "respiratory_rate", "spo2")
GCS = ("gcs_eye", "gcs_verbal", "gcs_motor")
BLOOD_GAS = ("ph", "pao2", "paco2", "base_excess", "total_co2", "lactate", "calcium_ionized")
LAB_PANEL = tuple(c.name for c in cov.COVARIATES[14:] if c.name not in BLOOD_GAS)
START = np.datetime64("2100-01-01T00:00:00", "s")
HOUR = np.timedelta64(3600, "s")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _times(t: np.ndarray) -> np.ndarray:
    """datetime64[s] [n] -> MIMIC text ``YYYY-MM-DD HH:MM:SS`` (NaT -> empty)."""
    text = np.datetime_as_string(t, unit="s")
    return np.char.replace(text.astype("U19"), "T", " ").astype(object)


def _minutes(rng: np.random.Generator, n: int) -> np.ndarray:
    return (rng.integers(0, 60, n) * 60).astype("timedelta64[s]")


class _Events:
    """Rows of one events table collected as column lists."""

    def __init__(self) -> None:
        self.cols: dict[str, list[np.ndarray]] = {}

    def add(self, **cols: np.ndarray) -> None:
        n = max(len(np.atleast_1d(v)) for v in cols.values())
        for k, v in cols.items():
            v = np.atleast_1d(v)
            self.cols.setdefault(k, []).append(np.repeat(v, n) if len(v) == 1 and n > 1 else v)

    def frame(self) -> pd.DataFrame:
        return pd.DataFrame({k: np.concatenate(v) for k, v in self.cols.items()})


def _people(rng: np.random.Generator, n: int) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """PATIENTS, ADMISSIONS and ICUSTAYS with their hard cases (times as datetime64)."""
    subject = 10_000 + np.arange(n)
    kind = rng.choice(["adult", "old", "neonate", "minor"], n, p=[0.89, 0.05, 0.03, 0.03])
    age = np.where(kind == "adult", rng.uniform(18, 89, n), np.where(kind == "minor", rng.uniform(1, 17, n), 0.0))
    n_adm = 1 + (rng.random(n) < 0.25)
    adm_subject = np.repeat(np.arange(n), n_adm)
    first_adm = START + (rng.uniform(0, 95 * 365.25, n) * 86400).astype("timedelta64[s]")
    second = np.concatenate([[0], np.cumsum(n_adm)[:-1]])
    adm_order = np.arange(len(adm_subject)) - second[adm_subject]
    admit = first_adm[adm_subject] + (adm_order * rng.uniform(30, 400, len(adm_subject)) * 86400).astype(
        "timedelta64[s]")
    age = np.where(kind == "old", 300.0, age)  # MIMIC-III: DOB exactly 300 years before the first admission
    dob = first_adm - (age * 365.2425 * 86400).astype("timedelta64[s]")
    dob = np.where(kind == "neonate", first_adm - (rng.uniform(0, 2, n) * 86400).astype("timedelta64[s]"), dob)
    dob = dob.astype("datetime64[D]").astype("datetime64[s]")
    n_adm_total = len(adm_subject)
    hadm = 100_000 + np.arange(n_adm_total)
    n_stay = 1 + (rng.random(n_adm_total) < 0.15)
    stay_adm = np.repeat(np.arange(n_adm_total), n_stay)
    first_stay = np.concatenate([[0], np.cumsum(n_stay)[:-1]])
    stay_order = np.arange(len(stay_adm)) - first_stay[stay_adm]
    m = len(stay_adm)
    u = rng.random(m)
    los = np.where(u < 0.06, rng.uniform(2, 11.5, m), np.where(u < 0.09, rng.uniform(241, 400, m),
                                                               rng.uniform(12, 120, m)))
    intime = admit[stay_adm] + (rng.uniform(1, 20, m) * 3600).astype("timedelta64[s]") \
        + (stay_order * 14 * 86400).astype("timedelta64[s]")
    intime = intime.astype("datetime64[m]").astype("datetime64[s]")
    outtime = (intime + (los * 3600).astype("timedelta64[s]")).astype("datetime64[m]").astype("datetime64[s]")
    no_out = rng.random(m) < 0.015
    subj_of_stay = adm_subject[stay_adm]
    unit = np.where(kind[subj_of_stay] == "neonate", "NICU", rng.choice(CARE_UNITS, m))
    dbsource = np.where(rng.random(m) < 0.5, "carevue", "metavision")
    disch = np.maximum.reduceat(outtime.astype("int64"), first_stay) + 86400 * 2
    patients = pd.DataFrame({
        "ROW_ID": np.arange(1, n + 1), "SUBJECT_ID": subject, "GENDER": rng.choice(["M", "F"], n),
        "DOB": dob, "DOD": pd.NaT, "DOD_HOSP": pd.NaT, "DOD_SSN": pd.NaT, "EXPIRE_FLAG": 0})
    admissions = pd.DataFrame({
        "ROW_ID": np.arange(1, n_adm_total + 1), "SUBJECT_ID": subject[adm_subject], "HADM_ID": hadm,
        "ADMITTIME": admit, "DISCHTIME": disch.astype("datetime64[s]"), "DEATHTIME": pd.NaT,
        "ADMISSION_TYPE": rng.choice(["EMERGENCY", "ELECTIVE", "URGENT"], n_adm_total),
        "ADMISSION_LOCATION": "EMERGENCY ROOM ADMIT", "DISCHARGE_LOCATION": "HOME",
        "INSURANCE": rng.choice(["Medicare", "Private", "Medicaid"], n_adm_total), "LANGUAGE": "ENGL",
        "RELIGION": "NOT SPECIFIED", "MARITAL_STATUS": "SINGLE", "ETHNICITY": "UNKNOWN/NOT SPECIFIED",
        "EDREGTIME": pd.NaT, "EDOUTTIME": pd.NaT, "DIAGNOSIS": "SYNTHETIC, NOT A PATIENT",
        "HOSPITAL_EXPIRE_FLAG": 0, "HAS_CHARTEVENTS_DATA": 1})
    icustays = pd.DataFrame({
        "ROW_ID": np.arange(1, m + 1), "SUBJECT_ID": subject[subj_of_stay], "HADM_ID": hadm[stay_adm],
        "ICUSTAY_ID": 200_000 + np.arange(m), "DBSOURCE": dbsource, "FIRST_CAREUNIT": unit, "LAST_CAREUNIT": unit,
        "FIRST_WARDID": 7, "LAST_WARDID": 7, "INTIME": intime,
        "OUTTIME": np.where(no_out, np.datetime64("NaT"), outtime),
        "LOS": np.where(no_out, np.nan, np.round(los / 24, 4))})
    return patients, admissions, icustays


def _simulate(rng: np.random.Generator, n: int, hours: int) -> tuple[np.ndarray, np.ndarray]:
    """Latent severity float64 [n, hours] and the clinician's ventilation int [n, hours]."""
    z = np.zeros((n, hours))
    v = np.zeros((n, hours), np.int64)
    z[:, 0] = rng.normal(0.3, 1.0, n)
    v[:, 0] = rng.random(n) < _sigmoid(-2.2 + 1.6 * z[:, 0])
    on_for = v[:, 0].copy()
    for t in range(1, hours):
        z[:, t] = 0.92 * z[:, t - 1] + 0.35 * rng.normal(size=n) - 0.12 * v[:, t - 1] + 0.03
        start = rng.random(n) < _sigmoid(-4.5 + 1.8 * z[:, t])
        stop = (on_for >= 4) & (rng.random(n) < _sigmoid(-2.0 - 1.5 * z[:, t]))
        v[:, t] = np.where(v[:, t - 1] == 1, ~stop, start)
        on_for = np.where(v[:, t] == 1, on_for + 1, 0)
    return z, v


def _hourly_means(rng: np.random.Generator, z: np.ndarray, v: np.ndarray) -> np.ndarray:
    """float64 [n, hours, 52]: each covariate's hourly mean, within its valid range."""
    n, hours = z.shape
    normal = np.array([c.normal for c in cov.COVARIATES])
    scale = np.array([SCALES.get(c.name, 0.12 * abs(c.normal)) for c in cov.COVARIATES])
    load = np.array([LOADINGS.get(c.name, rng.uniform(-0.3, 0.3)) for c in cov.COVARIATES])
    offset = rng.normal(0, 0.5, (n, 1, cov.N_COVARIATES))
    mu = normal + scale * (load * z[..., None] + offset)
    on = v[..., None] == 1
    effects = {"respiratory_rate": (14.0, 1.0), "fio2": (0.5, 0.1), "gcs_verbal": (1.0, 0.0),
               "spo2": (97.0, 1.0), "paco2": (38.0, 3.0)}
    for name, (value, spread) in effects.items():
        k = cov.NAMES.index(name)
        mu[..., k] = np.where(on[..., 0], value + spread * rng.normal(size=(n, hours)), mu[..., k])
    k_total = cov.NAMES.index("gcs_total")
    mu[..., k_total] = sum(mu[..., cov.NAMES.index(g)] for g in GCS)
    lo = np.array([c.valid_low for c in cov.COVARIATES])
    hi = np.array([c.valid_high for c in cov.COVARIATES])
    return np.clip(mu, lo, hi)


def _chart_item(c: cov.Covariate, carevue: np.ndarray, alt: np.ndarray) -> np.ndarray:
    """The item id charting covariate ``c`` per event: CareVue or MetaVision id, an alternative unit's
    id (degF, lb, %) where ``alt``; 0 where the system has no item for it."""
    cv = c.carevue[0] if c.carevue else 0
    mv = c.metavision[0] if c.metavision else 0
    alternatives = {"temperature": (678, 223761), "weight": (3581, 226531), "fio2": (3420, 223835)}
    if c.name in alternatives:
        a_cv, a_mv = alternatives[c.name]
        cv_ids, mv_ids = np.where(alt, a_cv, cv), np.where(alt, a_mv, mv)
        if c.name == "fio2":  # 3420 and 223835 are always in %; 189 is a fraction
            cv_ids = np.where(alt, 3420, 189)
        return np.where(carevue, cv_ids, mv_ids)
    return np.where(carevue, cv, mv)


def _value_in_unit(c: cov.Covariate, itemid: np.ndarray, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values as charted in the item's unit, and the VALUEUOM text."""
    v = value.copy()
    uom = np.full(len(v), c.unit, dtype=object)
    if c.name == "temperature":
        f = np.isin(itemid, list(cov.TEMPERATURE_F))
        v[f] = v[f] * 9 / 5 + 32
        uom[f], uom[~f] = "Deg. F", "Deg. C"
    elif c.name == "weight":
        lb = np.isin(itemid, list(cov.WEIGHT_LB))
        v[lb] /= 0.45359237
        uom[lb] = "lb"
    elif c.name == "fio2":
        pct = np.isin(itemid, [3420, 223835, 50816])
        v[pct] *= 100
        uom[pct] = "%"
    return v, uom


def _feature_events(rng: np.random.Generator, stays: pd.DataFrame, mu: np.ndarray, v: np.ndarray,
                    chart: _Events, labs: _Events) -> None:
    """Covariate rows: vitals hourly, temperature and GCS every 4 h, FiO2 hourly on the ventilator,
    lab panels every 6 h (one 3 h and some 10 h before INTIME), blood gases every 3 h on the ventilator."""
    n, hours = v.shape
    carevue = (stays.DBSOURCE == "carevue").to_numpy()
    alt_unit = rng.random(n) < 0.5
    has_cvp = rng.random(n) < 0.3
    panel_offset = rng.integers(0, 6, n)
    h = np.arange(hours)[None, :]
    los_h = np.nan_to_num(stays.LOS.to_numpy() * 24, nan=hours)
    inside = h < np.minimum(los_h, hours)[:, None]
    schedules = {name: rng.random((n, hours)) < 0.92 for name in VITALS}
    schedules["temperature"] = (h % 4 == 0) & (rng.random((n, hours)) < 0.9)
    schedules.update({g: (h % 4 == 1) & (rng.random((n, hours)) < 0.9) for g in (*GCS, "gcs_total")})
    schedules["fio2"] = np.where(v == 1, rng.random((n, hours)) < 0.8, (h % 8 == 2) & (rng.random((n, hours)) < 0.3))
    schedules["cvp"] = has_cvp[:, None] & (h % 2 == 0)
    schedules["weight"] = (h == 0) & (rng.random((n, 1)) < 0.9)
    panel = (h % 6 == panel_offset[:, None])
    gas = np.where(v == 1, h % 3 == 0, h % 12 == 5)
    schedules.update({name: panel & (rng.random((n, hours)) < 0.85) for name in LAB_PANEL})
    schedules.update({name: gas & (rng.random((n, hours)) < 0.9) for name in BLOOD_GAS})
    before = rng.random(n) < 0.4
    ids = stays[["SUBJECT_ID", "HADM_ID", "ICUSTAY_ID"]].to_numpy()
    intime = stays.INTIME.to_numpy().astype("datetime64[s]")
    for k, c in enumerate(cov.COVARIATES):
        rows, hrs = np.nonzero(schedules[c.name] & inside)
        noise = rng.normal(size=len(rows))
        value = mu[rows, hrs, k] * (1 + 0.03 * noise) if c.normal else mu[rows, hrs, k] + 0.3 * noise
        time = intime[rows] + hrs * HOUR + _minutes(rng, len(rows))
        if c.name in (*GCS, "gcs_total"):  # the components of one assessment share their CHARTTIME
            time = intime[rows] + hrs * HOUR + np.timedelta64(15 * 60, "s")
        to_lab = rng.random(len(rows)) < (0.1 if c.name == "fio2" else 0.85 if c.lab else 0.0)
        if c.lab:  # labs 3 h before INTIME (counted in hour 0) and 10 h before (outside the window)
            pre = np.flatnonzero(before)
            far = pre[::3]
            rows, hrs = np.concatenate([rows, pre, far]), np.concatenate([hrs, 0 * pre, 0 * far])
            value = np.concatenate([value, mu[pre, 0, k], mu[far, 0, k]])
            time = np.concatenate([time, intime[pre] - 3 * HOUR + _minutes(rng, len(pre)), intime[far] - 10 * HOUR])
            to_lab = np.concatenate([to_lab, np.ones(len(pre) + len(far), bool)])
        item = _chart_item(c, carevue[rows], alt_unit[rows])
        to_lab |= (item == 0) & bool(c.lab)
        if c.lab:
            lab_item = np.array(c.lab)[rng.integers(0, len(c.lab), len(rows))]
            lv, luom = _value_in_unit(c, lab_item, value)
            sel = np.flatnonzero(to_lab)
            hadm = ids[rows[sel], 1].astype(float)
            hadm[rng.random(len(sel)) < 0.02] = np.nan
            labs.add(SUBJECT_ID=ids[rows[sel], 0], HADM_ID=hadm, ITEMID=lab_item[sel], CHARTTIME=time[sel],
                     VALUE=np.char.mod("%.4g", lv[sel]).astype(object), VALUENUM=lv[sel], VALUEUOM=luom[sel],
                     FLAG=np.where(np.abs(value[sel] - c.normal) > 0.3 * abs(c.normal) + 1e-9, "abnormal", None))
        sel = np.flatnonzero(~to_lab & (item > 0))
        cv_value, uom = _value_in_unit(c, item[sel], value[sel])
        text = np.char.mod("%.4g", cv_value).astype(object)
        if c.name == "gcs_verbal":  # intubated patients' verbal score is charted as text
            intubated = v[rows[sel], np.minimum(hrs[sel], hours - 1)] == 1
            text = np.where(intubated, np.where(carevue[rows[sel]], "1.0 ET/Trach", "No Response-ETT"), text)
        _chart_rows(rng, chart, ids[rows[sel]], item[sel], time[sel], cv_value, uom, carevue[rows[sel]], text=text)
    _feature_hard_cases(rng, stays, carevue, inside, chart)


def _chart_rows(rng: np.random.Generator, chart: _Events, ids: np.ndarray, item: np.ndarray, time: np.ndarray,
                value: np.ndarray | None, uom: np.ndarray, carevue: np.ndarray, text: np.ndarray | None = None,
                error: np.ndarray | None = None) -> None:
    """CHARTEVENTS rows with the CareVue / MetaVision column conventions."""
    n = len(item)
    vnum = np.full(n, np.nan) if value is None else value.astype(float)
    vtext = text if text is not None else np.char.mod("%.4g", vnum).astype(object)
    err = np.where(carevue, np.nan, 0.0) if error is None else np.where(carevue, np.nan, error)
    chart.add(SUBJECT_ID=ids[:, 0], HADM_ID=ids[:, 1], ICUSTAY_ID=ids[:, 2], ITEMID=item, CHARTTIME=time,
              STORETIME=time + _minutes(rng, n), CGID=rng.integers(14000, 21000, n), VALUE=vtext, VALUENUM=vnum,
              VALUEUOM=uom, WARNING=np.where(carevue, np.nan, 0.0), ERROR=err,
              RESULTSTATUS=np.where(carevue, "Manual", None), STOPPED=np.where(carevue, "NotStopd", None))


def _feature_hard_cases(rng: np.random.Generator, stays: pd.DataFrame, carevue: np.ndarray, inside: np.ndarray,
                        chart: _Events) -> None:
    """Heart rates beyond the bounds, MetaVision ERROR = 1 rows, non-numeric VALUE rows."""
    n = len(stays)
    ids = stays[["SUBJECT_ID", "HADM_ID", "ICUSTAY_ID"]].to_numpy()
    intime = stays.INTIME.to_numpy().astype("datetime64[s]")
    pick = rng.choice(n, max(3, n // 20), replace=False)
    hr = cov.COVARIATES[0]
    for value in (500.0, 360.0):
        item = np.where(carevue[pick], hr.carevue[0], hr.metavision[0])
        _chart_rows(rng, chart, ids[pick], item, intime[pick] + 2 * HOUR + 30 * 60 * np.timedelta64(1, "s"),
                    np.full(len(pick), value), np.full(len(pick), "bpm", object), carevue[pick])
    mv = np.flatnonzero(~carevue)
    err = rng.choice(mv, max(1, len(mv) // 10), replace=False) if len(mv) else mv
    _chart_rows(rng, chart, ids[err], np.full(len(err), hr.metavision[0]), intime[err] + 3 * HOUR,
                np.full(len(err), 300.0), np.full(len(err), "bpm", object), carevue[err], error=np.ones(len(err)))
    item = np.where(carevue[pick], 723, 223900)
    _chart_rows(rng, chart, ids[pick], item, intime[pick] + 5 * HOUR, None, np.full(len(pick), None, object),
                carevue[pick], text=np.full(len(pick), "Unable to assess", object))


def _ventilation_events(rng: np.random.Generator, stays: pd.DataFrame, v: np.ndarray, chart: _Events,
                        procedures: _Events) -> None:
    """Settings every 1-4 h while ventilated (gaps > 8 h in some), extubation by 640 or by
    PROCEDUREEVENTS_MV, oxygen devices after it, and the classification's hard cases."""
    n, hours = v.shape
    carevue = (stays.DBSOURCE == "carevue").to_numpy()
    ids = stays[["SUBJECT_ID", "HADM_ID", "ICUSTAY_ID"]].to_numpy()
    intime = stays.INTIME.to_numpy().astype("datetime64[s]")
    los_h = np.nan_to_num(stays.LOS.to_numpy() * 24, nan=hours)
    every = rng.integers(1, 5, n)
    rows, times, items, texts, values = [], [], [], [], []

    def emit(i: int, t: np.datetime64, item: int, text: str, value: float = np.nan) -> None:
        rows.append(i); times.append(t); items.append(item); texts.append(text); values.append(value)

    for i in range(n):
        end_h = min(hours, int(np.ceil(los_h[i])))
        on = v[i, :end_h]
        edges = np.diff(np.concatenate([[0], on, [0]]))
        for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            first = intime[i] + a * HOUR - (30 * 60 * np.timedelta64(1, "s") if a == 0 and rng.random() < 0.3
                                            else np.timedelta64(0, "s"))
            gap = (b - a > 14) and rng.random() < 0.3
            last = b + (2 if b == end_h and rng.random() < 0.3 else 0)  # crossing OUTTIME
            for hh in range(a, last, every[i]):
                if gap and a + 2 <= hh < a + 12:
                    continue
                t = first if hh == a else intime[i] + hh * HOUR + np.timedelta64(int(rng.integers(0, 60)) * 60, "s")
                if carevue[i]:
                    emit(i, t, vent.MODE_CAREVUE, str(rng.choice(["Assist Control", "SIMV+PS", "CMV"])))
                    emit(i, t, 682, "", float(rng.uniform(350, 600)))
                    emit(i, t, 60, "", float(rng.uniform(5, 12)))
                else:
                    emit(i, t, vent.MODE_MV, str(rng.choice(["CMV/ASSIST/AutoFlow", "PRVC/AC", "CPAP/PSV"])))
                    emit(i, t, 224685, "", float(rng.uniform(350, 600)))
                    if rng.random() < 0.3:
                        emit(i, t, vent.VENT_TYPE_MV, "Drager")
            if b < end_h:
                t_ext = intime[i] + b * HOUR + np.timedelta64(int(rng.integers(0, 60)) * 60, "s")
                if rng.random() < 0.85:
                    if carevue[i]:
                        emit(i, t_ext, vent.SIGNIFICANT_EVENTS, "Self Extubation" if rng.random() < 0.1 else "Extubated")
                    else:
                        item = int(rng.choice([227194, 225468, 225477], p=[0.85, 0.1, 0.05]))
                        procedures.add(SUBJECT_ID=ids[i, 0], HADM_ID=ids[i, 1], ICUSTAY_ID=ids[i, 2], STARTTIME=t_ext,
                                       ENDTIME=t_ext + np.timedelta64(60, "s"), ITEMID=item)
                for hh in range(b + 1, end_h, 4):
                    if rng.random() < 0.7:
                        t = intime[i] + hh * HOUR + np.timedelta64(10 * 60, "s")
                        if carevue[i]:
                            emit(i, t, vent.O2_DEVICE_CAREVUE, "Nasal Cannula")
                        else:
                            emit(i, t, vent.O2_DEVICE_MV, str(rng.choice(["Nasal cannula", "Trach mask ", "Venti mask "])))
        if not on.any() and end_h > 6:
            u = rng.random()
            t0 = intime[i] + 3 * HOUR
            if u < 0.05:  # an isolated setting row: no episode
                emit(i, t0, 682 if carevue[i] else 224685, "", 450.0)
            elif u < 0.10:  # mode text that is not mechanical ventilation
                for k in (0, 2):
                    emit(i, t0 + k * HOUR, *((vent.MODE_CAREVUE, "Other/Remarks") if carevue[i]
                                            else (vent.VENT_TYPE_MV, "Other")))
            elif u < 0.15 and not carevue[i]:  # ventilator settings flagged as errors
                for k in (0, 2):
                    rows.append(-1 - i); times.append(t0 + k * HOUR); items.append(224685); texts.append("")
                    values.append(450.0)
            elif u < 0.35:
                emit(i, t0, *((vent.O2_DEVICE_CAREVUE, "Nasal Cannula") if carevue[i]
                              else (vent.O2_DEVICE_MV, "Nasal cannula")))
    r = np.array(rows, np.int64)
    error = (r < 0).astype(float)
    r = np.where(r < 0, -1 - r, r)
    vals = np.array(values, float)
    text = np.array(texts, object)
    text = np.where(text == "", np.char.mod("%.4g", vals).astype(object), text)
    _chart_rows(rng, chart, ids[r], np.array(items, np.int64), np.array(times, "datetime64[s]"), vals,
                np.where(np.isnan(vals), None, "").astype(object), carevue[r], text=text, error=error)


def _dictionaries() -> tuple[pd.DataFrame, pd.DataFrame]:
    """Our own small D_ITEMS and D_LABITEMS: only the item ids this project uses, our labels."""
    chart_ids = sorted({*cov.chart_item_map(), *vent.ITEMS})
    names = {i: cov.COVARIATES[k].name for i, k in cov.chart_item_map().items()}
    blank_linksto = {vent.VENT_TYPE_MV, vent.MODE_MV, vent.O2_DEVICE_MV}
    d_items = pd.DataFrame({
        "ROW_ID": np.arange(1, len(chart_ids) + 1), "ITEMID": chart_ids,
        "LABEL": [names.get(i, f"ventilation item {i}") for i in chart_ids],
        "ABBREVIATION": [names.get(i, "vent") if i > 220000 else None for i in chart_ids],
        "DBSOURCE": ["metavision" if i > 220000 else "carevue" for i in chart_ids],
        "LINKSTO": [None if i in blank_linksto else "chartevents" for i in chart_ids],
        "CATEGORY": ["synthetic"] * len(chart_ids), "UNITNAME": None, "PARAM_TYPE": None, "CONCEPTID": None})
    lab_ids = sorted(cov.lab_item_map())
    lab_names = {i: cov.COVARIATES[k].name for i, k in cov.lab_item_map().items()}
    d_lab = pd.DataFrame({"ROW_ID": np.arange(1, len(lab_ids) + 1), "ITEMID": lab_ids,
                          "LABEL": [lab_names[i] for i in lab_ids], "FLUID": "Blood", "CATEGORY": "synthetic",
                          "LOINC_CODE": None})
    return d_items, d_lab


def _finish(df: pd.DataFrame, table: str) -> pd.DataFrame:
    """Every column of ``table`` in order (absent ones empty), ROW_ID numbered, times as MIMIC text."""
    df = df.copy()
    df["ROW_ID"] = np.arange(1, len(df) + 1)
    for col in TABLES[table]:
        if col not in df:
            df[col] = None
        elif pd.api.types.is_datetime64_any_dtype(df[col]):
            text = _times(df[col].to_numpy().astype("datetime64[s]"))
            df[col] = np.where(df[col].isna().to_numpy(), None, text)
    for col in ("HADM_ID", "ICUSTAY_ID", "ITEMID", "CGID", "WARNING", "ERROR", "SUBJECT_ID"):
        if col in df and df[col].dtype.kind == "f":
            df[col] = df[col].astype("Int64")
    return df[list(TABLES[table])]


WRITE_ROWS = 500_000
"""Rows converted to text and written at a time (bounds the generator's memory)."""


def _gzip_text(path: Path) -> io.TextIOWrapper:
    """A text stream into a gzip file whose header carries no write time (mtime 0), so equal tables give
    equal bytes."""
    return io.TextIOWrapper(gzip.GzipFile(path, "wb", compresslevel=1, mtime=0), newline="")


def write_table(df: pd.DataFrame, folder: Path, table: str, style: str) -> Path:
    """Write ``table`` in ``style`` (upper-case gz or lower-case csv headers); returns its path."""
    path = folder / file_name(table, style)
    df = df.reset_index(drop=True)
    with (_gzip_text(path) if style == "upper_gz" else open(path, "w", newline="")) as fh:
        for start in range(0, max(len(df), 1), WRITE_ROWS):
            out = _finish(df.iloc[start:start + WRITE_ROWS], table)
            out["ROW_ID"] += start
            if style == "lower_csv":
                out.columns = [c.lower() for c in out.columns]
            out.to_csv(fh, index=False, header=start == 0)
    return path


def generate(folder: Path, cfg: MimicSyntheticConfig) -> dict[str, int]:
    """Write the eight tables and the :data:`MARKER` into ``folder``; returns rows per table."""
    rng = np.random.default_rng(cfg.seed)
    patients, admissions, icustays = _people(rng, cfg.n_subjects)
    z, v = _simulate(rng, len(icustays), cfg.simulated_hours)
    mu = _hourly_means(rng, z, v)
    chart, labs, procedures = _Events(), _Events(), _Events()
    _feature_events(rng, icustays, mu, v, chart, labs)
    _ventilation_events(rng, icustays, v, chart, procedures)
    proc = procedures.frame() if procedures.cols else pd.DataFrame(columns=["ICUSTAY_ID"])
    proc = proc.assign(VALUE=1.0, VALUEUOM="None", LOCATION=None, LOCATIONCATEGORY=None,
                       STORETIME=proc.get("ENDTIME"), CGID=15000, ORDERID=np.arange(len(proc)) + 1,
                       LINKORDERID=np.arange(len(proc)) + 1, ORDERCATEGORYNAME="Procedures",
                       ORDERCATEGORYDESCRIPTION="Task", ISOPENBAG=0, CONTINUEINNEXTDEPT=0,
                       STATUSDESCRIPTION="FinishedRunning")
    d_items, d_labitems = _dictionaries()
    chart_df = chart.frame().sort_values(["ICUSTAY_ID", "CHARTTIME"], kind="stable")
    tables = {"PATIENTS": patients, "ADMISSIONS": admissions, "ICUSTAYS": icustays, "CHARTEVENTS": chart_df,
              "LABEVENTS": labs.frame(), "PROCEDUREEVENTS_MV": proc, "D_ITEMS": d_items, "D_LABITEMS": d_labitems}
    folder.mkdir(parents=True, exist_ok=True)
    for name, df in tables.items():
        write_table(df, folder, name, cfg.file_style)
    rows = {name: len(df) for name, df in tables.items()}
    (folder / MARKER).write_text(json.dumps({"generator": "icil.mimic.synthetic", "synthetic": True,
                                             "config": cfg.__dict__, "rows": rows, "hard_cases": HARD_CASES},
                                            indent=2) + "\n")
    return rows
