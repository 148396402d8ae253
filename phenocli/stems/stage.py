"""``phenocli stems``: the file layer around :func:`.methods.recognise_stems`.

Reads every image of INPUT (``INPUT/*.png|jpg|…``, or ``INPUT/images/``, or ``INPUT/left/``; a bag's
images are extracted first by :mod:`.from_bags`) and writes, atomically:

* ``OUT/masks/NAME.png`` (255 = stem) of the first method asked for, and ``OUT/masks/METHOD/NAME.png``
  for each method when several are asked for;
* ``OUT/stems.csv``: one row per stem region (frame, method, stem_id, area_px, x1, y1, x2, y2 px,
  length_px, width_px, ratio, kind, thickness_px);
* with ``truth``: ``OUT/metrics.csv``: pixel TP, FP, FN, precision, recall, F1 per image and
  method, and pooled over all images (frame ``ALL``);
* with ``overlays``: ``OUT/overlays/NAME.png``, stems painted red;
* ``OUT/failures.csv`` (frame, problem, first_seen_utc) for images that could not be read or scored, after what was
  lost before the run (a bag's grey or undecodable images, and its damage with an empty frame);
  ``OUT/run.json``.

A rerun reuses each method's masks while what that method depends on (:func:`_method_keys`) and
the image file are unchanged.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from .. import __version__
from ..atomic import Throttled, atomic_write_bytes, check_out_folder, refuse_unowned
from ..batch import problem_text, refuse_batch_out
from ..errors import PhenoError
from ..imagefiles import read_image, read_raw
from ..inputs import IMAGE_EXTS
from ..known_failures import mark_first_seen, read_previous, utc_now
from ..metrics import pixel_counts, precision_recall_f1
from ..reports import atomic_write_csv, atomic_write_json, sha256_listing
from ..runner import STATE_SAVE_S
from .methods import METHODS, StemModels, needed_models, overlay, recognise_stems, stem_regions

WEIGHTS = {"maskrcnn": "stems_maskrcnn.pt", "cascade": "stems_cascade.pt"}
STATE = ".phenocli/stems_state.json"     # marks OUT as a stems run's, and holds its records


@dataclass
class StemsResult:
    images: int = 0
    reused: int = 0
    failures: list[tuple[str, str]] = field(default_factory=list)
    new_failures: int = 0      # of those, the ones the failures.csv this run replaced did not hold
    totals: dict[str, dict] = field(default_factory=dict)   # method -> pooled pixel metrics (with truth)
    outputs: list[Path] = field(default_factory=list)


def find_images(folder: Path, problems: list[tuple[str, str]] | None = None) -> list[Path]:
    """The images of an input folder (or its images/ or left/ subfolder), sorted by name. Images
    that share a name (``a.png``, ``a.jpg``: their masks would overwrite each other) and links to
    nothing are left out, each appended to ``problems`` as (name, problem) for failures.csv."""
    folder = Path(folder)
    problems = [] if problems is None else problems
    from ..bags.reader import BAG_SUFFIXES, is_bag
    if folder.exists() and is_bag(folder):
        raise PhenoError(folder, "is a ROS bag, and this reads folders of images: give the bag to `phenocli stems`, "
                                 "which extracts its images first")
    if not folder.is_dir():
        if not folder.exists():
            raise PhenoError(folder, "bag does not exist" if folder.name.lower().endswith(BAG_SUFFIXES)
                             else "input folder does not exist")
        raise PhenoError(folder, "input is not a folder")
    for sub in (folder, folder / "images", folder / "left"):
        if sub.is_dir():
            named = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."))
            found = [p for p in named if p.is_file()]
            dead = [p for p in named if p.is_symlink() and not p.exists()]
            if found or dead:
                stems = [p.stem for p in found]
                dup = {n for n in stems if stems.count(n) > 1}
                for n in sorted(dup):
                    problems.append(
                        (n, f"{Path(sub).absolute()}: images {', '.join(p.name for p in found if p.stem == n)} share "
                            f"the name {n!r}, so their masks would overwrite each other: neither is run (rename one)"))
                problems += [(p.stem, f"{p.absolute()}: is a link to nothing") for p in dead]
                return [p for p in found if p.stem not in dup]
    raise PhenoError(folder, f"no images found (looked for {', '.join(IMAGE_EXTS)} in it, images/ and left/)")


def is_grey(image: np.ndarray) -> bool:
    """Whether a BGR image holds no colour: its three channels are equal everywhere (a one-channel
    file comes out so), where green minus red is 0 and every colour test fails alike."""
    return image.ndim == 2 or (np.array_equal(image[..., 0], image[..., 1])
                               and np.array_equal(image[..., 1], image[..., 2]))


def parse_methods(text: str) -> list[str]:
    methods = [m.strip().lower() for m in text.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise PhenoError(None, f"--method must be one or more of {', '.join(METHODS)} (comma-separated), got {text!r}")
    return list(dict.fromkeys(methods))


def parse_dem_params(items: list[str]):
    """DemParams from KEY=VALUE strings (values take the type of the default); PhenoError on a bad one."""
    from dataclasses import fields

    from .dem import DemParams
    known = {f.name: f for f in fields(DemParams)}
    values = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in known:
            raise PhenoError(None, f"--dem-param {item!r}: expected KEY=VALUE with KEY one of {', '.join(known)}")
        default = getattr(DemParams(), key)
        # the field's declared type: a float field with a whole-number default still takes 25.5
        kind = {"float": float, "int": int, "str": str, "bool": bool}.get(str(known[key].type), type(default))
        try:
            values[key] = kind(value) if kind is not str else value
        except ValueError:
            raise PhenoError(None, f"--dem-param {item!r}: {key} must be a {kind.__name__}") from None
        if kind in (int, float) and not (math.isfinite(values[key]) and values[key] >= 0):
            raise PhenoError(None, f"--dem-param {item!r}: {key} must be a finite number >= 0")
    params = DemParams(**values)
    if params.segmentation not in ("pcnn", "otsu"):
        raise PhenoError(None, "--dem-param segmentation must be pcnn or otsu")
    if params.min_dual_fraction > 1:
        raise PhenoError(None, f"--dem-param min_dual_fraction={params.min_dual_fraction:g}: a fraction, at most 1")
    if params.canny_low > params.canny_high:
        raise PhenoError(None, f"--dem-param canny_low={params.canny_low:g} is above canny_high={params.canny_high:g}")
    if params.pcnn_iterations < 1:
        raise PhenoError(None, "--dem-param pcnn_iterations must be at least 1")
    return params


def _weights(param: Path | None, name: str) -> Path:
    from ..stages.detect import WEIGHTS_DIR
    return Path(param) if param else WEIGHTS_DIR / WEIGHTS[name]


def _load(path: Path, score_threshold: float, role: str = "maskrcnn", given: bool = True):
    """(model, sha256 of the file): the stem Mask R-CNN of ``path`` for ``role`` (``maskrcnn``: on
    whole images, ``cascade``: on the duality-edge method's regions), ready for inference, keeping
    instances down to ``score_threshold``. The two are one architecture, so the file's training meta
    tells them apart (a file without that record is taken for either); ``given``: the path came
    from --maskrcnn/--cascade, not the default."""
    from ..models.inference import prepare_for_inference
    from ..models.weights import load_weights
    train = "cascade" if role == "cascade" else "stems"
    if not path.exists():
        raise PhenoError(path, f"stem Mask R-CNN weights file does not exist (train one with `phenocli train {train}`)")
    model, info = load_weights(path, "stem_maskrcnn")
    made_for = info["meta"].get("cascade")
    if made_for is not None and bool(made_for) != (role == "cascade"):
        flag = "--cascade" if role == "cascade" else "--maskrcnn"
        how = f"given as {flag}" if given else f"the default {role} weights (replace the file, or give {flag})"
        raise PhenoError(path, f"weights trained for the {'cascade' if made_for else 'maskrcnn'} method "
                               f"(`phenocli train {'cascade' if made_for else 'stems'}`), {how}")
    # the file's own floor (0.3 for the shipped ones) would hide instances a lower --min-score asks for
    heads = getattr(model, "roi_heads", None)
    if heads is not None and getattr(heads, "score_thresh", 0.0) > score_threshold:
        heads.score_thresh = float(score_threshold)
    return prepare_for_inference(model), info["sha256"]   # inference only: same outputs, faster on the CPU


def truth_index(truth: Path) -> dict[str, Path]:
    """{image name: truth mask file} of a truth folder (any image extension, any case), listed once;
    of NAME.png and another NAME.*, the PNG (lossless, as a mask should be)."""
    found: dict[str, Path] = {}
    for p in sorted(truth.iterdir(), key=lambda p: (p.suffix.lower() != ".png", p.name)):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS:
            found.setdefault(p.stem, p)
    return found


def truth_mask(m: np.ndarray) -> np.ndarray:
    """Stem pixels of a truth mask image as read (any channels, 8 or 16 bits): those above half its
    largest value in any colour channel, so 0/255 and 0/1 label images, coloured masks and JPEG
    masks (whose compression noise lies near 0) all read right. An alpha channel counts only when
    the colour channels hold nothing and it does vary (a mask drawn in alpha alone): an opaque black
    mask is an image with no stem, not one that is all stem."""
    if m.ndim == 3 and m.shape[2] in (2, 4):
        colour, alpha = m[..., :-1], m[..., -1]
        m = colour if colour.max() > 0 or alpha.min() == alpha.max() else alpha
    level = m.max(axis=2) if m.ndim == 3 else m
    top = int(level.max())
    return level > top / 2 if top > 0 else np.zeros(level.shape, bool)


def read_truth(path: Path, shape) -> np.ndarray:
    """A truth mask (:func:`truth_mask`); PhenoError when it cannot be read or its size is not the image's."""
    try:
        m = read_raw(path)        # a JPEG cut short would read as grey, above half: all stem
    except PhenoError as exc:
        raise PhenoError(path, f"truth mask: {exc.problem}") from None
    if m.shape[:2] != tuple(shape):
        raise PhenoError(path, f"truth mask is {m.shape[1]}×{m.shape[0]} but the image is {shape[1]}×{shape[0]}")
    return truth_mask(m)


def _png(mask: np.ndarray) -> bytes:
    return cv2.imencode(".png", np.asarray(mask, np.uint8) * 255)[1].tobytes()


def _check_ours(out: Path) -> None:
    """PhenoError unless what a run rewrites or clears in ``out`` (masks/, overlays/, the reports,
    frames/ where a bag's images go) is absent or was written by phenocli stems, whose state file
    marks the folder as its own: a labelled dataset's masks/ (as ``phenocli stems-synth`` writes),
    another run's frames/ or another tool's run.json are never overwritten or removed; nor is a
    batch's OUT, which holds runs rather than being one."""
    refuse_batch_out(out)
    refuse_unowned(out, STATE, ("run.json", "stems.csv", "metrics.csv", "failures.csv"), ("masks", "overlays", "frames"),
                   "not written by phenocli stems (--out has no .phenocli/stems_state.json), and a run would "
                   "replace it: give another --out",
                   "holds files phenocli stems did not write (--out has no .phenocli/stems_state.json), which a "
                   "run would overwrite or remove: give another --out")


def _method_keys(methods: list[str], weights_sha: dict[str, str], dem_params, score_threshold: float) -> dict[str, str]:
    """{method: what its masks depend on}: DEM's parameters for dem, the network's weights and the
    score threshold for maskrcnn, both for cascade, everything for hybrid. A rerun redoes a method
    only when its own key changes: new DEM parameters keep the Mask R-CNN's masks."""
    dem = vars(dem_params)
    net = {"maskrcnn": weights_sha.get("maskrcnn"), "score_threshold": score_threshold}
    cas = {"cascade": weights_sha.get("cascade"), "score_threshold": score_threshold}
    parts = {"dem": {"dem": dem}, "maskrcnn": net, "cascade": {"dem": dem, **cas},
             "hybrid": {"dem": dem, **net, **cas}}
    # a short hash of each, as every mask file's record holds its method's key
    return {m: hashlib.sha256(json.dumps({"phenocli": __version__, "method": m, **parts[m]}, sort_keys=True,
                                         default=str).encode()).hexdigest()[:16] for m in methods}


def _targets(name: str, methods: list[str]) -> dict[str, str]:
    """{mask file relative to OUT: method} an image's masks go to: masks/NAME.png the first method's,
    and with several methods masks/METHOD/NAME.png each."""
    out = {f"masks/{name}.png": methods[0]}
    if len(methods) > 1:
        out.update({f"masks/{m}/{name}.png": m for m in methods})
    return out


def _listing(paths: list[Path], root: Path) -> str | None:
    """sha256_listing of the files still there (name, size and mtime to the second)."""
    return sha256_listing([p for p in paths if p.is_file()], root)


def _signature(path: Path) -> str:
    st = path.stat()
    return f"{st.st_size}:{st.st_mtime_ns}"


def _remove_stale_reports(out: Path, truth: bool, overlays: bool) -> None:
    """Remove what an earlier run wrote that this one does not: metrics without --truth, overlays
    without --overlays."""
    import shutil
    if not truth and (out / "metrics.csv").exists():
        (out / "metrics.csv").unlink()
    if not overlays and (out / "overlays").is_dir():
        shutil.rmtree(out / "overlays")


def _remove_stale_mask_folders(out: Path, methods: list[str]) -> None:
    """Remove the per-method mask folders of methods not asked for now (all of them for one
    method). Done after the run, which may take their masks as they are."""
    import shutil
    masks = out / "masks"
    if masks.is_dir():
        for d in masks.iterdir():
            if d.is_dir() and (len(methods) == 1 or d.name not in methods):
                shutil.rmtree(d)


def _forget(out: Path, name: str, files: dict) -> None:
    """Remove an image's masks and overlay of an earlier run, and their records."""
    for rel in [r for r, e in files.items() if e[0] == name]:
        files.pop(rel)
    folders = [d for d in (out / "masks").iterdir() if d.is_dir()] if (out / "masks").is_dir() else []
    # paths built, not globbed: an image named a[1] must not take a1's masks with it
    for f in [out / "masks" / f"{name}.png", out / "overlays" / f"{name}.png", *(d / f"{name}.png" for d in folders)]:
        f.unlink(missing_ok=True)


def _remove_unlisted(out: Path, names: set[str], files: dict) -> None:
    """Forget the images an earlier run into ``out`` saw that the input no longer holds."""
    seen = {e[0] for e in files.values()} | {p.stem for p in (out / "masks").glob("*.png")}
    for name in sorted(seen - names):
        _forget(out, name, files)


def _reusable(out: Path, files: dict, rels: list[str], record: list, prefer: str) -> np.ndarray | None:
    """The mask an earlier run wrote under ``record`` (image name, method, key, image signature),
    looked for among ``rels`` (that image's recorded files; ``prefer``, the file it goes to, first), or None."""
    for rel in sorted((r for r in rels if files.get(r) == record), key=lambda r: r != prefer):
        if (out / rel).is_file():
            m = cv2.imread(str(out / rel), cv2.IMREAD_GRAYSCALE)
            if m is not None:
                return m > 127
    return None


def _read_state(path: Path) -> dict:
    """The stems state of an earlier run, or {} where there is none or it cannot be trusted
    (damaged, another layout, a record outside OUT/masks/): everything is then redone."""
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    files = state.get("files") if isinstance(state, dict) else None
    if not isinstance(files, dict):
        return {}
    ok = {r: e for r, e in files.items()
          if isinstance(e, list) and len(e) == 4 and all(isinstance(v, str) for v in e)
          and r.startswith("masks/") and r.endswith(".png") and ".." not in Path(r).parts}
    return {"key": state.get("key"), "files": ok}


@dataclass
class StemsSetup:
    """What every folder of a run shares: the methods, their models (loaded once) and settings."""

    methods: list[str]
    models: object
    paths: dict[str, Path]
    weights_sha: dict[str, str]
    keys: dict[str, str]
    dem_params: object
    score_threshold: float
    truth: Path | None = None
    truths: dict[str, Path] = field(default_factory=dict)
    overlays: bool = False
    force: bool = False
    progress: bool = False
    command: list[str] | None = None


def prepare_stems(methods: list[str], *, truth: Path | None = None, overlays: bool = False,
                  maskrcnn: Path | None = None, cascade: Path | None = None, score_threshold: float = 0.5,
                  dem_params=None, force: bool = False, progress: bool = False,
                  command: list[str] | None = None) -> StemsSetup:
    """Check the settings and load the models of a stems run; PhenoError (one line) on a bad one,
    before any image or bag is read."""
    from .dem import DemParams
    if truth is not None and not Path(truth).is_dir():
        raise PhenoError(truth, "is a file, not a folder of truth masks" if Path(truth).is_file()
                         else "truth folder does not exist")
    if not 0 <= score_threshold <= 1:
        raise PhenoError(None, f"--min-score must be between 0 and 1, got {score_threshold:g}")
    truths = truth_index(Path(truth)) if truth is not None else {}
    need = needed_models(methods)
    paths = {k: _weights(maskrcnn if k == "maskrcnn" else cascade, k) for k in need}
    models = StemModels(score_threshold=score_threshold)
    weights_sha = {}
    for k, p in paths.items():
        net, weights_sha[k] = _load(p, score_threshold, k, given=(maskrcnn if k == "maskrcnn" else cascade) is not None)
        setattr(models, k, net)
    dem_params = dem_params or DemParams()
    return StemsSetup(methods, models, paths, weights_sha, _method_keys(methods, weights_sha, dem_params, score_threshold),
                      dem_params, score_threshold, truth, truths, overlays, force, progress, command)


def claim_out(out: Path) -> None:
    """Mark ``out`` as a stems run's (an empty state) before anything else is written into it, as
    the images of a bag are; PhenoError when it holds what phenocli stems did not write."""
    _check_ours(out)
    if not (out / STATE).is_file():
        atomic_write_json({"key": None, "files": {}}, out / STATE)


def run_stems(input: Path, out: Path, methods: list[str], *, truth: Path | None = None, overlays: bool = False,
              maskrcnn: Path | None = None, cascade: Path | None = None, score_threshold: float = 0.5,
              dem_params=None, force: bool = False, progress: bool = False,
              command: list[str] | None = None) -> StemsResult:
    """Recognise stems in every image of ``input``; see the module docstring for what is written
    and :func:`prepare_stems` for the settings."""
    setup = prepare_stems(methods, truth=truth, overlays=overlays, maskrcnn=maskrcnn, cascade=cascade,
                          score_threshold=score_threshold, dem_params=dem_params, force=force, progress=progress,
                          command=command)
    return run_prepared(setup, input, out)


def run_prepared(setup: StemsSetup, input: Path, out: Path, source: dict | None = None,
                 source_failures: list[tuple[str, str]] | None = None) -> StemsResult:
    """:func:`run_stems` with the settings checked and the models loaded (:func:`prepare_stems`).

    ``source`` (recorded in run.json) names where the images came from, e.g. the bag they were
    extracted from; ``source_failures`` (frame, problem) are what was lost before this run (images
    a bag held that could not be extracted, its damage), listed first in failures.csv.
    """
    from tqdm import tqdm

    lost_here: list[tuple[str, str]] = []
    images = find_images(input, lost_here)
    methods, truth, truths, overlays = setup.methods, setup.truth, setup.truths, setup.overlays
    models, dem_params, keys, weights_sha, paths = setup.models, setup.dem_params, setup.keys, setup.weights_sha, setup.paths
    score_threshold, force, progress, command = setup.score_threshold, setup.force, setup.progress, setup.command
    out = Path(out)
    check_out_folder(out)
    # OUT/masks/ is rewritten and cleared of other runs' folders: never over the user's own data
    written = (out / "masks").resolve()
    for what, folder in (("the truth folder", truth), ("the input folder", input)):
        if folder is None:
            continue
        f = Path(folder).resolve()
        if written == f or written in f.parents:
            raise PhenoError(out, f"--out's masks/ would overlap {what} ({folder}): give another --out")
    read_from = {Path(input).resolve()} | {p.parent.resolve() for p in images[:1]}   # INPUT, or its images/
    if out.resolve() in read_from:
        raise PhenoError(out, "--out is the input folder (or the folder of its images/): the run's masks/, "
                              "reports and failures.csv would be written among the images; give another folder")
    _check_ours(out)
    started, previous = utc_now(), read_previous(out / "failures.csv")   # for first_seen_utc
    if truth is not None and any(p.stem == "ALL" for p in images):
        raise PhenoError(next(p for p in images if p.stem == "ALL"), "an image named ALL would be taken for "
                         "metrics.csv's row pooled over all images: rename it")
    key = json.dumps({"methods": methods, "keys": keys}, sort_keys=True)
    state_path = out / STATE
    state = _read_state(state_path) if state_path.is_file() and not force else {}
    # files: {mask file relative to OUT: [image name, method, method key, image signature]}, for
    # every mask file whose content is known; a file not listed is redone
    files = state.get("files") or {}
    if state.get("key") != key:
        # the reports describe the earlier settings: gone before the first mask of these is written
        for name in ("run.json", "stems.csv", "metrics.csv"):
            (out / name).unlink(missing_ok=True)
    sigs = {}
    for path in images:
        try:
            sigs[path.stem] = _signature(path)
        except OSError:
            sigs[path.stem] = "missing"
    # a file this run will write with other content loses its record first, and the records are on
    # disk before any mask is written: a run killed half-way never passes a mask off as another's
    wanted = {rel: [p.stem, m, keys[m], sigs[p.stem]] for p in images for rel, m in _targets(p.stem, methods).items()}
    files = {r: e for r, e in files.items() if r not in wanted or wanted[r] == e}
    state = {"key": key, "files": files}
    atomic_write_json(state, state_path)
    _remove_stale_reports(out, truth is not None, overlays)
    _remove_unlisted(out, {p.stem for p in images}, files)
    recorded: dict[str, list[str]] = {}      # image name -> its files recorded by earlier runs
    for rel, e in files.items():
        recorded.setdefault(e[0], []).append(rel)
    res = StemsResult(failures=list(source_failures or []) + lost_here)
    rows, metric_rows = [], []
    pooled = {m: [0, 0, 0] for m in methods}
    # marks saved every few seconds and when the run stops, not after every image (see Throttled)
    save = Throttled(STATE_SAVE_S, lambda: atomic_write_json(state, state_path))
    try:
        for path in tqdm(images, desc="stems", unit="image", disable=not progress, dynamic_ncols=True):
            name = path.stem
            try:
                image = read_image(path)
                if is_grey(image):
                    raise PhenoError(path, "is a grey image, and the stem methods need colour (the duality-edge "
                                           "method reads green minus red)")
            except PhenoError as exc:
                res.failures.append((name, problem_text(exc)))
                _forget(out, name, files)       # its masks from an earlier run are not this image's
                continue
            sig = sigs[name]
            targets = _targets(name, methods)
            goes_to = {m: rel for rel, m in targets.items()}        # a method's own file: the last listed
            masks = {}
            for m in methods:
                found = _reusable(out, files, recorded.get(name, []), [name, m, keys[m], sig], goes_to[m])
                if found is not None:
                    masks[m] = found
            missing = [m for m in methods if m not in masks]
            if missing:
                masks.update(recognise_stems(image, missing, models, dem_params))
            else:
                res.reused += 1
            for rel, m in targets.items():
                if files.get(rel) != wanted[rel] or not (out / rel).is_file():
                    atomic_write_bytes(out / rel, _png(masks[m]))
                    files[rel] = wanted[rel]
            save.maybe()
            res.images += 1
            for m in methods:
                for r in stem_regions(masks[m]):
                    rows.append({"frame": name, "method": m, **r})
            if overlays:
                atomic_write_bytes(out / "overlays" / f"{name}.png",
                                   cv2.imencode(".png", overlay(image, masks[methods[0]]))[1].tobytes())
            if truth is not None:
                if name not in truths:
                    res.failures.append((name, f"no truth mask {Path(truth).absolute() / (name + '.png')}"))
                    continue
                try:
                    t = read_truth(truths[name], image.shape[:2])
                except PhenoError as exc:
                    res.failures.append((name, problem_text(exc)))
                    continue
                for m in methods:
                    tp, fp, fn = pixel_counts(masks[m], t)
                    p, r, f1 = precision_recall_f1(tp, fp, fn)
                    metric_rows.append({"frame": name, "method": m, "tp": tp, "fp": fp, "fn": fn,
                                        "precision": p, "recall": r, "f1": f1})
                    pooled[m] = [pooled[m][0] + tp, pooled[m][1] + fp, pooled[m][2] + fn]
    finally:
        save.now()
    # masks an earlier run wrote that this one does not (another method's folder, a layout of one
    # method where there were several): kept as sources until here
    for rel in [r for r in files if r not in wanted]:
        files.pop(rel)
        (out / rel).unlink(missing_ok=True)
    _remove_stale_mask_folders(out, methods)
    atomic_write_json(state, state_path)
    cols = ["frame", "method", "stem_id", "area_px", "x1", "y1", "x2", "y2", "length_px", "width_px", "ratio", "kind",
            "thickness_px"]
    atomic_write_csv(pd.DataFrame(rows, columns=cols), out / "stems.csv")
    res.outputs.append(out / "stems.csv")
    scored = {r["frame"] for r in metric_rows}
    if truth is not None:
        for m in methods:
            tp, fp, fn = pooled[m]
            # "nothing to find, nothing found" is perfect for one image, but no image scored is no score
            p, r, f1 = precision_recall_f1(tp, fp, fn) if scored else (math.nan,) * 3
            metric_rows.append({"frame": "ALL", "method": m, "tp": tp, "fp": fp, "fn": fn,
                                "precision": p, "recall": r, "f1": f1})
            res.totals[m] = {"precision": p, "recall": r, "f1": f1, "tp": tp, "fp": fp, "fn": fn}
        atomic_write_csv(pd.DataFrame(metric_rows), out / "metrics.csv")
        res.outputs.append(out / "metrics.csv")
    if res.failures:
        table, new = mark_first_seen(pd.DataFrame(res.failures, columns=["frame", "problem"]), previous, started)
        res.new_failures = int(new.sum())
        atomic_write_csv(table, out / "failures.csv")
    elif (out / "failures.csv").exists():
        (out / "failures.csv").unlink()
    atomic_write_json({"phenocli_version": __version__, "command": command, "input": str(Path(input).resolve()),
                       "source": source,
                       "methods": methods, "weights": {k: {"path": str(Path(p).resolve()), "sha256": weights_sha[k]}
                                                       for k, p in paths.items()},
                       "dem_params": vars(dem_params), "score_threshold": score_threshold,
                       "images_listing_sha256": _listing(images, Path(input)),
                       "truth": str(Path(truth).resolve()) if truth else None,
                       "truth_listing_sha256": _listing(list(truths.values()), Path(truth)) if truth else None,
                       "images": res.images, "reused": res.reused,
                       "failures": len(res.failures), "finished": time.strftime("%Y-%m-%dT%H:%M:%S")},
                      out / "run.json")
    return res
