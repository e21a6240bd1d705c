"""The 52 covariates (``shared/research/mimic.md`` §3.4; the authors' own list was never published).

Each covariate merges CareVue and MetaVision CHARTEVENTS item ids and LABEVENTS item ids, has one
unit after conversion and the MIMIC-Extract style ranges (outlier low, valid low, normal, valid
high, outlier high): a value outside the outlier bounds is dropped, a value between an outlier and
a valid bound is clipped to the valid bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Covariate:
    """One covariate: its item ids, unit and ranges (outlier low/high, valid low/high, normal)."""

    name: str
    carevue: tuple[int, ...]
    metavision: tuple[int, ...]
    lab: tuple[int, ...]
    unit: str
    outlier_low: float
    valid_low: float
    normal: float
    valid_high: float
    outlier_high: float
    lab_may_be_negative: bool = False


def _c(name: str, cv: tuple[int, ...], mv: tuple[int, ...], lab: tuple[int, ...], unit: str,
       ranges: tuple[float, float, float, float, float], negative: bool = False) -> Covariate:
    return Covariate(name, cv, mv, lab, unit, *ranges, lab_may_be_negative=negative)


COVARIATES: tuple[Covariate, ...] = (
    _c("heart_rate", (211,), (220045,), (), "bpm", (0, 0, 86, 350, 390)),
    _c("systolic_bp", (51, 455, 442, 6701, 3313, 3315, 3317, 3321, 3323), (220050, 220179, 225309, 224167, 227243),
       (), "mmHg", (0, 0, 118, 375, 375)),
    _c("diastolic_bp", (8368, 8441, 8440, 8555, 8502, 8503, 8504, 8506, 8507), (220051, 220180, 225310, 224643),
       (), "mmHg", (0, 0, 59, 375, 375)),
    _c("mean_bp", (52, 456, 6702, 224, 3312, 3314, 3316, 3320, 3322, 443), (220052, 220181, 225312, 224322), (),
       "mmHg", (0, 14, 77, 330, 375)),
    _c("respiratory_rate", (618, 615, 3603), (220210, 224690), (), "insp/min", (0, 0, 19, 300, 330)),
    _c("temperature", (676, 677, 678, 679), (223762, 223761), (), "degC", (14.2, 26, 37, 45, 47)),
    _c("spo2", (646,), (220277,), (), "%", (0, 0, 98, 100, 150)),
    _c("gcs_total", (198,), (), (), "points", (3, 3, 11, 15, 15)),
    _c("gcs_eye", (184,), (220739,), (), "points", (1, 1, 4, 4, 4)),
    _c("gcs_verbal", (723,), (223900,), (), "points", (1, 1, 4, 5, 5)),
    _c("gcs_motor", (454,), (223901,), (), "points", (1, 1, 6, 6, 6)),
    _c("fio2", (3420, 3422, 189, 727), (223835,), (50816,), "fraction", (0.2, 0.21, 0.21, 1, 1.1)),
    _c("cvp", (113,), (220074,), (), "mmHg", (-10, 0, 10, 40, 60)),
    _c("weight", (763, 3580, 3581, 3582, 3693), (224639, 226512, 226531), (), "kg", (0, 0, 81.8, 250, 250)),
    _c("glucose", (807, 811, 1529, 3745, 3744), (220621, 225664, 226537), (50931, 50809), "mg/dL",
       (0, 33, 128, 2000, 2200)),
    _c("sodium", (837, 1536), (220645, 226534), (50983, 50824), "mEq/L", (0, 50, 142, 225, 250)),
    _c("potassium", (829, 1535), (227442, 227464), (50971, 50822), "mEq/L", (0, 0, 4.1, 12, 15)),
    _c("chloride", (788, 1523), (220602, 226536), (50902, 50806), "mEq/L", (0, 50, 104, 175, 200)),
    _c("bicarbonate", (), (227443,), (50882, 50803), "mEq/L", (0, 0, 25, 60, 66)),
    _c("anion_gap", (), (227073,), (50868,), "mEq/L", (0, 5, 13, 50, 55)),
    _c("bun", (781, 1162, 3737), (225624,), (51006,), "mg/dL", (0, 0, 23, 250, 275)),
    _c("creatinine", (791, 1525), (220615,), (50912,), "mg/dL", (0, 0.1, 1, 60, 66)),
    _c("calcium_total", (786, 1522), (225625,), (50893,), "mg/dL", (0, 2, 8.5, 20, 25)),
    _c("calcium_ionized", (816,), (225667,), (50808,), "mmol/L", (0, 0.3, 1.15, 3, 5)),
    _c("magnesium", (821, 1532), (220635,), (50960,), "mg/dL", (0, 0, 2, 20, 22)),
    _c("phosphate", (827, 1534), (225677,), (50970,), "mg/dL", (0, 0.5, 3.4, 20, 22)),
    _c("albumin", (772, 1521), (227456,), (50862,), "g/dL", (0, 0.6, 3.1, 6, 60)),
    _c("alt", (769,), (220644,), (50861,), "IU/L", (0, 2, 34, 10000, 11000)),
    _c("ast", (770,), (220587,), (50878,), "IU/L", (0, 6, 40, 20000, 22000)),
    _c("alkaline_phosphatase", (773,), (225612,), (50863,), "IU/L", (0, 20, 106, 3625, 4000)),
    _c("bilirubin_total", (848, 1538), (225690,), (50885,), "mg/dL", (0, 0.1, 0.9, 60, 66)),
    _c("lactate", (818, 1531), (225668,), (50813,), "mmol/L", (0, 0.4, 1.8, 30, 33)),
    _c("hemoglobin", (814,), (220228,), (51222, 50811), "g/dL", (0, 0, 10.2, 25, 30)),
    _c("hematocrit", (813,), (220545,), (51221, 50810), "%", (0, 0, 30.2, 75, 100)),
    _c("platelets", (828,), (227457,), (51265,), "K/uL", (0, 0, 208, 2000, 2200)),
    _c("wbc", (861, 1127, 1542), (220546,), (51301, 51300), "K/uL", (0, 0, 9.9, 1000, 1100)),
    _c("rbc", (833,), (), (51279,), "m/uL", (0, 0.5, 3.5, 8, 10)),
    _c("mch", (), (), (51248,), "pg", (0, 10, 30, 50, 60)),
    _c("mchc", (), (), (51249,), "%", (0, 20, 33, 45, 50)),
    _c("mcv", (), (), (51250,), "fL", (0, 50, 90, 150, 160)),
    _c("pt", (824, 1286), (227465,), (51274,), "sec", (0, 9.9, 14.5, 97.1, 150)),
    _c("ptt", (825, 1533), (227466,), (51275,), "sec", (0, 18.8, 34.4, 150, 150)),
    _c("inr", (815, 1530), (227467,), (51237,), "ratio", (0, 0.5, 1.3, 20, 50)),
    _c("fibrinogen", (806, 1528), (227468,), (51214,), "mg/dL", (0, 30, 300, 1500, 2000)),
    _c("neutrophils", (), (), (51256,), "%", (0, 0, 80, 100, 100)),
    _c("lymphocytes", (), (), (51244,), "%", (0, 0, 10, 100, 100)),
    _c("monocytes", (), (), (51254,), "%", (0, 0, 5, 100, 100)),
    _c("ph", (780, 1126, 4753), (223830,), (50820,), "pH", (6.3, 6.3, 7.4, 8.4, 10)),
    _c("pao2", (779,), (220224,), (50821,), "mmHg", (0, 32, 112, 700, 770)),
    _c("paco2", (778,), (220235,), (50818,), "mmHg", (0, 0, 40, 200, 220)),
    _c("total_co2", (777,), (225698,), (50804,), "mEq/L", (0, 5, 25, 60, 80)),
    _c("base_excess", (776,), (224828,), (50802,), "mEq/L", (-40, -30, 0, 30, 40), negative=True),
)
N_COVARIATES = len(COVARIATES)
NAMES = tuple(c.name for c in COVARIATES)

TEMPERATURE_F = frozenset({678, 679, 223761})
WEIGHT_LB = frozenset({3581, 226531})
WEIGHT_OZ = frozenset({3582})
GCS_MV_COMPONENTS = (220739, 223900, 223901)
"""MetaVision charts only the GCS components; their sum at one CHARTTIME is the total."""


def chart_item_map() -> dict[int, int]:
    """CHARTEVENTS item id -> covariate index."""
    return {i: k for k, c in enumerate(COVARIATES) for i in (*c.carevue, *c.metavision)}


def lab_item_map() -> dict[int, int]:
    """LABEVENTS item id -> covariate index."""
    return {i: k for k, c in enumerate(COVARIATES) for i in c.lab}


def ranges() -> np.ndarray:
    """float64 [52, 4]: outlier low, valid low, valid high, outlier high per covariate."""
    return np.array([[c.outlier_low, c.valid_low, c.valid_high, c.outlier_high] for c in COVARIATES])


assert N_COVARIATES == 52, N_COVARIATES
assert len(chart_item_map()) == sum(len(c.carevue) + len(c.metavision) for c in COVARIATES), "duplicate chart id"
