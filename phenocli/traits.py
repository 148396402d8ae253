"""One trait table in long format, with units: a run's plots as (plot_id, trait, value, unit) rows,
and a batch's runs in one table with the run each row came from.

The long form is what a breeding database or a pivot table takes without knowing our columns, and
a batch over a drive of rows (or a folder of bags) appends its runs' tables into one without any
two runs having to agree on which traits they measured.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

TRAIT_COLUMNS = ["plot_id", "trait", "value", "unit"]
BATCH_TRAIT_COLUMNS = ["run", *TRAIT_COLUMNS]   # run: the run's folder in the batch's OUT

# plots.csv column -> unit; in this order. Plot geometry (start_m, covered_from_m, ...) stays in
# plots.csv: it says where the plot is, not what grows there.
PLOT_TRAITS = {
    "stalks": "stalks",             # unique stalks on the covered stretch, views merged
    "stalks_per_m": "stalks/m",
    "length_m": "m",                # covered row length the two above are over
    "plot_length_m": "m",           # the plot's own length (end_m - start_m): stalks is the whole
                                    #   plot's count only where the two agree
    "n_measured": "stalks",         # stalks with a width
    "width_mm_mean": "mm",          # over stalks, one value each (the median of its measured views)
    "width_mm_median": "mm",
    "width_mm_std": "mm",
}


def plot_traits(plots: pd.DataFrame) -> pd.DataFrame:
    """The plots table (count stage's PLOT_COLUMNS) in long form: one row per plot and trait, in
    plot order then PLOT_TRAITS order, value as float and the trait's unit. Plot ids are text.

    A value is NaN where the plot has none: no width measured (and no spread from one width), and
    no count on a plot the frames never covered (length_m 0): plots.csv shows that by an empty
    covered_from_m, which the long form leaves out, and a database would read a 0 as none grew."""
    rows = []
    for pl in plots.to_dict("records"):
        length = pl.get("length_m", math.nan)
        covered = length is not None and not pd.isna(length) and length > 0
        pl["plot_length_m"] = float(pl["end_m"]) - float(pl["start_m"])
        for trait, unit in PLOT_TRAITS.items():
            v = pl.get(trait, math.nan) if covered or trait in ("length_m", "plot_length_m") else math.nan
            rows.append({"plot_id": str(pl["plot_id"]), "trait": trait,
                         "value": float(v) if v is not None and not pd.isna(v) else math.nan, "unit": unit})
    return pd.DataFrame(rows, columns=TRAIT_COLUMNS).astype({"value": float})


def read_traits(path: Path) -> pd.DataFrame:
    """A run's traits.csv, plot ids and units as text (a plot named '007' stays '007')."""
    t = pd.read_csv(path, dtype={"plot_id": str, "trait": str, "unit": str}, keep_default_na=False, na_values=[""])
    missing = [c for c in TRAIT_COLUMNS if c not in t.columns]
    if missing:
        raise ValueError(f"no column(s) {', '.join(missing)}")
    return t[TRAIT_COLUMNS].astype({"value": float})


def combine_traits(runs: list[tuple[str, pd.DataFrame]]) -> pd.DataFrame:
    """The runs' trait tables (run name, table) in one, a ``run`` column first, in the given order."""
    tables = [t.assign(run=name)[BATCH_TRAIT_COLUMNS] for name, t in runs if len(t)]
    if not tables:
        return pd.DataFrame(columns=BATCH_TRAIT_COLUMNS)
    return pd.concat(tables, ignore_index=True)
