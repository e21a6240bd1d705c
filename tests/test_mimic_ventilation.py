"""The ventilation label on hand-made event tables, one test per rule of mimic.md §2, with the
answers worked out by hand."""

from __future__ import annotations

import numpy as np
import pandas as pd

from icil.mimic import ventilation as v

T0 = pd.Timestamp("2150-01-01 00:00:00")
STAY = 7


def at(hours: float) -> pd.Timestamp:
    return T0 + pd.Timedelta(hours=hours)


def chart(*rows: tuple[float, int, str] | tuple[float, int, str, float]) -> pd.DataFrame:
    """CHARTEVENTS rows (hour, ITEMID, VALUE[, ERROR]) of one stay."""
    return pd.DataFrame({"ICUSTAY_ID": STAY, "CHARTTIME": [at(r[0]) for r in rows], "ITEMID": [r[1] for r in rows],
                         "VALUE": [r[2] for r in rows], "ERROR": [r[3] if len(r) > 3 else np.nan for r in rows]})


def no_procedures() -> pd.DataFrame:
    return pd.DataFrame({"ICUSTAY_ID": pd.Series(dtype=float), "STARTTIME": pd.Series(dtype="datetime64[ns]"),
                         "ITEMID": pd.Series(dtype=float)})


def spans(events: pd.DataFrame, procedures: pd.DataFrame | None = None) -> list[tuple[float, float]]:
    """Episodes as (start hour, end hour)."""
    ep = v.episodes(v.classify(events, no_procedures() if procedures is None else procedures))
    return [((s - T0) / pd.Timedelta(hours=1), (e - T0) / pd.Timedelta(hours=1)) for s, e in zip(ep.STARTTIME, ep.ENDTIME)]


TIDAL, PEEP = 224685, 60


def test_settings_start_and_continue_an_episode() -> None:
    assert spans(chart((0, TIDAL, "500"), (2, PEEP, "5"), (4, TIDAL, "480"))) == [(0, 4)]


def test_a_gap_over_eight_hours_splits_and_exactly_eight_continues() -> None:
    assert spans(chart((0, TIDAL, "500"), (2, TIDAL, "500"), (11, TIDAL, "500"), (13, TIDAL, "500"))) == [(0, 2), (11, 13)]
    assert spans(chart((0, TIDAL, "500"), (8, TIDAL, "500"))) == [(0, 8)]


def test_charted_extubation_ends_the_episode_at_its_own_time() -> None:
    events = chart((0, TIDAL, "500"), (2, TIDAL, "500"), (3, v.SIGNIFICANT_EVENTS, "Extubated"),
                   (5, v.MODE_CAREVUE, "Assist Control"), (7, PEEP, "5"))
    assert spans(events) == [(0, 3), (5, 7)]


def test_self_extubation_also_ends_it_and_is_flagged() -> None:
    events = chart((0, TIDAL, "500"), (2, v.SIGNIFICANT_EVENTS, "Self Extubation"), (4, TIDAL, "500"), (6, TIDAL, "1"))
    cls = v.classify(events, no_procedures())
    assert cls.SelfExtubated.tolist() == [0, 1, 0, 0]
    assert spans(events) == [(0, 2), (4, 6)]


def test_procedureevents_extubation_ends_the_episode() -> None:
    events = chart((0, TIDAL, "500"), (3, TIDAL, "500"), (6, TIDAL, "500"))
    procedures = pd.DataFrame({"ICUSTAY_ID": [STAY], "STARTTIME": [at(4)], "ITEMID": [225468]})
    cls = v.classify(events, procedures)
    assert cls.SelfExtubated.sum() == 1  # 225468 is the patient-initiated one
    # the extubation closes [0, 4]; the single setting at 6 h has start == end: no episode
    assert spans(events, procedures) == [(0, 4)]


def test_oxygen_therapy_ends_the_episode_and_the_next_setting_starts_a_new_one() -> None:
    events = chart((0, TIDAL, "500"), (2, TIDAL, "500"), (3, v.O2_DEVICE_MV, "Nasal cannula"),
                   (5, TIDAL, "500"), (6, TIDAL, "500"))
    assert spans(events) == [(0, 2), (5, 6)]


def test_oxygen_strings_match_exactly_with_their_trailing_spaces() -> None:
    with_space = chart((0, TIDAL, "500"), (2, TIDAL, "500"), (3, v.O2_DEVICE_MV, "Trach mask "), (5, TIDAL, "500"),
                       (6, TIDAL, "500"))
    without = chart((0, TIDAL, "500"), (2, TIDAL, "500"), (3, v.O2_DEVICE_MV, "Trach mask"), (5, TIDAL, "500"),
                    (6, TIDAL, "500"))
    assert spans(with_space) == [(0, 2), (5, 6)]
    assert spans(without) == [(0, 6)]  # not an oxygen device: the episode continues


def test_an_isolated_setting_row_gives_no_episode() -> None:
    assert spans(chart((3, TIDAL, "450"))) == []


def test_mode_text_that_is_not_ventilation() -> None:
    assert spans(chart((0, v.MODE_CAREVUE, "Other/Remarks"), (2, v.MODE_CAREVUE, "Other/Remarks"))) == []
    assert spans(chart((0, v.VENT_TYPE_MV, "Other"), (2, v.VENT_TYPE_MV, "Other"))) == []
    assert spans(chart((0, v.VENT_TYPE_MV, "Drager"), (2, v.MODE_MV, "anything"))) == [(0, 2)]
    assert spans(chart((0, v.O2_DEVICE_CAREVUE, "Ventilator"), (2, v.O2_DEVICE_CAREVUE, "Ventilator"))) == [(0, 2)]


def test_error_rows_and_empty_values_are_ignored() -> None:
    assert spans(chart((0, TIDAL, "500", 1.0), (2, TIDAL, "500", 1.0))) == []
    assert spans(chart((0, TIDAL, "500", 0.0), (2, TIDAL, "500", 0.0))) == [(0, 2)]
    events = chart((0, TIDAL, "500"), (2, TIDAL, "500"))
    events.loc[1, "VALUE"] = None
    assert spans(events) == []


def test_extubation_and_oxygen_at_the_same_time_end_the_episode_at_the_previous_setting() -> None:
    # the grouped row at 3 h has MechVent 0, OxygenTherapy 1, Extubated 1: newvent = 1, it forms a
    # group of its own without a setting, which is dropped
    events = chart((0, TIDAL, "500"), (2, TIDAL, "500"), (3, v.SIGNIFICANT_EVENTS, "Extubated"),
                   (3, v.O2_DEVICE_CAREVUE, "Nasal Cannula"))
    assert spans(events) == [(0, 2)]


def test_rows_at_one_charttime_are_one_classified_row() -> None:
    cls = v.classify(chart((1, TIDAL, "500"), (1, v.O2_DEVICE_CAREVUE, "Nasal Cannula"), (1, 468, "x")), no_procedures())
    assert len(cls) == 1 and cls.iloc[0][v.FLAGS].tolist() == [1, 1, 0, 0]


def test_hourly_flags_floor_hours_and_drop_episodes_outside_the_stay() -> None:
    stays = pd.DataFrame({"ICUSTAY_ID": [1, 2, 3], "INTIME": [at(0), at(0), at(0)],
                          "OUTTIME": [at(20), at(20), at(5)]})
    eps = pd.DataFrame({"ICUSTAY_ID": [1, 1, 2, 3],
                        "STARTTIME": [at(1.5), at(10.99), at(-0.5), at(1)],
                        "ENDTIME": [at(3.2), at(12.0), at(4), at(6)]})
    flags = v.hourly_flags(eps, stays, 14)
    assert flags[0].tolist() == [0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1, 1, 1, 0]
    assert flags[1].sum() == 0  # starts before INTIME
    assert flags[2].sum() == 0  # ends after OUTTIME
