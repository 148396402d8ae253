"""Read stalk detections (boxes, optionally masks) from COCO JSON or a CSV of boxes.

COCO: ``images`` give ``file_name`` (resolved to a frame by its stem, so ``left/frame_0001.png``,
``frame_0001.jpg`` and ``frame_0001_left.png`` all name frame ``frame_0001``); ``annotations`` give
``bbox`` [x, y, w, h] and ``segmentation`` as polygons or RLE (compressed or not), and optionally
``score``. CSV: columns ``frame, x1, y1, x2, y2`` and optionally ``score``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FrameError, PhenoError
from .inputs import read_table, frame_name_of


@dataclass
class Detection:
    """One stalk box (pixel edges, x2/y2 exclusive) and, when known, how to draw its mask."""

    det_id: int
    x1: float
    y1: float
    x2: float
    y2: float
    score: float = 1.0
    polygons: list[list[float]] | None = None
    rle: dict | None = None
    source: Path | None = None  # the detections file, for error messages
    lean: int | None = None     # which way the stalk leans in its box (phenocli.models.lean): 0, +1, -1; None unknown

    @property
    def has_mask(self) -> bool:
        return bool(self.polygons) or self.rle is not None

    def mask(self, height: int, width: int) -> np.ndarray | None:
        """The stalk's mask as bool H×W, or None when the detection is a box only."""
        if self.polygons:
            return rasterize_polygons(self.polygons, height, width)
        if self.rle is not None:
            if list(self.rle["size"]) != [height, width]:
                raise FrameError(self.source, f"detection {self.det_id}: RLE mask is {self.rle['size'][1]}×"
                                              f"{self.rle['size'][0]} but the image is {width}×{height}")
            return decode_rle(self.rle, height, width)
        return None


def rasterize_polygons(polygons: list[list[float]], height: int, width: int) -> np.ndarray:
    """COCO polygons to bool H×W: a pixel is inside when its centre is (even-odd rule within a
    polygon; the polygons of one object are united, as pycocotools merges them).

    COCO coordinates put pixel (i, j) over [i, i+1) × [j, j+1), so its centre is (i + 0.5, j + 0.5);
    a 10 px wide box polygon [10, 20) covers exactly columns 10..19, as pycocotools draws it.
    (cv2.fillPoly also paints pixels an edge merely touches, one pixel too wide on every stalk.)
    """
    out = np.zeros((height, width), bool)
    for poly in polygons:
        pts = np.asarray(poly, float).reshape(-1, 2)
        if len(pts) < 3:
            continue
        xa, ya = pts[:, 0], pts[:, 1]
        xb, yb = np.roll(xa, -1), np.roll(ya, -1)
        rows = np.arange(max(0, int(np.floor(ya.min()))), min(height, int(np.ceil(ya.max())) + 1))
        if rows.size == 0:
            continue
        yc = rows[:, None] + 0.5
        crosses = ((ya[None] <= yc) & (yb[None] > yc)) | ((yb[None] <= yc) & (ya[None] > yc))
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = xa[None] + (yc - ya[None]) * (xb - xa)[None] / (yb - ya)[None]
        xs = np.where(crosses, xs, np.nan)
        xs.sort(axis=1)       # each row's crossings first, NaN after them
        # only the polygon's columns, and only as many crossing pairs as a row has: a stalk outline of
        # hundreds of vertices crosses a row a few times
        c0, c1 = max(0, int(np.floor(xa.min()))), min(width, int(np.ceil(xa.max())) + 1)
        if c1 <= c0:
            continue
        inside = np.zeros((rows.size, c1 - c0), bool)
        cols = np.arange(c0, c1) + 0.5
        for k in range(0, int(crosses.sum(axis=1).max()) - 1, 2):
            a, b = xs[:, k:k + 1], xs[:, k + 1:k + 2]
            inside |= (cols[None] >= a) & (cols[None] < b)
        out[rows, c0:c1] |= inside
    return out


def _rle_counts_from_string(s: str) -> list[int]:
    """Decode the COCO compressed RLE string (LEB128-like, 5 bits a character, deltas after the third)."""
    counts: list[int] = []
    i = 0
    while i < len(s):
        x, k, more = 0, 0, True
        while more:
            c = ord(s[i]) - 48
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            i += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def decode_rle(rle: dict, height: int, width: int) -> np.ndarray:
    """COCO RLE (column-major runs, starting with background) to bool H×W."""
    h, w = rle.get("size", [height, width])
    counts = rle["counts"]
    if isinstance(counts, (bytes, str)):
        counts = _rle_counts_from_string(counts.decode() if isinstance(counts, bytes) else counts)
    flat = np.zeros(h * w, bool)
    pos, val = 0, False
    for c in counts:
        if val:
            flat[pos:pos + c] = True
        pos += c
        val = not val
    return flat.reshape(w, h).T


def encode_rle(mask: np.ndarray) -> dict:
    """Bool H×W to uncompressed COCO RLE (counts as a list)."""
    flat = np.asarray(mask, bool).T.ravel()
    change = np.flatnonzero(np.diff(np.concatenate([[False], flat, [not flat[-1] if flat.size else True]])))
    runs = np.diff(np.concatenate([[0], change])).tolist()
    return {"size": list(mask.shape), "counts": [int(r) for r in runs]}


def _number(value, what: str, path: Path, ann_id) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PhenoError(path, f"annotation {ann_id}: {what} is not a number ({value!r})") from None
    if not np.isfinite(v):
        raise PhenoError(path, f"annotation {ann_id}: {what} is not finite ({value!r})")
    return v


def _check_rle(seg: dict, path: Path, ann_id) -> None:
    size, counts = seg.get("size"), seg.get("counts")
    if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise PhenoError(path, f"annotation {ann_id}: RLE 'size' must be [height, width]")
    if not isinstance(counts, (str, list)):
        raise PhenoError(path, f"annotation {ann_id}: RLE 'counts' must be a string or a list")
    try:
        runs = _rle_counts_from_string(counts) if isinstance(counts, str) else counts
        ok = all(isinstance(c, int) and c >= 0 for c in runs) and sum(runs) == size[0] * size[1]
    except IndexError:   # a compressed string cut short
        ok = False
    if not ok:
        raise PhenoError(path, f"annotation {ann_id}: RLE 'counts' do not describe a {size[0]}×{size[1]} mask")


def label_matches(name, label: str) -> bool:
    """Whether a COCO category or LabelMe label ``name`` is the class ``label`` names: the same
    name, or a match of it as a shell pattern (``stalk*``, ``*_stalk``)."""
    from fnmatch import fnmatchcase
    name = str(name)
    return name == label or fnmatchcase(name, label)


def stalk_categories(data: dict, path: Path, label: str | None) -> set | None:
    """The category ids whose annotations are stalks: those ``label`` names (a name or a shell
    pattern), or None for all when the file's annotations are of one category (or none is named).
    PhenoError for several categories and no ``label``, or a ``label`` that names none: a leaf
    box in a CVAT export must not be counted as a stalk."""
    cats = {c.get("id"): str(c.get("name")) for c in data.get("categories") or [] if isinstance(c, dict)}
    used = sorted({a.get("category_id") for a in data["annotations"] if isinstance(a, dict)}, key=str)
    names = sorted({cats.get(c, str(c)) for c in used})
    if label is None:
        if len(used) > 1:
            raise PhenoError(path, f"labels objects of {len(used)} categories ({', '.join(names)}): give the stalks' "
                                   f"with --label NAME")
        return None
    # the declared categories too: a drive with no stalk annotated (an empty detect run) has none in use
    keep = {c for c in set(used) | set(cats) if label_matches(cats.get(c, str(c)), label)}
    if not keep:
        raise PhenoError(path, f"no category matches --label {label!r} (its annotations are of: {', '.join(names) or 'none'})")
    return keep


def _load_coco(path: Path, known: set[str], label: str | None = None) -> tuple[dict[str, list[Detection]], dict]:
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise PhenoError(path, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise PhenoError(path, f"not valid JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(data, dict) or "images" not in data or "annotations" not in data:
        raise PhenoError(path, "not a COCO file: needs 'images' and 'annotations'")
    id_to_name: dict = {}
    sizes: dict[str, tuple[int, int] | None] = {}
    for im in data["images"]:
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise PhenoError(path, "an image entry lacks 'id' or 'file_name'")
        id_to_name[im["id"]] = name = frame_name_of(im["file_name"])
        w, h = im.get("width"), im.get("height")
        whole = all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in (w, h))
        sizes[name] = (w, h) if whole else None
    missing = sorted({n for n in id_to_name.values()} - known)
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise PhenoError(path, f"names image '{missing[0]}'{more} that is not in the input folder")
    if not isinstance(data["annotations"], list):
        raise PhenoError(path, "not a COCO file: 'annotations' is not a list")
    stalks = stalk_categories(data, path, label)
    out: dict[str, list[Detection]] = {n: [] for n in id_to_name.values()}
    for k, ann in enumerate(data["annotations"]):
        if not isinstance(ann, dict):
            raise PhenoError(path, f"annotation #{k} is not an object")
        if stalks is not None and ann.get("category_id") not in stalks:
            continue
        ann_id = ann.get("id", k)
        if not isinstance(ann.get("image_id"), (int, str)) or ann.get("image_id") not in id_to_name:
            raise PhenoError(path, f"annotation {ann_id} refers to image_id {ann.get('image_id')} that is not listed")
        bbox = ann.get("bbox")
        if not (isinstance(bbox, list) and len(bbox) == 4):
            raise PhenoError(path, f"annotation {ann_id} has no 4-number bbox")
        x, y, w, h = (_number(v, "bbox", path, ann_id) for v in bbox)
        if w <= 0 or h <= 0:
            raise PhenoError(path, f"annotation {ann_id}: bbox width and height must be > 0")
        score = ann.get("score")
        score = 1.0 if score is None else _number(score, "score", path, ann_id)
        try:
            det_id = int(ann_id)
        except (TypeError, ValueError):
            det_id = k
        seg = ann.get("segmentation")
        polys, rle = None, None
        if isinstance(seg, list) and seg:
            if not all(isinstance(p, list) and len(p) >= 6 and len(p) % 2 == 0 for p in seg):
                raise PhenoError(path, f"annotation {ann_id}: each polygon needs an even number (>= 6) of coordinates")
            polys = [[_number(v, "segmentation", path, ann_id) for v in p] for p in seg]
        elif isinstance(seg, dict):
            _check_rle(seg, path, ann_id)
            rle = seg
        lean = _lean(ann.get("lean"), path, ann_id)
        out[id_to_name[ann["image_id"]]].append(Detection(det_id, x, y, x + w, y + h, score, polys, rle, path, lean))
    info = data.get("info") if isinstance(data.get("info"), dict) else {}
    return out, {**info, IMAGE_SIZES: sizes}


def _lean(value, path: Path, ann_id) -> int | None:
    """An optional ``lean`` (0 upright, 1 down-right, -1 down-left); anything else is an error."""
    if value is None or value == "":
        return None
    try:
        lean = int(float(value))
    except (TypeError, ValueError, OverflowError):   # OverflowError: inf
        lean = None
    if lean not in (-1, 0, 1) or float(value) != lean:
        raise PhenoError(path, f"annotation {ann_id}: lean must be -1, 0 or 1, got {value!r}")
    return lean


def _load_csv(path: Path, known: set[str]) -> dict[str, list[Detection]]:
    # as frames.csv is read: spaces after commas, trailing commas, blank lines, Excel's semicolons
    # with decimal commas, and a row with too many fields named by its line
    table = read_table(path)
    missing = [c for c in ("frame", "x1", "y1", "x2", "y2") if c not in table.columns]
    if missing:
        raise PhenoError(path, f"missing column(s) {', '.join(missing)}")
    names = table["frame"].map(frame_name_of)
    unknown = sorted(set(names) - known)
    if unknown:
        raise PhenoError(path, f"names image '{unknown[0]}' that is not in the input folder")
    out: dict[str, list[Detection]] = {}
    for k, (name, row, at) in enumerate(zip(names, table.to_dict("records"), table.attrs["lines"])):
        line = f"line {at}"
        x1, y1, x2, y2 = (_number(row[c], c, path, line) for c in ("x1", "y1", "x2", "y2"))
        if x2 <= x1 or y2 <= y1:
            raise PhenoError(path, f"annotation {line}: needs x2 > x1 and y2 > y1")
        score = _number(row["score"], "score", path, line) if row.get("score", "") != "" else 1.0
        lean = _lean(row.get("lean"), path, line)
        out.setdefault(name, []).append(Detection(k, x1, y1, x2, y2, score, source=path, lean=lean))
    return out


def boxes_found_on(info: dict) -> str | None:
    """What images a phenocli detections file's boxes were found on, from its COCO ``info``
    (:func:`read_detections`; ``images``, which ``phenocli detect`` writes: 'as-is', or the sha256 of
    the rectifying calibration); None for another tool's file or a CSV."""
    images = info.get("images")
    return images if isinstance(images, str) else None


# the key under which read_detections' info gives a COCO file's images: {frame: (width, height) px,
# or None where the file gives no size}; absent for a CSV, which lists no images
IMAGE_SIZES = "phenocli_image_sizes"


def read_detections(path: Path, frame_names: set[str], label: str | None = None) -> tuple[dict[str, list[Detection]], dict]:
    """({frame name: detections}, the file's COCO ``info``, with its images' sizes under
    IMAGE_SIZES; {} for a CSV). ``label``: a COCO file's stalk category (:func:`stalk_categories`).
    Raises PhenoError for a bad file or one naming unknown images."""
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "detections file does not exist")
    if path.suffix.lower() == ".csv":
        if label is not None:
            raise PhenoError(path, "a CSV of boxes has no categories: --label is for a COCO file")
        return _load_csv(path, frame_names), {}
    return _load_coco(path, frame_names, label)


def load_detections(path: Path, frame_names: set[str]) -> dict[str, list[Detection]]:
    """Return {frame name: detections} (:func:`read_detections` without the file's info)."""
    return read_detections(path, frame_names)[0]


def to_annotation(det: Detection, image_id: int, ann_id: int) -> dict:
    """A COCO annotation for ``det``: bbox [x, y, w, h], score, and its mask when it has one."""
    ann = {"id": ann_id, "image_id": image_id, "category_id": 1,
           "bbox": [det.x1, det.y1, det.x2 - det.x1, det.y2 - det.y1], "score": det.score, "iscrowd": 0}
    if det.lean is not None:
        ann["lean"] = int(det.lean)
    if det.rle is not None:
        ann["segmentation"] = det.rle
        counts = det.rle["counts"]
        runs = counts if isinstance(counts, list) else _rle_counts_from_string(
            counts.decode() if isinstance(counts, bytes) else counts)
        ann["area"] = int(sum(runs[1::2]))
    elif det.polygons:
        ann["segmentation"] = det.polygons
    return ann


def write_frame_detections(path: Path, dets: list[Detection]) -> None:
    """One frame's detections as a JSON list of COCO annotations (image_id 0), atomically."""
    from .atomic import atomic_write_bytes
    anns = [to_annotation(d, 0, d.det_id) for d in dets]
    atomic_write_bytes(path, json.dumps(anns, separators=(",", ":")).encode())


def read_frame_detections(path: Path) -> list[Detection]:
    """The detections ``write_frame_detections`` wrote."""
    out = []
    for a in json.loads(Path(path).read_text()):
        x, y, w, h = a["bbox"]
        seg = a.get("segmentation")
        out.append(Detection(a["id"], x, y, x + w, y + h, a.get("score", 1.0),
                             seg if isinstance(seg, list) else None, seg if isinstance(seg, dict) else None, Path(path),
                             a.get("lean")))
    return out


def write_coco(path: Path, frames: list[tuple[str, str, int, int]], dets_by_frame: dict[str, list[Detection]],
               info: dict | None = None) -> None:
    """A COCO detections file: ``frames`` are (name, file_name, width, height); masks as RLE;
    ``info`` (COCO's own top-level key) says what the boxes were found on."""
    from .atomic import atomic_write_bytes
    images, anns = [], []
    for image_id, (name, file_name, w, h) in enumerate(frames, start=1):
        images.append({"id": image_id, "file_name": file_name, "width": w, "height": h})
        for d in dets_by_frame.get(name, []):
            anns.append(to_annotation(d, image_id, len(anns) + 1))
    coco = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "stalk"}]}
    if info:
        coco["info"] = info
    atomic_write_bytes(path, json.dumps(coco, separators=(",", ":")).encode())
