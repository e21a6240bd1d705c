"""The action: invasive mechanical ventilation, as mimic-code's ``ventilation_classification`` and
``ventilation_durations`` concepts define it (``shared/research/mimic.md`` §2), then hourly flags.

1. Classify each (ICUSTAY_ID, CHARTTIME) of the ventilation items: MechVent, OxygenTherapy,
   Extubated, SelfExtubated (max over the rows of the group); extubations charted in
   PROCEDUREEVENTS_MV are added as their own rows (SQL ``UNION DISTINCT``).
2. Durations: a setting starts an episode, a setting within 8 hours of the previous one continues
   it, an extubation (the row after it) or an oxygen-therapy row without a setting starts a new
   one; episodes whose start equals their end, or without any setting, are dropped.
3. Hourly flags (MIMIC-Extract): episodes lying wholly inside [INTIME, OUTTIME] set
   ``vent[h] = 1`` for h from floor(start - INTIME) to floor(end - INTIME), in hours.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

MODE_CAREVUE = 720
VENT_TYPE_MV = 223848
MODE_MV = 223849
O2_DEVICE_CAREVUE = 467
O2_DEVICE_MV = 226732
SIGNIFICANT_EVENTS = 640
SETTINGS = frozenset({
    445, 448, 449, 450, 1340, 1486, 1600, 224687,                   # minute volume
    639, 654, 681, 682, 683, 684, 224685, 224684, 224686,            # tidal volume
    218, 436, 535, 444, 224697, 224695, 224696, 224746, 224747,      # respiratory pressures
    221, 1, 1211, 1655, 2000, 226873, 224738, 224419, 224750, 227187,  # inspiratory pressure/time/ratio
    543,                                                             # plateau pressure
    5865, 5866, 224707, 224709, 224705, 224706,                      # APRV pressure
    60, 437, 505, 506, 686, 220339, 224700,                          # PEEP
    3459,                                                            # high pressure relief
    501, 502, 503, 224702,                                           # PCV
    223, 667, 668, 669, 670, 671, 672,                               # TCPCV
    224701,                                                          # PSV level
})
"""Numeric ventilator-setting items: any non-null VALUE is a MechVent row."""
UNUSED_O2 = frozenset({468, 469, 470, 471, 227287, 223834})
"""In the concept's WHERE list but used by no CASE branch: they only make all-zero rows."""
ITEMS = frozenset({MODE_CAREVUE, VENT_TYPE_MV, MODE_MV, O2_DEVICE_CAREVUE, O2_DEVICE_MV, SIGNIFICANT_EVENTS}
                  | SETTINGS | UNUSED_O2)
"""Every CHARTEVENTS item the classification reads."""
O2_MV = frozenset({"Nasal cannula", "Face tent", "Aerosol-cool", "Trach mask ", "High flow neb", "Non-rebreather",
                   "Venti mask ", "Medium conc mask ", "T-piece", "High flow nasal cannula", "Ultrasonic neb",
                   "Vapomist"})
"""MetaVision oxygen devices, exactly as in the SQL (note the trailing spaces)."""
O2_CAREVUE = frozenset({"Cannula", "Nasal Cannula", "Face Tent", "Aerosol-Cool", "Trach Mask", "Hi Flow Neb",
                        "Non-Rebreather", "Venti Mask", "Medium Conc Mask", "Vapotherm", "T-Piece", "Hood", "Hut",
                        "TranstrachealCat", "Heated Neb", "Ultrasonic Neb"})
EXTUBATION_PROCEDURES = {227194: 0, 225468: 1, 225477: 0}
"""PROCEDUREEVENTS_MV extubation items -> SelfExtubated."""
NEW_EPISODE_GAP = pd.Timedelta(hours=8)
FLAGS = ["MechVent", "OxygenTherapy", "Extubated", "SelfExtubated"]


def classify(chart: pd.DataFrame, procedures: pd.DataFrame) -> pd.DataFrame:
    """Step 1. chart: ICUSTAY_ID, CHARTTIME, ITEMID, VALUE, ERROR rows; procedures: ICUSTAY_ID,
    STARTTIME, ITEMID. Returns one row per classified (ICUSTAY_ID, CHARTTIME) plus one per
    extubation procedure, with int flag columns :data:`FLAGS`."""
    c = chart[chart.ITEMID.isin(ITEMS) & chart.VALUE.notna() & (chart.ERROR.fillna(0) != 1)
              & chart.ICUSTAY_ID.notna()]
    item, value = c.ITEMID.to_numpy(), c.VALUE.astype(str).to_numpy()
    mech = (((item == MODE_CAREVUE) & (value != "Other/Remarks"))
            | ((item == VENT_TYPE_MV) & (value != "Other"))
            | (item == MODE_MV)
            | ((item == O2_DEVICE_CAREVUE) & (value == "Ventilator"))
            | np.isin(item, list(SETTINGS)))
    oxygen = (((item == O2_DEVICE_MV) & np.isin(value, list(O2_MV)))
              | ((item == O2_DEVICE_CAREVUE) & np.isin(value, list(O2_CAREVUE))))
    extubated = (item == SIGNIFICANT_EVENTS) & np.isin(value, ["Extubated", "Self Extubation"])
    self_ext = (item == SIGNIFICANT_EVENTS) & (value == "Self Extubation")
    rows = pd.DataFrame({"ICUSTAY_ID": c.ICUSTAY_ID.astype(np.int64).to_numpy(), "CHARTTIME": c.CHARTTIME.to_numpy(),
                         "MechVent": mech.astype(int), "OxygenTherapy": oxygen.astype(int),
                         "Extubated": extubated.astype(int), "SelfExtubated": self_ext.astype(int)})
    grouped = rows.groupby(["ICUSTAY_ID", "CHARTTIME"], as_index=False)[FLAGS].max()
    p = procedures[procedures.ITEMID.isin(list(EXTUBATION_PROCEDURES)) & procedures.ICUSTAY_ID.notna()]
    ext = pd.DataFrame({"ICUSTAY_ID": p.ICUSTAY_ID.astype(np.int64).to_numpy(), "CHARTTIME": p.STARTTIME.to_numpy(),
                        "MechVent": 0, "OxygenTherapy": 0, "Extubated": 1,
                        "SelfExtubated": p.ITEMID.map(EXTUBATION_PROCEDURES).astype(int).to_numpy()})
    return pd.concat([grouped, ext], ignore_index=True).drop_duplicates(ignore_index=True)


def episodes(classified: pd.DataFrame) -> pd.DataFrame:
    """Step 2. classified rows (:func:`classify`) -> episodes: ICUSTAY_ID, STARTTIME, ENDTIME."""
    cls = classified.sort_values(["ICUSTAY_ID", "CHARTTIME", "Extubated"], kind="stable").reset_index(drop=True)
    mv = cls.MechVent == 1
    relevant = mv | (cls.Extubated == 1)
    lag_mv = cls[mv].groupby("ICUSTAY_ID")["CHARTTIME"].shift().reindex(cls.index)
    ext_lag = cls[relevant].groupby("ICUSTAY_ID")["Extubated"].shift().reindex(cls.index)
    newvent = (ext_lag == 1) | (~mv & (cls.OxygenTherapy == 1)) | (cls.CHARTTIME > lag_mv + NEW_EPISODE_GAP)
    running = newvent.astype(int).groupby(cls.ICUSTAY_ID).cumsum()
    running = running.groupby([cls.ICUSTAY_ID, cls.CHARTTIME]).transform("max")  # SQL peers share the sum
    cls["ventnum"] = running.where(relevant)
    ep = (cls.dropna(subset=["ventnum"]).groupby(["ICUSTAY_ID", "ventnum"])
          .agg(STARTTIME=("CHARTTIME", "min"), ENDTIME=("CHARTTIME", "max"), any_mv=("MechVent", "max"))
          .reset_index())
    ep = ep[(ep.STARTTIME != ep.ENDTIME) & (ep.any_mv == 1)]
    return ep[["ICUSTAY_ID", "STARTTIME", "ENDTIME"]].reset_index(drop=True)


def _floor_hours(delta: pd.Series) -> np.ndarray:
    """MIMIC-Extract's ``to_hours``: days * 24 + seconds // 3600 (a floor, also for negatives)."""
    return np.floor(delta.dt.total_seconds().to_numpy() / 3600.0).astype(np.int64)


def hourly_flags(eps: pd.DataFrame, stays: pd.DataFrame, hours: int) -> np.ndarray:
    """Step 3. stays: ICUSTAY_ID, INTIME, OUTTIME (row i = stay i) -> int64 [n_stays, hours] flags."""
    flags = np.zeros((len(stays), hours), np.int64)
    index = pd.Series(np.arange(len(stays)), index=stays.ICUSTAY_ID.to_numpy())
    ep = eps[eps.ICUSTAY_ID.isin(index.index)]
    row = index.loc[ep.ICUSTAY_ID.to_numpy()].to_numpy()
    intime = stays.INTIME.to_numpy()[row]
    outtime = stays.OUTTIME.to_numpy()[row]
    inside = (ep.STARTTIME.to_numpy() >= intime) & (ep.ENDTIME.to_numpy() <= outtime)
    start = _floor_hours(pd.Series(ep.STARTTIME.to_numpy() - intime))
    end = _floor_hours(pd.Series(ep.ENDTIME.to_numpy() - intime))
    h = np.arange(hours)
    for r, s, e in zip(row[inside], start[inside], end[inside]):
        flags[r, (h >= s) & (h <= e)] = 1
    return flags
