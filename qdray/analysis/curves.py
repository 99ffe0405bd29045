"""Learning curves: metric histories of several seeds on one grid, their mean and std."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pandas as pd

from qdray.analysis.runs import STD_DDOF, _history, latest_per_seed


def _on_grid(steps: np.ndarray, values: np.ndarray, grid: np.ndarray, how: str) -> np.ndarray:
    if how == "linear":
        return np.interp(grid, steps, values)
    if how == "previous":
        idx = np.searchsorted(steps, grid, side="right") - 1
        return values[np.clip(idx, 0, len(values) - 1)]
    raise ValueError(f"interpolation {how!r}: 'previous' or 'linear'")


def mean_curve(
    histories: Sequence[tuple[np.ndarray, np.ndarray]],
    span: str = "common",
    interpolation: str = "previous",
) -> pd.DataFrame:
    """Mean and std over seeds of curves recorded at different steps.

    The grid is the union of the seeds' recorded steps, from the latest first step to the
    earliest last step (``span="common"``, no seed extrapolated) or to the latest last step
    (``span="all"``: a seed that ended earlier keeps its last value). A seed's value at a grid
    step is its last recorded value at or before it (``interpolation="previous"``: exact at the
    recorded steps, nothing invented between them) or the linear interpolation (``"linear"``).

    Returns columns ``step``, ``mean``, ``std``, ``seeds`` (empty when no history has points).
    """
    hs = [(s, v) for s, v in histories if len(s)]
    if not hs:
        return pd.DataFrame({"step": [], "mean": [], "std": [], "seeds": []})
    lo = max(s[0] for s, _ in hs)
    hi = min(s[-1] for s, _ in hs) if span == "common" else max(s[-1] for s, _ in hs)
    if span not in ("common", "all"):
        raise ValueError(f"span {span!r}: 'common' or 'all'")
    grid = np.unique(np.concatenate([s for s, _ in hs]))
    grid = grid[(grid >= lo) & (grid <= hi)]
    values = np.stack([_on_grid(s, v, grid, interpolation) for s, v in hs])
    return pd.DataFrame(
        {
            "step": grid,
            "mean": values.mean(axis=0),
            "std": values.std(axis=0, ddof=STD_DDOF),
            "seeds": len(hs),
        }
    )


def learning_curves(
    runs: pd.DataFrame,
    metric: str,
    span: str = "common",
    interpolation: str = "previous",
) -> pd.DataFrame:
    """Mean ± std over seeds of ``metric`` against env steps, per (env, variant), each on the
    common grid of its seeds (see :func:`mean_curve`).

    Returns columns ``env``, ``variant``, ``setting`` (a sweep member's setting, see
    :func:`member_setting`), ``step``, ``mean``, ``std``, ``seeds``; a group whose runs never
    logged ``metric`` has no rows.
    """
    runs, _ = latest_per_seed(runs)
    parts = []
    for (env, variant, setting), group in runs.groupby(["env", "variant", "setting"], sort=False):
        histories = [
            _history(r.tracking_uri, r.run_id, metric, getattr(r, "curves_file", None))
            for r in group.itertuples()
        ]
        curve = mean_curve(histories, span=span, interpolation=interpolation)
        if len(curve):
            parts.append(curve.assign(env=env, variant=variant, setting=setting))
    columns = ["env", "variant", "setting", "step", "mean", "std", "seeds"]
    if not parts:
        return pd.DataFrame(columns=columns)
    return pd.concat(parts, ignore_index=True)[columns]


def first_step_at(curve: pd.DataFrame, threshold: float, column: str = "mean") -> float:
    """The first step at which ``curve[column]`` is at least ``threshold``; ``inf`` when it never
    is, NaN when the curve is empty."""
    if curve.empty:
        return math.nan
    hit = curve.loc[curve[column] >= threshold, "step"]
    return float(hit.iloc[0]) if len(hit) else math.inf
