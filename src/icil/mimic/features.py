"""The 52 covariates per stay-hour: unit conversion, ranges, hourly means, imputation,
standardisation and the 4-hour observation windows.

Arrays: ``x`` float64 [n_stays, hours, 52] (NaN = no measurement in that hour); ``lengths``
int64 [n_stays] (hours of each trajectory; hours past a stay's length are padding and ignored).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from icil.mimic import covariates as cov

FIO2 = cov.NAMES.index("fio2")
SPO2 = cov.NAMES.index("spo2")
TEMPERATURE = cov.NAMES.index("temperature")
WEIGHT = cov.NAMES.index("weight")
GCS_TOTAL = cov.NAMES.index("gcs_total")
LB_TO_KG = 0.45359237


def convert_units(itemid: np.ndarray, k: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Values in each covariate's unit (MIMIC-Extract's conversions, selected by item id):
    °F -> °C (°F items, or any temperature > 79), lb and oz -> kg, FiO2 % -> fraction (> 1),
    SpO2 fraction -> % (<= 1). All arrays [n]."""
    v = value.astype(np.float64).copy()
    temp_f = (k == TEMPERATURE) & (np.isin(itemid, list(cov.TEMPERATURE_F)) | (v > 79))
    v[temp_f] = (v[temp_f] - 32.0) * 5.0 / 9.0
    lb = (k == WEIGHT) & np.isin(itemid, list(cov.WEIGHT_LB))
    v[lb] *= LB_TO_KG
    oz = (k == WEIGHT) & np.isin(itemid, list(cov.WEIGHT_OZ))
    v[oz] = v[oz] / 16.0 * LB_TO_KG
    pct = (k == FIO2) & (v > 1)
    v[pct] /= 100.0
    frac = (k == SPO2) & (v <= 1)
    v[frac] *= 100.0
    return v


def apply_ranges(k: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Outside [outlier low, outlier high] -> NaN; between an outlier and a valid bound -> that valid bound."""
    r = cov.ranges()[k]
    v = np.where((value < r[:, 0]) | (value > r[:, 3]), np.nan, value)
    return np.clip(v, r[:, 1], r[:, 2])


def mv_gcs_totals(stay: np.ndarray, time: np.ndarray, itemid: np.ndarray, value: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MetaVision GCS total: the sum of eye, verbal and motor charted at one CHARTTIME.
    Returns (stay, time, total) of the times where all three are present."""
    comp = np.isin(itemid, cov.GCS_MV_COMPONENTS)
    df = pd.DataFrame({"s": stay[comp], "t": time[comp], "i": itemid[comp], "v": value[comp]})
    wide = df.pivot_table(index=["s", "t"], columns="i", values="v", aggfunc="mean")
    wide = wide.reindex(columns=list(cov.GCS_MV_COMPONENTS)).dropna()
    return (wide.index.get_level_values(0).to_numpy(), wide.index.get_level_values(1).to_numpy(),
            wide.sum(axis=1).to_numpy())


def hourly_means(row: np.ndarray, hour: np.ndarray, k: np.ndarray, value: np.ndarray, n_stays: int,
                 hours: int) -> np.ndarray:
    """Mean of every covariate within each stay-hour: float64 [n_stays, hours, 52], NaN if none.

    row, hour, k, value [n]: stay row, hour since INTIME, covariate index, converted value
    (NaN values and hours outside [0, hours) are ignored)."""
    ok = np.isfinite(value) & (hour >= 0) & (hour < hours)
    flat = (row[ok] * hours + hour[ok]) * cov.N_COVARIATES + k[ok]
    size = n_stays * hours * cov.N_COVARIATES
    sums = np.bincount(flat, weights=value[ok], minlength=size)
    counts = np.bincount(flat, minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = sums / counts
    return out.reshape(n_stays, hours, cov.N_COVARIATES)


def valid_mask(lengths: np.ndarray, hours: int) -> np.ndarray:
    """bool [n_stays, hours]: the hours inside each trajectory."""
    return np.arange(hours)[None, :] < lengths[:, None]


def impute_within_stay(x: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Forward fill along hours, then the stay's own mean; NaN remains where a stay never measured."""
    x = np.where(valid_mask(lengths, x.shape[1])[..., None], x, np.nan)
    n = np.isfinite(x).sum(1, keepdims=True)
    stay_mean = np.where(n > 0, np.nansum(x, 1, keepdims=True) / np.maximum(n, 1), np.nan)
    filled = pd.DataFrame(x.transpose(1, 0, 2).reshape(x.shape[1], -1)).ffill().to_numpy()
    filled = filled.reshape(x.shape[1], x.shape[0], x.shape[2]).transpose(1, 0, 2)
    return np.where(np.isnan(filled), stay_mean, filled)


def training_means(x: np.ndarray, lengths: np.ndarray, train: np.ndarray) -> np.ndarray:
    """float64 [52]: mean of the measured hourly values of the training stays (``train`` bool
    [n_stays]); a covariate no training stay measured falls back to its normal value."""
    mask = valid_mask(lengths, x.shape[1]) & train[:, None]
    vals = x[mask]
    n = np.isfinite(vals).sum(0)
    return np.where(n > 0, np.nansum(vals, 0) / np.maximum(n, 1), [c.normal for c in cov.COVARIATES])


def impute_and_standardise(x: np.ndarray, lengths: np.ndarray, train: np.ndarray
                           ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Forward fill, stay mean, training mean; then z-scores with the training stays' statistics.

    Returns (z float32 [n_stays, hours, 52], 0 on padding hours; stats with mean, std, fill [52])."""
    fill = training_means(x, lengths, train)
    full = impute_within_stay(x, lengths)
    full = np.where(np.isnan(full), fill, full)
    mask = valid_mask(lengths, x.shape[1])
    train_vals = full[mask & train[:, None]]
    mean, std = train_vals.mean(0), train_vals.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    z = np.where(mask[..., None], (full - mean) / std, 0.0)
    return z.astype(np.float32), {"mean": mean, "std": std, "fill": fill}


def windows(z: np.ndarray, lengths: np.ndarray, window: int, padding: str) -> tuple[np.ndarray, np.ndarray]:
    """Observation at hour t = concat(z[t-window+1], ..., z[t]) (oldest first).

    z [n, hours, F] -> (obs [n, hours', window*F], lengths' [n]). ``padding``: ``repeat_first``
    uses hour 0 for hours before 0, ``zeros`` uses 0 (the training mean), ``drop`` starts at
    hour window-1 (hours' = hours - window + 1, lengths' = lengths - window + 1, may be <= 0)."""
    n, hours, f = z.shape
    t = np.arange(hours)[:, None] - np.arange(window - 1, -1, -1)[None, :]  # [hours, window]
    stacked = z[:, np.clip(t, 0, None), :]  # [n, hours, window, F]
    if padding == "zeros":
        stacked = np.where((t < 0)[None, :, :, None], 0.0, stacked)
    obs = stacked.reshape(n, hours, window * f).astype(np.float32)
    if padding == "drop":
        return obs[:, window - 1:], lengths - (window - 1)
    return obs, lengths.copy()
