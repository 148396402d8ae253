"""Find stereo frames in an input folder, and read the optional frames.csv and plots.csv beside them.

Two layouts are accepted, and may be mixed:

* ``left/NAME.ext`` with ``right/NAME.ext``
* ``NAME_left.ext`` with ``NAME_right.ext`` side by side in the input folder

Optional: ``disparity/NAME.npy|.pfm|.tif|.tiff`` (float32 pixels) or ``depth/NAME.png`` (uint16 mm),
``frames.csv`` (``frame`` and ``position_m`` and/or ``latitude``, ``longitude``) and ``plots.csv``
(``plot_id, start_m, end_m``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .errors import PhenoError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
DISPARITY_EXTS = (".npy", ".pfm", ".tif", ".tiff")


@dataclass(frozen=True)
class Frame:
    """One stereo pair (or, for a run that reads no depth, a left image alone: ``right`` None).
    ``disparity`` / ``depth`` are precomputed inputs, when the folder has them."""

    name: str
    left: Path
    right: Path | None
    disparity: Path | None = None
    depth: Path | None = None


@dataclass(frozen=True)
class Skipped:
    path: Path
    reason: str
    name: str = ""  # the frame it would have been


@dataclass
class Discovery:
    """What an input folder holds: frames to process (sorted by name) and what was skipped and why."""

    root: Path
    frames: list[Frame] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    frames_csv: Path | None = None
    plots_csv: Path | None = None
    notes: list[str] = field(default_factory=list)   # files found and not used, which the run warns of

    def by_name(self) -> dict[str, Frame]:
        return {f.name: f for f in self.frames}


def frame_name_of(file_name: str) -> str:
    """The frame a file name refers to: folders, a known image extension and a ``_left`` suffix dropped.

    Only image extensions are stripped, so ``1690000000.25`` (a ROS time stamp) stays whole.
    """
    name = Path(str(file_name)).name
    if Path(name).suffix.lower() in IMAGE_EXTS:
        name = name[: -len(Path(name).suffix)]
    return name[:-5] if name.lower().endswith("_left") else name


def read_table(path: Path) -> pd.DataFrame:
    """A CSV with every column read as text first, so frame names like 0001 keep their zeros.

    Headers and cells may have spaces after the commas; a semicolon-separated file with decimal
    commas (as Excel writes CSV in much of Europe) is read as such; a row with more fields than the
    header is an error naming its line, where pandas would silently shift the columns. Blank lines
    are skipped; ``attrs["lines"]`` holds each row's line number in the file, for messages.
    """
    import csv
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise PhenoError(path, f"cannot read CSV: {exc}") from None
    head = lines[0] if lines else ""
    sep = ";" if ";" in head and "," not in head else ","
    rows = list(csv.reader(lines, delimiter=sep, skipinitialspace=True))
    if not rows:
        raise PhenoError(path, "cannot read CSV: the file is empty")
    header = [h.strip() for h in rows[0]]
    body, at = [], []
    for k, r in enumerate(rows[1:], start=2):
        if not any(c.strip() for c in r):
            continue                                         # a blank line
        if len(r) > len(header) and not any(c.strip() for c in r[len(header):]):
            r = r[:len(header)]                              # trailing commas
        if len(r) != len(header):
            first = r[0].strip() if r else ""
            what = f" ({header[0]} {first})" if first and header and header[0] in ("frame", "plot_id") else ""
            raise PhenoError(path, f"line {k}{what} has {len(r)} fields but the header has {len(header)}")
        cells = [c.strip() for c in r]
        if sep == ";":
            cells = [c.replace(",", ".") for c in cells]     # decimal commas
        body.append(cells)
        at.append(k)
    table = pd.DataFrame(body, columns=header, dtype=str)
    table.attrs["lines"] = at
    return table


def _files_in(folder: Path, exts, skipped: list | None = None, what: str = "image") -> dict[str, Path]:
    """Files directly in ``folder`` with one of ``exts`` (any case), keyed by stem. Two files of one
    stem (a.jpg and a.png) are ambiguous and a link to nothing is missing data: with ``skipped``
    both are recorded there (and left out) rather than dropped without a word."""
    found: dict[str, list[Path]] = {}
    if not folder.is_dir():
        return {}
    for p in sorted(folder.iterdir()):
        if p.name.startswith(".") or p.suffix.lower() not in exts:
            continue
        if p.is_symlink() and not p.exists():
            if skipped is not None:
                skipped.append(Skipped(p, f"broken link to {os.readlink(p)}", p.stem))
            continue
        if p.is_file():
            found.setdefault(p.stem, []).append(p)
    out = {}
    for stem, paths in found.items():
        if len(paths) > 1 and skipped is not None:
            skipped.append(Skipped(paths[0], f"{len(paths)} {what} files named {stem} "
                                             f"({', '.join(q.name for q in paths)}): which one is meant?", stem))
            continue
        out[stem] = paths[0]
    return out


def _images_in(folder: Path, skipped: list | None = None) -> dict[str, Path]:
    """Image files directly in ``folder`` keyed by stem (any case of the extension)."""
    return _files_in(folder, IMAGE_EXTS, skipped)


def _folder(root: Path, name: str) -> Path:
    """``root/name``, or the one folder whose name differs from it only in case (Left/, RIGHT/)."""
    exact = root / name
    if exact.is_dir():
        return exact
    near = [p for p in root.iterdir() if p.is_dir() and p.name.lower() == name] if root.is_dir() else []
    return near[0] if len(near) == 1 else exact


def _unused_files(folder: Path, exts, names: set[str], what: str, notes: list[str]) -> None:
    """Notes for files in ``folder`` that no frame will read: another format, or no frame of their name."""
    if not folder.is_dir():
        return
    files = [p for p in sorted(folder.iterdir()) if p.is_file() and not p.name.startswith(".")]
    other = [p for p in files if p.suffix.lower() not in exts]
    orphans = [p for p in files if p.suffix.lower() in exts and p.stem not in names]
    if other:
        notes.append(f"{folder}: {len(other)} file(s) in a format not read, e.g. {other[0].name} ({what} is read "
                     f"from {', '.join(exts)}): those frames' {what} is not used")
    if orphans:
        notes.append(f"{folder}: {len(orphans)} file(s) match no frame, e.g. {orphans[0].name} (a frame's {what} "
                     f"file is named after the frame: NAME{orphans[0].suffix} for left/NAME.png or NAME_left.png)")


def discover(root: Path, left_only: bool = False) -> Discovery:
    """Return the frames in ``root``; raise PhenoError if ``root`` is not a folder or holds no pair at all.

    ``left_only`` (a run that reads no depth: detect, segment): a left image needs no right twin
    (its frame's ``right`` is None), and a folder with neither ``left/`` nor ``NAME_left`` images
    takes the images directly in it as the frames' left images.
    """
    root = Path(root)
    if not root.exists():
        raise PhenoError(root, "input folder does not exist")
    if not root.is_dir():
        raise PhenoError(root, "input is not a folder of stereo images")
    disc = Discovery(root=root)
    pairs: dict[str, tuple[Path, Path]] = {}

    lefts, rights = _images_in(_folder(root, "left"), disc.skipped), _images_in(_folder(root, "right"), disc.skipped)
    ambiguous = {s.name for s in disc.skipped}
    lefts = {k: v for k, v in lefts.items() if k not in ambiguous}
    rights = {k: v for k, v in rights.items() if k not in ambiguous}
    for name, lp in lefts.items():
        if name in rights:
            pairs[name] = (lp, rights[name])
        elif left_only:
            pairs[name] = (lp, None)
        else:
            disc.skipped.append(Skipped(lp, "no right image right/" + name + ".*", name))
    for name, rp in rights.items():
        if name not in lefts and not left_only:
            disc.skipped.append(Skipped(rp, "no left image left/" + name + ".*", name))

    side = _images_in(root, disc.skipped)
    by_lower = {stem.lower(): p for stem, p in side.items()}
    unsure = {s.name.lower() for s in disc.skipped if s.path.parent == root}   # two files of one stem: skipped above
    for stem, p in side.items():
        low = stem.lower()
        if low.endswith("_left"):
            name = stem[:-5]
            twin = by_lower.get(low[:-5] + "_right")
            if twin is None and low[:-5] + "_right" in unsure:
                continue                  # its right image is ambiguous, and said so
            if name in pairs:
                disc.skipped.append(Skipped(p, f"frame {name} is also in left/" + ("" if left_only else " and right/"),
                                            name))
            elif twin is not None:
                pairs[name] = (p, twin)
            elif left_only:
                pairs[name] = (p, None)
            else:
                disc.skipped.append(Skipped(p, f"no right image {name}_right.*", name))
        elif low.endswith("_right") and (low[:-6] + "_left") not in by_lower and (low[:-6] + "_left") not in unsure \
                and not left_only:
            disc.skipped.append(Skipped(p, f"no left image {stem[:-6]}_left.*", stem[:-6]))

    if left_only and not lefts and not rights:
        # a folder of photos: every image in it is a frame but the twins of a side-by-side pair
        for stem, p in side.items():
            low = stem.lower()
            if low.endswith("_left") or low in unsure or \
                    (low.endswith("_right") and low[:-6] + "_left" in by_lower):
                continue
            if stem in pairs:
                disc.skipped.append(Skipped(p, f"frame {stem} is also {pairs[stem][0].name}", stem))
            else:
                pairs[stem] = (p, None)

    # listed once (a lookup per frame made discovery quadratic: minutes for 10 000 frames)
    disp_dir, depth_dir = _folder(root, "disparity"), _folder(root, "depth")
    disps = _files_in(disp_dir, DISPARITY_EXTS, disc.skipped, "disparity")
    depths = _files_in(depth_dir, (".png",), disc.skipped, "depth")
    _unused_files(disp_dir, DISPARITY_EXTS, set(pairs), "disparity", disc.notes)
    _unused_files(depth_dir, (".png",), set(pairs), "depth", disc.notes)
    unusable = {s.name for s in disc.skipped if s.path.parent in (disp_dir, depth_dir)}
    for name in sorted(pairs):
        if name in unusable:
            continue                      # its disparity or depth file is ambiguous or a broken link
        lp, rp = pairs[name]
        disc.frames.append(Frame(name, lp, rp, disps.get(name), depths.get(name)))

    for csv_name in ("frames.csv", "plots.csv"):
        p = root / csv_name
        if p.is_file():
            setattr(disc, csv_name.replace(".", "_"), p)
    if not disc.frames:
        detail = "; ".join(f"{s.path.name}: {s.reason}" for s in disc.skipped[:3])
        raise PhenoError(root, "no stereo pairs found (expected left/NAME.png + right/NAME.png or NAME_left.png + NAME_right.png)"
                         + (f" — skipped {detail}" if detail else ""))
    return disc


NOT_ROWS = frozenset({"calibration", "disparity", "depth", "failures.csv"})   # a drive's own folders, not rows


def holds_frames(folder: Path, left_only: bool = False) -> bool:
    """Whether ``folder`` looks like a frame folder, whole or broken: a ``left/`` or ``right/``
    folder (any case) or ``NAME_left``/``NAME_right`` images in it; with ``left_only`` any image
    directly in it too. Cheap: one listing, stopped at the first sign; False for a folder that
    cannot be listed (``lost+found`` to a user)."""
    try:
        with os.scandir(folder) as entries:
            for e in entries:
                name = e.name.lower()
                if name.startswith("."):
                    continue
                if name in ("left", "right"):
                    if e.is_dir():
                        return True
                    continue
                stem, ext = os.path.splitext(name)
                if ext in IMAGE_EXTS and (left_only or stem.endswith(("_left", "_right"))):
                    return True
    except OSError:
        return False
    return False


def row_folders(root: Path, left_only: bool = False, out: Path | None = None) -> list[Path] | None:
    """The frame folders a data drive's folder stands for: the subfolders (by name; hidden ones,
    :data:`NOT_ROWS` and a second link to one already taken left out) that :func:`holds_frames`,
    when ``root`` holds no frames itself; None otherwise, and when no subfolder does. ``out``, a
    run's output folder inside ``root``, is never one of them.

    A folder of photos that a ``left_only`` run takes as frames is not a drive, whatever folders of
    images it holds beside them; but PhenoError when it also holds stereo row folders (``left/``):
    which is meant?"""
    root = Path(root)
    if not root.is_dir() or holds_frames(root):
        return None
    skip = Path(out).resolve() if out is not None else None
    rows, seen = [], set()
    for p in sorted(root.iterdir()):
        if p.name.startswith(".") or p.name.lower() in NOT_ROWS or not holds_frames(p, left_only):
            continue
        real = p.resolve()
        if real != skip and real not in seen:
            rows.append(p)
            seen.add(real)
    loose = _images_in(root) if left_only and rows else {}
    if loose:
        stereo = [p for p in rows if holds_frames(p)]
        if stereo:
            raise PhenoError(root, f"holds {len(loose)} image(s) and {len(stereo)} folder(s) of stereo frames "
                                   f"({', '.join(p.name for p in stereo[:3])}{', …' if len(stereo) > 3 else ''}): "
                                   "give one of the folders, or move the loose images into one")
        return None
    return rows or None


def _local_metres(lat: np.ndarray, lon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """East/north metres from the first fix, equirectangular (good to mm over a field's few hundred metres)."""
    r_earth = 6_378_137.0
    lat0 = math.radians(float(lat[0]))
    east = np.radians(lon - lon[0]) * r_earth * math.cos(lat0)
    north = np.radians(lat - lat[0]) * r_earth
    return east, north


def positions_from_latlon(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """Distance along the direction of travel in metres, from the first fix.

    The direction is the principal axis of the track, oriented so that the robot moves forward from the
    first frame; positions are projections on it, so sideways GPS jitter does not add to the distance.
    """
    east, north = _local_metres(np.asarray(lat, float), np.asarray(lon, float))
    pts = np.stack([east, north], axis=1)
    if len(pts) < 2:
        return np.zeros(len(pts))
    centred = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0]
    proj = pts @ direction
    if proj[-1] < proj[0]:
        proj = -proj
    return proj - proj[0]


def read_frame_positions(path: Path) -> dict[str, float]:
    """Return {frame name: position along the row in metres} from frames.csv."""
    table = read_table(path)
    if "frame" not in table.columns:
        raise PhenoError(path, f"missing column 'frame' (has {', '.join(map(str, table.columns))})")
    names = table["frame"].map(frame_name_of)
    if len(table) == 0:
        return {}
    twice = names[names.duplicated()].tolist()
    if twice:   # which of the two places is the frame's? the later row would silently win
        raise PhenoError(path, f"frame {twice[0]} appears more than once")
    if "position_m" in table.columns:
        pos = pd.to_numeric(table["position_m"], errors="coerce")
        bad = np.flatnonzero(~np.isfinite(pos.to_numpy(float)))
        if len(bad):
            raise PhenoError(path, f"position_m is not a finite number for frame {names.iloc[bad[0]]} "
                                   f"on line {table.attrs['lines'][bad[0]]}")
        return dict(zip(names, pos.astype(float)))
    if {"latitude", "longitude"} <= set(table.columns):
        lat = pd.to_numeric(table["latitude"], errors="coerce").to_numpy(float)
        lon = pd.to_numeric(table["longitude"], errors="coerce").to_numpy(float)
        for col, v in (("latitude", lat), ("longitude", lon)):
            bad = np.flatnonzero(~np.isfinite(v))
            if len(bad):
                raise PhenoError(path, f"{col} is not a finite number for frame {names.iloc[bad[0]]} "
                                       f"on line {table.attrs['lines'][bad[0]]}")
        return dict(zip(names, positions_from_latlon(lat, lon)))
    raise PhenoError(path, "needs column 'position_m' or columns 'latitude' and 'longitude'")


def read_plots(path: Path) -> pd.DataFrame:
    """Return plots.csv as a table with plot_id (str), start_m, end_m (float, start < end, no overlaps)."""
    table = read_table(path)
    missing = [c for c in ("plot_id", "start_m", "end_m") if c not in table.columns]
    if missing:
        raise PhenoError(path, f"missing column(s) {', '.join(missing)}")
    if table.empty:
        raise PhenoError(path, "lists no plots (a header only): fill it in, or remove it to report the whole row "
                               "as one plot")
    ids = table["plot_id"].str.strip()
    if (ids == "").any():
        raise PhenoError(path, f"plot_id is empty on line {table.attrs['lines'][int((ids == '').to_numpy().argmax())]}")
    if ids.duplicated().any():
        raise PhenoError(path, f"plot {ids[ids.duplicated()].iloc[0]} appears more than once")
    for col in ("start_m", "end_m"):
        table[col] = pd.to_numeric(table[col], errors="coerce")
        bad = ~np.isfinite(table[col].to_numpy(float))
        if bad.any():
            k = int(bad.argmax())
            raise PhenoError(path, f"{col} is not a finite number for plot {ids.iloc[k]} on line {table.attrs['lines'][k]}")
    bad = table[table["end_m"] <= table["start_m"]]
    if len(bad):
        raise PhenoError(path, f"plot {bad['plot_id'].iloc[0]} has end_m <= start_m")
    ordered = table.sort_values("start_m")
    overlap = ordered["start_m"].to_numpy()[1:] < ordered["end_m"].to_numpy()[:-1] - 1e-9
    if overlap.any():
        k = int(np.flatnonzero(overlap)[0])
        raise PhenoError(path, f"plots {ordered['plot_id'].iloc[k]} and {ordered['plot_id'].iloc[k + 1]} overlap: "
                               "a stalk would be counted twice")
    return table[["plot_id", "start_m", "end_m"]].reset_index(drop=True)
