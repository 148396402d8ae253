"""Report files (written atomically, see ``atomic``) and their provenance."""

from __future__ import annotations

import hashlib
import json
import math
import platform
import sys
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd

from . import __version__
from .atomic import atomic_write_bytes, refuse_unowned

# what a pipeline run writes, replaces or removes in OUT: only in a folder that is a run's
RUN_STATE = ".phenocli/state.json"
OWNED_FILES = ("stalks.csv", "frames.csv", "plots.csv", "row_stalks.csv", "traits.csv", "run.json", "detections.json", "failures.csv")
OWNED_FOLDERS = ("stalks", "disparity", "detections", "overlays")


def check_out_is_a_runs(out: Path) -> None:
    """PhenoError unless what a run writes, replaces or removes in ``out`` (its reports and
    per-frame folders) is absent or was written by phenocli, whose state file (RUN_STATE) marks the
    folder as a run's: another frame folder's frames.csv, or a truth folder's stalks.csv, are never
    overwritten; nor is a batch's OUT, which holds runs rather than being one."""
    from .batch import refuse_batch_out
    refuse_batch_out(out)
    refuse_unowned(out, RUN_STATE, OWNED_FILES, OWNED_FOLDERS,
                   "not written by a phenocli run into this folder (no .phenocli/state.json), and the run would "
                   "replace or remove it: give another --out",
                   "holds files not written by a phenocli run into this folder (no .phenocli/state.json), which "
                   "the run would replace or remove: give another --out")


def atomic_write_csv(table: pd.DataFrame, path: Path) -> None:
    """``table`` as CSV, written atomically. Numbers keep 6 significant digits, whole numbers all of
    theirs (a count of 1234567 held as a float, as in metrics.csv's value column, is not 1.23457e+06),
    and positions and lengths in metres (columns ending in ``_m``) at least 0.01 mm whatever their
    size: six digits of a place 1.2 km along a row would be a centimetre, a third of the merge tolerance."""
    out = table.copy()
    for col in out.columns:
        if not pd.api.types.is_float_dtype(out[col]):
            continue
        if str(col).endswith("_m"):
            out[col] = out[col].map(_metres)
        elif (out[col].abs() >= 1e6).any():
            out[col] = out[col].map(_number)
    atomic_write_bytes(path, out.to_csv(index=False, float_format="%.6g").encode())


def _number(v: float) -> str:
    if pd.isna(v):
        return ""
    return str(int(v)) if math.isfinite(v) and v == int(v) and abs(v) < 1e15 else f"{v:.6g}"


def _metres(v: float) -> str:
    if pd.isna(v):
        return ""
    digits = max(6, int(math.floor(math.log10(abs(v)))) + 6) if v else 6   # 5 decimals at least
    return f"{v:.{digits}g}"


def read_stalks_csv(path: Path) -> pd.DataFrame:
    """A stalks table (one frame's OUT/stalks/NAME.csv or a run's OUT/stalks.csv), typed by :func:`typed_stalks`."""
    return typed_stalks(pd.read_csv(path, dtype={"frame": str, "status": str}, keep_default_na=False, na_values=[""]))


def typed_stalks(table: pd.DataFrame) -> pd.DataFrame:
    """``table`` with the stalks columns in order: frame and status as text, every other column float
    (NaN where empty), so an empty table or one read from CSV compares and counts like a fresh one."""
    from .stages.width import COLUMNS
    table = table[COLUMNS].copy()
    numeric = [c for c in COLUMNS if c not in ("frame", "status")]
    table[numeric] = table[numeric].apply(pd.to_numeric, errors="coerce").astype(float)
    return table


def atomic_write_json(obj, path: Path) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n").encode())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_listing(paths: list[Path], root: Path) -> str:
    """Hash of the input listing: relative path, size and mtime of each file (cheap on big drives)."""
    h = hashlib.sha256()
    for p in sorted(paths):
        st = p.stat()
        rel = p.relative_to(root) if p.is_relative_to(root) else p
        h.update(f"{rel}\t{st.st_size}\t{int(st.st_mtime)}\n".encode())
    return h.hexdigest()


def provenance(config: dict, calibration: dict | None, inputs: dict, weights: dict | None = None) -> dict:
    """The run.json body: who made these outputs, from what, with which settings."""
    return {
        "phenocli_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": sys.argv,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "config": config,
        "calibration": calibration,
        "inputs": inputs,
        "weights": weights or {},
    }
