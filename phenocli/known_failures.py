"""Failures seen before: when each row of a failures.csv was first seen, and which rows are new.

A frame that stays broken on the drive (a truncated JPEG, a row folder without its calibration)
fails again on every nightly rerun. Each failures.csv row therefore carries ``first_seen_utc``,
taken from the identical row of the failures.csv it replaces (or the run's start when there is
none), so a reader tells tonight's problems from old ones; and with ``--accept-known`` a run exits
0 when every row is one seen before, so cron reports each problem once rather than every night.
The rows stay in failures.csv either way: nothing is hidden, only the exit code changes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd

FIRST_SEEN = "first_seen_utc"


def utc_now() -> str:
    """The current time as failures.csv's ``first_seen_utc`` gives it: ISO 8601, UTC, to the second."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def read_previous(path: Path) -> pd.DataFrame | None:
    """The failures.csv at ``path`` as text (every column a string, empty for missing), or None when
    there is none or it cannot be read: then every failure of this run is new."""
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, ValueError):
        return None


def _key(row, columns: list[str]) -> tuple[str, ...]:
    return tuple("" if pd.isna(row[c]) else str(row[c]) for c in columns)


def mark_first_seen(rows: pd.DataFrame, previous: pd.DataFrame | None, now: str,
                    same: Callable[[tuple[str, ...]], tuple] = lambda k: k) -> tuple[pd.DataFrame, pd.Series]:
    """``rows`` (a failures.csv's rows, without ``first_seen_utc``) with that column appended, and a
    boolean Series, aligned with them, true for each row that is new.

    A row is seen before when ``previous`` holds a row with the same text in every column of
    ``rows`` (or, with ``same``, the same ``same(texts)``: a row whose count changes stays one
    problem); its time is carried over (``now`` where the earlier file had none, as before this
    column existed). A file with other columns (another version's) matches nothing."""
    columns = [c for c in rows.columns if c != FIRST_SEEN]
    seen: dict[tuple[str, ...], str] = {}
    if previous is not None and all(c in previous.columns for c in columns):
        for _, r in previous.iterrows():
            when = str(r[FIRST_SEEN]) if FIRST_SEEN in previous.columns and r[FIRST_SEEN] else now
            k = same(_key(r, columns))
            seen[k] = min(seen.get(k, when), when)
    keys = [same(_key(r, columns)) for _, r in rows.iterrows()]
    out = rows[columns].copy()
    out[FIRST_SEEN] = [seen.get(k, now) for k in keys]
    return out, pd.Series([k not in seen for k in keys], index=rows.index, dtype=bool)


def listed(table: pd.DataFrame | None, problem: str, exact: bool = True, **columns: str) -> bool:
    """Whether ``table`` (a failures.csv as :func:`read_previous` reads it) has a row with these
    ``columns`` whose problem is ``problem`` (``exact``) or begins with it: how a dry run with
    --accept-known tells a problem it foresees from one seen before, where only the start of the
    run's text can be foreseen (a bag's damage, a frame without disparity)."""
    if table is None or "problem" not in table.columns or any(c not in table.columns for c in columns):
        return False
    hit = pd.Series(True, index=table.index)
    for c, v in columns.items():
        hit &= table[c] == v
    hit &= (table["problem"] == problem) if exact else table["problem"].str.startswith(problem)
    return bool(hit.any())


def accepted_line(n: int, path: Path) -> str:
    """The stderr line of a run that exits 0 under --accept-known although ``n`` failures are listed."""
    return (f"phenocli: {n} failure(s) seen by an earlier run and none new, accepted (--accept-known): "
            f"see {path} (first_seen_utc)")
