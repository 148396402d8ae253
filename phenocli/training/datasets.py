"""Labelled images for training: COCO JSON, LabelMe JSON and mask-PNG folders, read into one form.

A **sample** is a dict::

    image     uint8 RGB H×W×3
    boxes     float32 N×4, x1 y1 x2 y2 in pixel edges (x2, y2 exclusive)
    masks     bool N×H×W, one per box (a box-only label gets its filled box, and has_mask False)
    has_mask  bool N: whether the instance has a real outline (the segmenter trains on those only)
    name      str, unique within a data set: the image's path relative to the data folder, no suffix

:func:`find_records` looks at ``--data`` (a folder or a file) and picks the reader by itself:

* **COCO** (``phenocli synth``, CVAT, most tools): a folder with ``truth/coco.json``,
  ``annotations.json``, ``annotations/*.json`` or ``*.json`` holding ``images`` and ``annotations``.
  ``images[].file_name`` is relative to that folder (or the JSON's own folder, or an ``images/``
  folder beside it: the one where the images are is used). Polygons or RLE masks; ``bbox`` [x, y, w, h].
* **LabelMe**: ``NAME.json`` beside each image with ``shapes`` (``polygon`` or ``rectangle``),
  ``label`` and ``imagePath`` (or embedded ``imageData``). Shapes sharing a ``group_id`` and label are
  one object.
* **Mask PNGs**: ``images/NAME.jpg|png`` + ``masks/NAME.png`` (or VOC's ``JPEGImages`` +
  ``SegmentationClass``) where one colour marks the object; objects are the connected components of
  that colour (8-connected), components under ``min_area`` pixels are dropped. Where another label
  was drawn across an object (a branch line over a trunk) it falls apart into pieces: ``merge_gap``
  joins pieces that lie within that many pixels of each other into one object.

A folder that is none of these is searched a few levels down and every data set found is combined
(``DIR/seed_1000/``, ``DIR/seed_1001/`` ...). ``label`` picks a class by name (COCO category,
LabelMe label) or by a shell pattern (``stalk*``) for several names; without it the labels must
name one class, since every object trains as a stalk; ``colour`` the mask colour (default: the one
non-black colour of the masks, an error when they have several); ``crowd`` reads COCO's iscrowd
annotations as objects, which are otherwise skipped (CVAT's COCO export, through Datumaro, marks
every mask as crowd, and puts the images in ``images/SUBSET/`` beside
``annotations/instances_SUBSET.json``, which is found too).

Records are light (paths and parsed annotations); :meth:`Record.load` reads the pixels, so a data
set of thousands of full-size images does not have to fit in memory.
"""

from __future__ import annotations

import base64
import hashlib
import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .. import imagefiles
from ..detections import Detection, _check_rle, _number, label_matches
from ..errors import PhenoError
from ..models.lean import LABEL_OF_LEAN, UPRIGHT, lean_of_mask
from ..models.segmenter import MAX_SNIP_SIDE, snip_scale  # noqa: F401  (the run-time resize, shared)

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
MAX_DEPTH = 3            # how deep a data folder is searched for data sets
DEFAULT_MIN_AREA = 64    # px: mask components smaller than this are noise, not objects
DEFAULT_MERGE_GAP = 0    # px: mask pieces this close are one object (0: every component is its own)


# ----------------------------------------------------------------------------------------------
# pixels

def read_image(path: str | Path) -> np.ndarray:
    """An image file as uint8 RGB H×W×3, read as the pipeline reads its frames
    (:func:`phenocli.imagefiles.read_image`: pixels as stored, without EXIF rotation; 16-bit scaled
    by the bits used; grey and RGBA converted). PhenoError if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "image does not exist")
    try:
        img = imagefiles.read_image(path)
    except PhenoError as exc:       # a FrameError there; here it stops the training
        raise PhenoError(path, exc.problem) from None
    return np.ascontiguousarray(img[..., ::-1])


def read_mask(path: str | Path) -> np.ndarray:
    """A mask PNG as uint8 RGB H×W×3. Palette and grey masks come out as RGB; a 16-bit mask (label or
    instance ids) as white wherever it is not 0, since its values are ids, not intensities."""
    path = Path(path)
    if not path.is_file():
        raise PhenoError(path, "mask does not exist")
    try:
        raw = imagefiles.read_raw(path)
    except PhenoError as exc:
        raise PhenoError(path, exc.problem) from None
    if raw.dtype == np.uint16:
        fg = raw.any(axis=2) if raw.ndim == 3 else raw > 0
        return np.repeat((fg * 255).astype(np.uint8)[..., None], 3, axis=2)
    return np.ascontiguousarray(imagefiles.to_bgr8(raw, 8)[..., ::-1])


def _exif_turned(path: Path, size: tuple[int, int]) -> bool:
    """Whether the image's EXIF orientation turns it to ``size`` (H, W): OpenCV applies it when asked."""
    try:
        shown = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        return False
    return shown is not None and tuple(shown.shape[:2]) == tuple(size)


def _decode_b64_image(data: str, where: Path) -> np.ndarray:
    try:
        buf = np.frombuffer(base64.b64decode(data), np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    except Exception:
        img = None
    if img is None or img.dtype not in (np.uint8, np.uint16):
        raise PhenoError(where, "its embedded imageData cannot be decoded")
    bits = imagefiles.bit_depth(img) if img.dtype == np.uint16 else 8
    return np.ascontiguousarray(imagefiles.to_bgr8(img, bits)[..., ::-1])


def instance_mask(det: Detection, height: int, width: int) -> np.ndarray:
    """``det.mask(height, width)``, with polygons drawn only over their own extent (the same
    pixels, many times faster for a thin stalk in a large image)."""
    if not det.polygons:
        return det.mask(height, width)
    polys = [np.asarray(p, float).reshape(-1, 2) for p in det.polygons if len(p) >= 6]
    out = np.zeros((height, width), bool)
    if not polys:
        return out
    pts = np.concatenate(polys)
    x0, y0 = (max(0, int(np.floor(v)) - 1) for v in pts.min(0))
    x1, y1 = min(width, int(np.ceil(pts[:, 0].max())) + 1), min(height, int(np.ceil(pts[:, 1].max())) + 1)
    if x1 <= x0 or y1 <= y0:
        return out
    local = Detection(det.det_id, 0, 0, 0, 0, 1.0, [(p - (x0, y0)).ravel().tolist() for p in polys])
    out[y0:y1, x0:x1] = local.mask(y1 - y0, x1 - x0)
    return out


def _scaled_mask(det: Detection, h: int, w: int, nh: int, nw: int) -> np.ndarray:
    """The instance mask of ``det`` (labelled on an h×w image) drawn at nh×nw: polygons scaled
    before they are drawn; an RLE decoded at its own size, then resized (one at a time)."""
    if (nh, nw) == (h, w):
        return instance_mask(det, h, w)
    if det.polygons:
        sx, sy = nw / w, nh / h
        polys = [(np.asarray(p, float).reshape(-1, 2) * (sx, sy)).ravel().tolist() for p in det.polygons]
        return instance_mask(Detection(det.det_id, 0, 0, 0, 0, 1.0, polys), nh, nw)
    full = instance_mask(det, h, w)
    return cv2.resize(full.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)


def masks_to_boxes(masks: np.ndarray) -> np.ndarray:
    """Tight boxes (pixel edges, x2/y2 exclusive) of bool N×H×W masks; an empty mask gives 0 0 0 0."""
    out = np.zeros((len(masks), 4), np.float32)
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if xs.size:
            out[i] = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    return out


def box_mask(box, height: int, width: int) -> np.ndarray:
    """The filled box as bool H×W (pixels whose centres lie inside the box)."""
    x1, y1, x2, y2 = (int(np.clip(np.round(v), 0, lim)) for v, lim in zip(box, (width, height, width, height)))
    m = np.zeros((height, width), bool)
    m[y1:y2, x1:x2] = True
    return m


def _clip_boxes(boxes: np.ndarray, width: int, height: int, min_size: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(boxes clipped to the image, the index of those at least ``min_size`` px wide and high)."""
    b = boxes.copy()
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, width)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, height)
    keep = np.flatnonzero(((b[:, 2] - b[:, 0]) >= min_size) & ((b[:, 3] - b[:, 1]) >= min_size))
    return b, keep


def make_sample(name: str, image: np.ndarray, boxes, masks, has_mask) -> dict:
    """A sample dict; boxes are clipped to the image and those under 1 px wide or high dropped.
    ``masks`` may be None (boxes only wanted)."""
    h, w = image.shape[:2]
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    has_mask = np.asarray(has_mask, bool).reshape(-1)
    boxes, keep = _clip_boxes(boxes, w, h)
    if masks is not None:
        masks = np.asarray(masks, bool).reshape(-1, h, w)
        has_mask = has_mask & masks.reshape(len(masks), h * w).any(axis=1)   # an outline with no pixel is no outline
        masks = masks[keep]
    return {"image": image, "boxes": boxes[keep], "masks": masks, "has_mask": has_mask[keep], "name": name}


# ----------------------------------------------------------------------------------------------
# records

@dataclass
class Record:
    """One labelled image, not yet read. ``load()`` gives the sample."""

    name: str
    image_path: Path
    source: Path                        # the annotation file (or mask file), named in errors
    fmt: str                            # "coco" | "labelme" | "masks"
    shapes: list = field(default_factory=list)   # coco/labelme: [(Detection, has_mask)]
    size: tuple[int, int] | None = None          # (H, W) the annotation file states, checked on load
    image_data: str | None = None                # LabelMe's embedded image (used when the file is missing)
    colour: tuple[int, int, int] | None = None   # masks: object colour, RGB
    tolerance: int = 0
    min_area: int = DEFAULT_MIN_AREA
    merge_gap: int = DEFAULT_MERGE_GAP
    colour_found_in: Path | None = None          # masks: the mask the colour was read from (no --colour)

    def read_pixels(self) -> np.ndarray:
        if self.fmt == "labelme" and not self.image_path.is_file() and self.image_data:
            return _decode_b64_image(self.image_data, self.source)
        return read_image(self.image_path)

    def check(self) -> None:
        """What :meth:`load` would refuse, found from file headers without decoding: an image that is
        missing or cut short, a size other than the annotation states, a mask PNG or RLE of another
        size. PhenoError naming the file; a check the header cannot make is left to :meth:`load`."""
        if self.fmt == "labelme" and not self.image_path.is_file() and self.image_data:
            return                                  # the embedded image: checked when decoded
        _check_file(self.image_path, "image")
        size = imagefiles.stored_size(self.image_path)
        if size is None:
            return
        self._check_size(*size)
        if self.fmt == "masks":
            _check_file(self.source, "mask")
            msize = imagefiles.stored_size(self.source)
            if msize is not None and msize != size:
                raise self._mask_size_error(msize, size)
        for det, has_mask in self.shapes:
            if has_mask:
                self._check_rle(det, *size)

    def _check_size(self, h: int, w: int) -> None:
        if self.size is not None and tuple(self.size) != (h, w):
            hint = ""
            if self.image_path.is_file() and _exif_turned(self.image_path, self.size):
                hint = (" as stored; its EXIF orientation turns it, but phenocli reads pixels as stored, as "
                        "cameras write them: save the image turned, without the orientation tag")
            raise PhenoError(self.source, f"says image '{self.image_path.name}' is {self.size[1]}×{self.size[0]} "
                                          f"but the file is {w}×{h}{hint}")

    def _check_rle(self, det: Detection, h: int, w: int) -> None:
        if det.rle is not None and tuple(det.rle.get("size", (h, w))) != (h, w):
            raise PhenoError(self.source, f"an RLE mask of '{self.image_path.name}' has size "
                                          f"{det.rle.get('size')} but the image is {h}×{w} (H×W)")

    def _mask_size_error(self, mask_hw, image_hw) -> PhenoError:
        return PhenoError(self.source, f"mask is {mask_hw[1]}×{mask_hw[0]} but its image "
                                       f"'{self.image_path.name}' is {image_hw[1]}×{image_hw[0]}")

    def load(self, masks: bool = True, max_short_side: int | None = None) -> dict:
        """The sample (see the module's docstring); ``masks=False`` leaves ``masks`` None (faster).

        ``max_short_side``: an image whose shorter side is longer is scaled down to it first, boxes
        and masks with it, so that a 12-megapixel frame with a hundred outlined objects does not
        take a gigabyte of masks (the detector scales every image down to its own size anyway).
        """
        image = self.read_pixels()
        h, w = image.shape[:2]
        self._check_size(h, w)
        scale = min(1.0, max_short_side / min(h, w)) if max_short_side else 1.0
        nh, nw = (h, w) if scale == 1.0 else (max(1, round(h * scale)), max(1, round(w * scale)))
        if (nh, nw) != (h, w):
            image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA)
        sx, sy = nw / w, nh / h
        if self.fmt == "masks":
            return self._load_mask_png(image, (h, w), masks)
        want_masks = masks
        boxes, masks, has = [], [], []
        for det, has_mask in self.shapes:
            boxes.append((det.x1 * sx, det.y1 * sy, det.x2 * sx, det.y2 * sy))
            has.append(has_mask)
            if not want_masks:
                continue
            if has_mask:
                self._check_rle(det, h, w)
                masks.append(_scaled_mask(det, h, w, nh, nw))
            else:
                masks.append(box_mask(boxes[-1], nh, nw))
        stack = np.array(masks, bool).reshape(-1, nh, nw) if want_masks else None
        return make_sample(self.name, image, boxes, stack, has)

    def _mask_labels(self, hw: tuple[int, int], stored: tuple[int, int]) -> tuple[np.ndarray, list[int]]:
        """The objects of a mask-PNG pair as a label image of size ``hw`` (the image may be scaled
        down from its ``stored`` H, W) and their labels in order (:func:`_component_labels`)."""
        h, w = hw
        raw = read_mask(self.source)
        if raw.shape[:2] != tuple(stored):
            raise self._mask_size_error(raw.shape[:2], stored)
        if (h, w) != tuple(stored):   # nearest: a mask colour must not blend into another
            raw = cv2.resize(raw, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
        colour = self.colour if self.colour is not None else _single_colour(raw, self.source)
        fg = (np.abs(raw.astype(np.int16) - np.array(colour, np.int16)) <= self.tolerance).all(axis=2)
        if self.colour_found_in is not None and (raw.any(axis=2) & ~fg).any():
            # the colour was read from one mask: a mask marked in another is not "no object"
            other = tuple(int(v) for v in raw[raw.any(axis=2) & ~fg][0])
            raise PhenoError(self.source, f"mask has colour {','.join(map(str, other))} besides the "
                                          f"{','.join(map(str, colour))} of {self.colour_found_in.name}: say which "
                                          "one marks the object with --colour R,G,B")
        area_scale = (h * w) / (stored[0] * stored[1])     # sizes in px are the stored image's
        return _component_labels(fg, max(1, round(self.min_area * area_scale)),
                                 round(self.merge_gap * area_scale ** 0.5))

    def _load_mask_png(self, image: np.ndarray, stored: tuple[int, int], masks: bool = True) -> dict:
        """The sample of a mask-PNG pair; ``image`` may be scaled down from its ``stored`` (H, W)."""
        lab, ids = self._mask_labels(image.shape[:2], stored)
        if masks:
            stack = np.array([lab == i for i in ids], bool).reshape(-1, *image.shape[:2])
            boxes = masks_to_boxes(stack)
        else:                                   # one object's mask at a time, for its box
            stack = None
            boxes = np.array([masks_to_boxes((lab == i)[None])[0] for i in ids], np.float32).reshape(-1, 4)
        return make_sample(self.name, image, boxes, stack, np.ones(len(ids), bool))

    def outlined(self):
        """(image, objects): the image as :meth:`load` gives it and an iterator of (k, box, mask) over
        its outlined objects, ``k`` the object's index in the sample, each bool H×W mask made only
        when it is reached. The segmenter's snips need one object's mask at a time, not a stack of
        every object's full-size mask (a gigabyte for a hundred objects on a 12-megapixel image)."""
        image = self.read_pixels()
        h, w = image.shape[:2]
        self._check_size(h, w)
        if self.fmt == "masks":
            lab, ids = self._mask_labels((h, w), (h, w))

            def from_labels():
                for k, i in enumerate(ids):
                    m = lab == i
                    yield k, masks_to_boxes(m[None])[0], m
            return image, from_labels()
        boxes = np.array([(d.x1, d.y1, d.x2, d.y2) for d, _ in self.shapes], np.float32).reshape(-1, 4)
        boxes, keep = _clip_boxes(boxes, w, h)

        def from_shapes():
            for k, j in enumerate(keep):
                det, has_mask = self.shapes[j]
                if not has_mask:
                    continue
                self._check_rle(det, h, w)
                m = instance_mask(det, h, w)
                if m.any():                 # an outline with no pixel is no outline
                    yield k, boxes[j], m
        return image, from_shapes()


def components(fg: np.ndarray, min_area: int, merge_gap: int = 0) -> np.ndarray:
    """The objects of bool H×W ``fg`` as bool N×H×W: its 8-connected components, pieces at most
    ``merge_gap`` px apart counted as one object, those of under ``min_area`` px of ``fg`` dropped.
    Each object's mask holds only ``fg`` pixels (the gaps between its pieces stay unmarked)."""
    lab, ids = _component_labels(fg, min_area, merge_gap)
    return np.array([lab == i for i in ids], bool).reshape(-1, *fg.shape)


def _component_labels(fg: np.ndarray, min_area: int, merge_gap: int = 0) -> tuple[np.ndarray, list[int]]:
    """The objects of :func:`components` as one label image (int H×W) and their labels, in order
    (left to right, then top to bottom): each object's mask is ``lab == id``."""
    fg8 = fg.astype(np.uint8)
    grown = fg8
    if merge_gap > 0:
        # growing every piece by half the gap makes pieces within the gap touch
        r = (int(merge_gap) + 1) // 2
        grown = cv2.dilate(fg8, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
    lab = np.where(fg, lab, 0)
    areas = np.bincount(lab.ravel(), minlength=n)
    keep = [i for i in range(1, n) if areas[i] >= min_area]
    # order left to right, so instance order is stable and readable: the first column and row of
    # each object's own pixels (not of its grown piece)
    firsts = {}
    for i in keep:
        x, y, w, h = stats[i, :4]
        sub = lab[y:y + h, x:x + w] == i
        firsts[i] = (int(x + np.argmax(sub.any(axis=0))), int(y + np.argmax(sub.any(axis=1))))
    return lab, sorted(keep, key=lambda i: firsts[i])


def _single_colour(raw: np.ndarray, path: Path) -> tuple[int, int, int]:
    colours = np.unique(raw.reshape(-1, 3), axis=0)
    colours = [tuple(int(v) for v in c) for c in colours if c.any()]
    if len(colours) == 1:
        return colours[0]
    if not colours:
        return (255, 255, 255)   # an all-black mask: no objects, whatever the colour
    shown = ", ".join(",".join(map(str, c)) for c in colours[:6])
    raise PhenoError(path, f"mask has {len(colours)} colours ({shown}): say which one marks the object "
                           "with --colour R,G,B")


# ----------------------------------------------------------------------------------------------
# finding data sets

@dataclass
class DataSet:
    """What :func:`find_records` found: the records and where they came from."""

    root: Path
    records: list[Record]
    sources: list[dict]          # [{"path", "format", "images", "objects"}]: one per annotation source
    notes: list[str]             # things skipped, for the user
    classes: Counter = field(default_factory=Counter)   # class name -> objects (COCO categories, LabelMe labels)

    def summary(self) -> str:
        parts = [f"{s['path']} ({s['format']}, {s['images']} images"
                 + (f", {s['objects']} objects)" if s["objects"] is not None else ")") for s in self.sources]
        return "; ".join(parts)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise PhenoError(path, f"cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise PhenoError(path, f"not valid JSON: {exc.msg} at line {exc.lineno}") from None


def json_kind(data) -> str | None:
    if isinstance(data, dict) and isinstance(data.get("images"), list) and isinstance(data.get("annotations"), list):
        return "coco"
    if isinstance(data, dict) and isinstance(data.get("shapes"), list):
        return "labelme"
    return None


NOT_LABELS = "is neither COCO (needs 'images' and 'annotations' lists) nor LabelMe (needs a 'shapes' list)"


def _name(root: Path, image_path: Path, fallback: str) -> str:
    try:
        rel = image_path.resolve().relative_to(root.resolve())
        return rel.with_suffix("").as_posix()
    except ValueError:
        return fallback


def _stated_size(height, width, path: Path, what: str) -> tuple[int, int] | None:
    """(H, W) px as an annotation file states them; None for 0, what some exporters write for "not
    known" (LabelMe's 0, a COCO export's 0 × 0). PhenoError naming ``path`` for anything but whole
    numbers >= 0."""
    try:
        size = (int(height), int(width))
    except (TypeError, ValueError):
        size = (-1, -1)
    if min(size) < 0:
        raise PhenoError(path, f"{what} must be whole numbers >= 0, got {width!r} × {height!r}")
    return size if min(size) > 0 else None


@dataclass
class _Tally:
    """What the readers saw of one ``--data`` folder, for the checks and notes after reading it."""

    classes: Counter = field(default_factory=Counter)       # class name -> objects labelled with it
    bare_labelme: int = 0                                   # LabelMe files with no shape kept ...
    labelme_files: int = 0
    other_labels: Counter = field(default_factory=Counter)  # ... and the labels their shapes had instead
    left_out: Counter = field(default_factory=Counter)      # objects of classes --label does not take
    crowd: int = 0                                          # crowd annotations of the class, skipped


def _coco_records(path: Path, data: dict, root: Path, label: str | None, notes: list[str],
                  crowd_objects: bool = False, tally: _Tally | None = None) -> list[Record]:
    images = data["images"]
    cats = {c.get("id"): str(c.get("name")) for c in data.get("categories", []) if isinstance(c, dict)}
    keep_cats = None
    if label is not None:
        keep_cats = {i for i, n in cats.items() if label_matches(n, label)}
        if not keep_cats:
            raise PhenoError(path, f"has no category '{label}' (it has: {', '.join(sorted(cats.values())) or 'none'})")
    by_id: dict = {}
    for im in images:
        if not isinstance(im, dict) or "id" not in im or "file_name" not in im:
            raise PhenoError(path, "an image entry lacks 'id' or 'file_name'")
        if im["id"] in by_id:
            raise PhenoError(path, f"lists image id {im['id']!r} twice ({by_id[im['id']]['file_name']!r} and "
                                   f"{im['file_name']!r}): an annotation could not say which it belongs to")
        by_id[im["id"]] = im
    # where are the images? file_name is relative to the data folder; CVAT puts them in images/ and
    # Datumaro (CVAT's COCO export) in images/SUBSET/ beside annotations/instances_SUBSET.json
    folder = path.parent.parent if path.parent.name in ("truth", "annotations") else path.parent
    subset = path.stem[len("instances_"):] if path.stem.startswith("instances_") else None
    bases = list(dict.fromkeys([folder, path.parent, folder / "images", path.parent / "images"]
                               + ([folder / "images" / subset] if subset else [])))
    probe = [str(im["file_name"]).replace("\\", "/") for im in images[:20]]
    hits = [sum((b / f).is_file() for f in probe) for b in bases]
    base = bases[int(np.argmax(hits))] if images else folder
    if images and max(hits) == 0:
        raise PhenoError(path, f"lists image '{probe[0]}' which is not in {folder} "
                               "(nor beside the JSON, nor in images/)")
    sizes: dict = {}
    for i, im in by_id.items():
        if "height" in im and "width" in im:
            size = _stated_size(im["height"], im["width"], path, f"image {im['id']!r}: width and height")
            if size is not None:
                sizes[i] = size
    shapes: dict = {i: [] for i in by_id}
    crowd = empty = outside = 0
    for k, ann in enumerate(data["annotations"]):
        iid = ann.get("image_id") if isinstance(ann, dict) else None
        if not isinstance(iid, (int, str)) or iid not in by_id:
            raise PhenoError(path, f"annotation {ann.get('id', k) if isinstance(ann, dict) else k} refers to an "
                                   "image_id that is not listed")
        if keep_cats is not None and ann.get("category_id") not in keep_cats:
            if tally is not None:
                tally.left_out[cats.get(ann.get("category_id"), f"category id {ann.get('category_id')}")] += 1
            continue
        if tally is not None:
            cid = ann.get("category_id")
            tally.classes[cats.get(cid, f"category id {cid}")] += 1
        ann_id = ann.get("id", k)
        if ann.get("iscrowd", 0) and not crowd_objects:
            crowd += 1
            continue
        bbox = ann.get("bbox")
        if not (isinstance(bbox, list) and len(bbox) == 4):
            raise PhenoError(path, f"annotation {ann_id} has no 4-number bbox")
        x, y, w, h = (_number(v, "bbox", path, ann_id) for v in bbox)
        if w <= 0 or h <= 0:
            empty += 1
            continue
        size = sizes.get(ann["image_id"])
        if size is not None and (x >= size[1] or y >= size[0] or x + w <= 0 or y + h <= 0):
            outside += 1
            continue
        seg = ann.get("segmentation")
        polys = rle = None
        if isinstance(seg, list) and seg:
            if any(isinstance(p, dict) for p in seg):
                raise PhenoError(path, f"annotation {ann_id}: its segmentation is a list of RLE masks; give one "
                                       "RLE dict ({{'size', 'counts'}}) or polygons")
            if not all(isinstance(p, list) and len(p) % 2 == 0 for p in seg):
                raise PhenoError(path, f"annotation {ann_id}: each polygon needs an even number of coordinates")
            if not all(len(p) >= 6 and not any(isinstance(v, list) for v in p) for p in seg):
                raise PhenoError(path, f"annotation {ann_id}: each polygon needs at least 3 points, as a flat "
                                       "list x1, y1, x2, y2, x3, y3, …")
            polys = [[_number(v, "segmentation", path, ann_id) for v in p] for p in seg]
        elif isinstance(seg, dict) and "counts" in seg:
            _check_rle(seg, path, ann_id)
            rle = seg
        try:
            det_id = int(ann_id)
        except (TypeError, ValueError):
            det_id = k
        det = Detection(det_id, x, y, x + w, y + h, 1.0, polys, rle)
        shapes[ann["image_id"]].append((det, det.has_mask))
    if crowd:
        if tally is not None:
            tally.crowd += crowd
        notes.append(f"{path}: {crowd} crowd annotation(s) skipped (CVAT's COCO export marks every mask "
                     "as crowd: --crowd reads them as objects)")
    if empty:
        notes.append(f"{path}: {empty} annotation(s) with a bbox of zero width or height skipped")
    if outside:
        notes.append(f"{path}: {outside} annotation(s) whose bbox lies wholly outside its image skipped")
    bare = sum(not v for v in shapes.values())
    if bare:
        # CVAT and others list every frame of a task: an unlabelled one trains as "no object here"
        notes.append(f"{path}: {bare} of its {len(shapes)} image(s) have no annotation{'' if label is None else f' of {label!r}'}"
                     " and train as showing none (background); leave out any that were simply not labelled")
    out = []
    for i, im in by_id.items():
        fn = str(im["file_name"]).replace("\\", "/")
        ip = base / fn
        if not ip.is_file():
            raise PhenoError(path, f"lists image '{fn}' which does not exist ({ip})")
        size = sizes.get(i)
        out.append(Record(_name(root, ip, f"{path.stem}/{Path(fn).stem}"), ip, path, "coco", shapes[i], size))
    return out


def _labelme_record(path: Path, data: dict, root: Path, label: str | None, notes: list[str],
                    tally: _Tally | None = None) -> Record | None:
    ip_text = str(data.get("imagePath") or "").replace("\\", "/")
    ip = path.parent / ip_text if ip_text else None
    if ip is None or not ip.is_file():
        beside = [path.with_suffix(e) for e in IMAGE_EXTS + tuple(e.upper() for e in IMAGE_EXTS)]
        found = [p for p in beside if p.is_file()]
        if found:
            ip = found[0]
        elif not data.get("imageData"):
            raise PhenoError(path, f"its image '{ip_text or path.stem}' does not exist"
                                   + (f" ({ip})" if ip is not None else ""))
        elif ip is None:
            ip = path.with_suffix(".png")
    groups: dict = {}
    skipped: dict[str, int] = {}
    few: dict[str, int] = {}          # polygons of under 3 points, rectangles of under 2
    others: Counter = Counter()
    for k, s in enumerate(data["shapes"]):
        if not isinstance(s, dict):
            raise PhenoError(path, f"shape {k} is not an object")
        if label is not None and not label_matches(s.get("label"), label):
            others[str(s.get("label"))] += 1
            if tally is not None:
                tally.left_out[str(s.get("label"))] += 1
            continue
        kind = s.get("shape_type") or "polygon"
        try:
            pts = np.asarray(s.get("points", []), float).reshape(-1, 2)
        except (TypeError, ValueError):
            raise PhenoError(path, f"shape {k} ('{s.get('label')}') has points that are not [x, y] pairs") from None
        if kind not in ("polygon", "rectangle"):
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        if (kind == "polygon" and len(pts) < 3) or (kind == "rectangle" and len(pts) < 2):
            few[kind] = few.get(kind, 0) + 1
            continue
        gid = s.get("group_id")
        key = (s.get("label"), gid) if gid is not None else ("#", k)
        if key not in groups and tally is not None:
            tally.classes[str(s.get("label"))] += 1
        groups.setdefault(key, []).append((kind, pts))
    for kind, n in skipped.items():
        notes.append(f"{path}: {n} '{kind}' shape(s) skipped (only polygons and rectangles are read)")
    for kind, n in few.items():
        notes.append(f"{path}: {n} {kind}(s) skipped: a {kind} needs at least {3 if kind == 'polygon' else 2} "
                     "points")
    shapes = []
    for k, parts in enumerate(groups.values()):
        polys = [p.ravel().tolist() for kind, p in parts if kind == "polygon"]
        rects = [p for kind, p in parts if kind == "rectangle"]
        # points are pixel edges, as for COCO (pixel (i, j) spans [i, i+1) × [j, j+1)): the box is
        # the points' extent, and a polygon's mask the pixels whose centres it holds
        allpts = np.concatenate([p for kind, p in parts if kind == "polygon"] if polys else rects)
        x1, y1 = allpts.min(0)
        x2, y2 = allpts.max(0)
        shapes.append((Detection(k, float(x1), float(y1), float(x2), float(y2), 1.0, polys or None), bool(polys)))
    if tally is not None:
        tally.labelme_files += 1
        if not shapes:
            tally.bare_labelme += 1
            tally.other_labels.update(others)
    size = None
    if data.get("imageHeight") and data.get("imageWidth"):
        size = _stated_size(data["imageHeight"], data["imageWidth"], path, "imageWidth and imageHeight")
    return Record(_name(root, ip, path.stem), ip, path, "labelme", shapes, size,
                  image_data=data.get("imageData") if not ip.is_file() else None)


def _image_in(folder: Path, stem: str) -> Path | None:
    for p in sorted(folder.iterdir()):
        if p.stem == stem and p.suffix.lower() in IMAGE_EXTS and p.is_file():
            return p
    return None


MASK_LAYOUTS = (("images", "masks"), ("JPEGImages", "SegmentationClass"))


def _mask_layout(folder: Path) -> tuple[Path, Path] | None:
    for im, mk in MASK_LAYOUTS:
        if (folder / im).is_dir() and (folder / mk).is_dir():
            return folder / im, folder / mk
    return None


def _mask_records(images: Path, masks: Path, root: Path, colour, tolerance, min_area, merge_gap,
                  notes) -> list[Record]:
    by_stem: dict[str, Path] = {}
    for p in sorted(images.iterdir()):
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."):
            by_stem.setdefault(p.stem, p)
    mask_files = [m for m in sorted(masks.iterdir())
                  if m.is_file() and not m.name.startswith(".") and m.suffix.lower() in IMAGE_EXTS]
    found_in = None
    for m in mask_files[:20] if colour is None else []:   # find it (or refuse to guess) now, not mid-training
        raw = read_mask(m)
        if raw.any():
            colour, found_in = _single_colour(raw, m), m
            break
    out = []
    used = set()
    for m in mask_files:
        ip = by_stem.get(m.stem)
        if ip is None:
            raise PhenoError(m, f"mask has no image {images.name}/{m.stem}.jpg|png in {images}")
        used.add(m.stem)
        out.append(Record(_name(root, ip, m.stem), ip, m, "masks", colour=colour, tolerance=tolerance,
                          min_area=min_area, merge_gap=merge_gap, colour_found_in=found_in))
    unlabelled = len(set(by_stem) - used)
    if unlabelled:
        notes.append(f"{images}: {unlabelled} image(s) without a mask skipped")
    return out


def _coco_candidates(folder: Path) -> list[Path]:
    for p in (folder / "truth" / "coco.json", folder / "annotations.json"):
        if p.is_file():
            return [p]
    ann = folder / "annotations"
    if ann.is_dir():
        found = sorted(p for p in ann.glob("*.json") if not p.name.startswith("."))
        if found:
            return found
    return []


def _scan(folder: Path, root: Path, depth: int, opts: dict, found: list, notes: list, unknown: list) -> None:
    """Add the data sets of ``folder`` (or, if it holds none, of its sub-folders) to ``found``."""
    layout = _mask_layout(folder)
    if layout is not None:
        recs = _mask_records(*layout, root, opts["colour"], opts["tolerance"], opts["min_area"],
                             opts["merge_gap"], notes)
        found.append((layout[1], "mask PNGs", recs))
        beside = _coco_candidates(folder) or sorted(p for p in folder.glob("*.json") if not p.name.startswith("."))
        if beside:
            notes.append(f"{folder}: read as {layout[0].name}/ + {layout[1].name}/; {beside[0].name}"
                         f"{f' and {len(beside) - 1} other JSON file(s)' if len(beside) > 1 else ''} beside them "
                         "not read (give the JSON as --data to train on it instead)")
        return
    jsons = _coco_candidates(folder) or sorted(p for p in folder.glob("*.json") if not p.name.startswith("."))
    labelme = []
    any_here = False
    for p in jsons:
        data = _read_json(p)
        kind = json_kind(data)
        if kind == "coco":
            found.append((p, "COCO", _coco_records(p, data, root, opts["label"], notes, opts["crowd"],
                                                   opts["tally"])))
            any_here = True
        elif kind == "labelme":
            labelme.append(_labelme_record(p, data, root, opts["label"], notes, opts["tally"]))
            any_here = True
        else:
            unknown.append(p)
    if labelme:
        found.append((folder, "LabelMe", labelme))
    if any_here or depth >= MAX_DEPTH:
        return
    for sub in sorted(p for p in folder.iterdir() if p.is_dir() and not p.name.startswith((".", "__"))):
        _scan(sub, root, depth + 1, opts, found, notes, unknown)


def parse_colour(text: str | tuple | list | None) -> tuple[int, int, int] | None:
    """'128,0,0' (or a 3-sequence) to an RGB tuple. PhenoError for anything else."""
    if text is None:
        return None
    try:
        parts = [int(v) for v in (text.replace(" ", "").split(",") if isinstance(text, str) else text)]
    except (TypeError, ValueError):
        parts = []
    if len(parts) != 3 or not all(0 <= v <= 255 for v in parts):
        raise PhenoError(None, f"colour must be R,G,B with values 0..255, got {text!r}")
    return tuple(parts)


def find_records(data: str | Path | list, *, label: str | None = None, colour=None, tolerance: int = 0,
                 min_area: int = DEFAULT_MIN_AREA, merge_gap: int = DEFAULT_MERGE_GAP, crowd: bool = False) -> DataSet:
    """Find every labelled image under ``data`` (a folder, an annotation file, or a list of them).

    Raises PhenoError for a missing or empty folder, a JSON that is neither COCO nor LabelMe, an
    image that an annotation names and that does not exist, and when nothing labelled is found.
    """
    if isinstance(data, (list, tuple)):
        parts = [find_records(d, label=label, colour=colour, tolerance=tolerance, min_area=min_area,
                              merge_gap=merge_gap, crowd=crowd) for d in data]
        if not parts:
            raise PhenoError(None, "no data folder given")
        if len(parts) > 1:   # names are relative to each part's folder: say which folder
            for p, prefix in zip(parts, _distinct_prefixes([p.root for p in parts])):
                for r in p.records:
                    r.name = f"{prefix}/{r.name}"
        ds = DataSet(parts[0].root, [r for p in parts for r in p.records],
                     [s for p in parts for s in p.sources], [n for p in parts for n in p.notes],
                     sum((p.classes for p in parts), Counter()))
        if label is None:   # one class across all the folders too, not only within each
            _check_one_class(ds.classes, ", ".join(str(p.root) for p in parts))
        _check_unique(ds.records)
        return ds
    root = Path(data)
    if int(merge_gap) < 0:
        raise PhenoError(None, f"merge gap must be >= 0 px, got {merge_gap!r}")
    tally = _Tally()
    opts = {"label": label, "colour": parse_colour(colour), "tolerance": int(tolerance), "min_area": int(min_area),
            "merge_gap": int(merge_gap), "crowd": bool(crowd), "tally": tally}
    found: list = []
    notes: list[str] = []
    unknown: list[Path] = []
    if root.is_file():
        d = _read_json(root) if root.suffix.lower() == ".json" else None
        kind = json_kind(d)
        if kind is None:
            raise PhenoError(root, NOT_LABELS if d is not None else
                             "is not a label file: give a COCO or LabelMe JSON, or a folder")
        base = root.parent.parent if root.parent.name in ("truth", "annotations") else root.parent
        if kind == "coco":
            found.append((root, "COCO", _coco_records(root, d, base, label, notes, opts["crowd"], tally)))
        else:
            found.append((root, "LabelMe", [_labelme_record(root, d, base, label, notes, tally)]))
    elif root.is_dir():
        if not any(p for p in root.iterdir() if not p.name.startswith(".")):
            raise PhenoError(root, "folder is empty: no labelled images")
        _scan(root, root, 0, opts, found, notes, unknown)
    else:
        raise PhenoError(root, "data folder does not exist")
    if not found:
        if unknown:
            raise PhenoError(unknown[0], NOT_LABELS)
        raise PhenoError(root, "no labelled images found: expected COCO JSON (truth/coco.json, annotations.json, "
                               "*.json), LabelMe JSON beside the images, or images/ + masks/ folders")
    for p in unknown:
        notes.append(f"{p}: {NOT_LABELS}; skipped")
    records = [r for _, _, recs in found for r in recs]
    if not records:
        raise PhenoError(found[0][0], "holds no images")
    if label is not None and all(r.fmt == "masks" for r in records):
        raise PhenoError(found[0][0], f"mask PNGs have no labels for --label {label!r}: they mark the object by "
                                      "its colour (--colour R,G,B)")
    if label is not None and not any(r.shapes for r in records if r.fmt != "masks"):
        raise PhenoError(found[0][0], f"no object is labelled '{label}'" + (
            f" but crowd annotations ({tally.crowd}): CVAT's COCO export marks every mask as crowd, and --crowd "
            "reads them as objects" if tally.crowd else ""))
    if label is not None and tally.left_out:
        taken = ", ".join(f"'{n}' ({c})" for n, c in tally.left_out.most_common(6))
        notes.append(f"{root}: objects labelled otherwise than '{label}' are background in the images they are "
                     f"in: {taken}" + (", …" if len(tally.left_out) > 6 else "")
                     + " (if some are the same class spelt otherwise, give a --label pattern that takes them)")
    if label is None:
        _check_one_class(tally.classes, root)
    if tally.bare_labelme:
        if label is None:
            notes.append(f"{root}: {tally.bare_labelme} of its {tally.labelme_files} LabelMe file(s) have no "
                         "polygon or rectangle and train as showing none (background); leave out any that "
                         "were simply not labelled")
        else:
            instead = ", ".join(f"'{n}' ({c})" for n, c in tally.other_labels.most_common(4))
            notes.append(f"{root}: {tally.bare_labelme} of its {tally.labelme_files} LabelMe file(s) have no shape "
                         f"labelled '{label}' and train as showing none (background)"
                         + (f"; their shapes are labelled {instead}" if instead else ""))
    _check_unique(records)
    sources = [{"path": str(p), "format": f, "images": len(recs),
                "objects": None if f == "mask PNGs" else sum(len(r.shapes) for r in recs)} for p, f, recs in found]
    return DataSet(root, records, sources, notes, tally.classes)


def _check_one_class(classes: Counter, where) -> None:
    """PhenoError when the labels name more than one class: every object trains as the one class,
    so leaves or panicles labelled beside the stalks would become stalks."""
    if len(classes) > 1:
        named = ", ".join(f"'{n}' ({c})" for n, c in classes.most_common(6))
        more = f" and {len(classes) - 6} more" if len(classes) > 6 else ""
        raise PhenoError(where, f"labels objects of {len(classes)} classes ({named}{more}), which would all "
                                "train as one: give --label NAME, or a pattern such as 'stalk*' for several names")


def _distinct_prefixes(roots: list[Path]) -> list[str]:
    """Each folder's name, with as many of its parent folders as it takes to tell it from the others
    (site1/seed_1 and site2/seed_1 are not both 'seed_1'). A folder given twice keeps one name, and
    its images are then refused as listed twice."""
    full = [r.resolve().parts for r in roots]
    out = []
    for i, parts in enumerate(full):
        k = 1
        while k < len(parts) and any(o != parts and o[-k:] == parts[-k:] for o in full):
            k += 1
        out.append("/".join(parts[-k:]))
    return out


def _check_unique(records: list[Record]) -> None:
    seen: dict[str, Record] = {}
    for r in records:
        if r.name in seen:
            raise PhenoError(r.source, f"lists image '{r.name}' that {seen[r.name].source} lists too")
        seen[r.name] = r


def _check_file(path: Path, what: str) -> None:
    """PhenoError for a file that is missing, unreadable or cut short (a JPEG or PNG without its end)."""
    try:
        if path.stat().st_size == 0:
            raise PhenoError(path, f"{what} is empty")
        complete = imagefiles.path_is_complete(path)
    except FileNotFoundError:
        raise PhenoError(path, f"{what} does not exist") from None
    except OSError as e:
        raise PhenoError(path, f"cannot read {what}: {e.strerror or e}") from None
    if not complete:
        with path.open("rb") as fh:
            fmt = "JPEG" if fh.read(2) == b"\xff\xd8" else "PNG"
        raise PhenoError(path, f"{what} is cut short (a truncated {fmt})")


def check_records(records: list[Record], progress: bool = False) -> None:
    """:meth:`Record.check` on every record, so that a bad label stops a training run before its
    first epoch rather than hours into it. PhenoError naming the first bad file."""
    from tqdm import tqdm

    for r in tqdm(records, desc="checking labels", unit="image", disable=not progress, leave=False):
        if hasattr(r, "check"):
            r.check()


def load_samples(data, **kw) -> list[dict]:
    """Every sample under ``data``, read into memory (see :func:`find_records` for the options)."""
    return [r.load() for r in find_records(data, **kw).records]


# ----------------------------------------------------------------------------------------------
# train / validation split

def _name_of(item) -> str:
    if isinstance(item, str):
        return item
    if isinstance(item, dict):
        return item["name"]
    return item.name


def name_fraction(name: str, seed: int) -> float:
    """A number in [0, 1) fixed by the name and the seed (sha256): the same on every machine and run."""
    h = hashlib.sha256(f"{seed}\0{name}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2.0 ** 64


def split(items: list, val_fraction: float, seed: int = 0) -> tuple[list, list]:
    """Split names, records or samples into (train, val) by a hash of each name.

    An item's side depends on its name and the seed only, so adding images never moves others
    between train and validation. With ``val_fraction > 0`` and at least two items, validation gets
    at least one and training keeps at least one. Order within each side is kept.
    """
    if not 0.0 <= val_fraction < 1.0:
        raise PhenoError(None, f"val_fraction must be in [0, 1), got {val_fraction!r}")
    u = [name_fraction(_name_of(it), seed) for it in items]
    is_val = [x < val_fraction for x in u]
    if val_fraction > 0 and len(items) >= 2:
        if not any(is_val):
            is_val[int(np.argmin(u))] = True
        if all(is_val):
            is_val[int(np.argmax(u))] = False
    return [it for it, v in zip(items, is_val) if not v], [it for it, v in zip(items, is_val) if v]


# ----------------------------------------------------------------------------------------------
# snips: box crops for the segmenter

def snip_window(box, pad: int, width: int, height: int) -> tuple[int, int, int, int]:
    """Integer crop window x0 y0 x1 y1 (x1/y1 exclusive): the box grown by ``pad`` px, inside the image."""
    x1, y1, x2, y2 = (float(v) for v in box)
    return (max(0, int(np.floor(x1)) - pad), max(0, int(np.floor(y1)) - pad),
            min(width, int(np.ceil(x2)) + pad), min(height, int(np.ceil(y2)) + pad))


def cut_snip(image: np.ndarray, box, pad: int = 4, mask: np.ndarray | None = None) -> dict:
    """The snip of ``box`` (grown by ``pad``): dict(image, mask (or None), window)."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = snip_window(box, pad, w, h)
    return {"image": image[y0:y1, x0:x1].copy(), "mask": None if mask is None else mask[y0:y1, x0:x1].copy(),
            "window": (x0, y0, x1, y1)}


def outlined_objects(item) -> tuple[str, np.ndarray, object]:
    """(name, image, iterator of (k, box, bool H×W mask)) of a sample dict or a :class:`Record`:
    the objects that have an outline, a Record's masks made one at a time (:meth:`Record.outlined`)."""
    if hasattr(item, "outlined"):
        image, objects = item.outlined()
        return item.name, image, objects
    return item["name"], item["image"], ((k, item["boxes"][k], item["masks"][k])
                                         for k in np.flatnonzero(item["has_mask"]))


def snips_of(item, pad: int = 4) -> list[dict]:
    """A snip per object of a sample (or :class:`Record`) that has an outline, each with that
    object's own mask (other objects in the snip are background: the segmenter learns to find the
    stalk its box is about)."""
    name, image, objects = outlined_objects(item)
    out = []
    for k, box, mask in objects:
        s = cut_snip(image, box, pad, mask)
        if s["image"].shape[0] >= 2 and s["image"].shape[1] >= 2:
            s["name"] = f"{name}#{k}"
            out.append(s)
    return out


def resize_snip(image: np.ndarray, mask: np.ndarray | None, height: int | None = None,
                max_width: int | None = None, max_side: int = MAX_SNIP_SIDE):
    """A snip resized by :func:`snip_scale` (aspect kept): (image, mask or None)."""
    h, w = image.shape[:2]
    s = snip_scale(h, w, height, max_width, max_side)
    nh, nw = max(1, round(h * s)), max(1, round(w * s))
    if (nh, nw) == (h, w):
        return image, mask
    img = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    if mask is None:
        return img, None
    return img, cv2.resize(mask.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT).astype(bool)


# ----------------------------------------------------------------------------------------------
# torch data sets

def epoch_rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    """The augmentation generator of one item in one epoch: the same whether or not training was resumed."""
    return np.random.default_rng([int(seed), int(epoch), int(index)])


class DetectionDataset:
    """Records (or samples) as (image float 3×H×W on 0..1, {'boxes' N×4, 'labels' N}) for a
    torchvision detector, augmented with ``augment(sample, rng)`` when given. Labels are 1 (stalk),
    or with ``lean`` the lean classes of :mod:`phenocli.models.lean` read from each instance's
    mask *after* augmentation (a mirror swaps the diagonals); an instance without a mask is upright.
    Call :meth:`set_epoch` before each epoch so every epoch draws new, reproducible augmentations."""

    def __init__(self, items: list, augment=None, seed: int = 0, lean: bool = False,
                 max_short_side: int | None = None):
        self.items = list(items)
        self.augment = augment
        self.seed = seed
        self.lean = bool(lean)
        self.max_short_side = max_short_side    # records: larger images scaled down as read (Record.load)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def sample(self, i: int) -> dict:
        it = self.items[i]
        if hasattr(it, "load"):
            s = it.load(masks=self.lean, max_short_side=self.max_short_side)
        else:
            s = dict(it) if self.lean else dict(it, masks=None)
        if self.augment is not None:
            s = self.augment(s, epoch_rng(self.seed, self.epoch, i))
        return s

    def labels(self, s: dict) -> np.ndarray:
        """The class of each instance of sample ``s`` (int64 N)."""
        n = len(s["boxes"])
        if not self.lean:
            return np.ones(n, np.int64)
        masks, has = s.get("masks"), s.get("has_mask")
        if masks is None:
            return np.full(n, LABEL_OF_LEAN[UPRIGHT], np.int64)
        has = np.ones(n, bool) if has is None else np.asarray(has, bool)
        return np.array([LABEL_OF_LEAN[lean_of_mask(masks[k]) if has[k] else UPRIGHT] for k in range(n)], np.int64)

    def __getitem__(self, i: int):
        import torch

        s = self.sample(i)
        image = torch.from_numpy(np.ascontiguousarray(s["image"])).permute(2, 0, 1).float().div_(255.0)
        boxes = torch.as_tensor(np.asarray(s["boxes"], np.float32).reshape(-1, 4))
        return image, {"boxes": boxes, "labels": torch.from_numpy(self.labels(s))}


def detection_collate(batch):
    return tuple(zip(*batch))


class SnipDataset:
    """Snips of every outlined object for the segmenter: (image float 3×h×w on 0..1, mask float 1×h×w).

    Each object's neighbourhood (its box grown by ``pad`` plus room for jitter) is cut once and
    kept in memory; each epoch cuts the snip from it with the box jittered by ``augment.jitter_box``
    (when ``augment`` is given), applies ``augment`` (scale jitter, flip, brightness/contrast/gamma,
    blur), and resizes it by :func:`snip_scale` (default: kept at its own size).
    """

    def __init__(self, items: list, pad: int = 4, height: int | None = None, max_width: int | None = None,
                 augment=None, seed: int = 0, progress: bool = False):
        from tqdm import tqdm

        self.pad, self.height, self.max_width = int(pad), height, max_width
        self.augment, self.seed, self.epoch = augment, seed, 0
        jit = getattr(augment, "box_jitter", 0.0) if augment is not None else 0.0
        self.items: list[dict] = []
        self.images = 0
        for it in tqdm(items, desc="cutting snips", unit="image", disable=not progress, leave=False):
            name, image, objects = outlined_objects(it)
            self.images += 1
            h, w = image.shape[:2]
            for k, box, mask in objects:
                bw, bh = box[2] - box[0], box[3] - box[1]
                margin = self.pad + int(np.ceil(jit * max(bw, bh))) + 2
                x0, y0, x1, y1 = snip_window(box, margin, w, h)
                self.items.append({"image": image[y0:y1, x0:x1].copy(), "mask": mask[y0:y1, x0:x1].copy(),
                                   "box": np.asarray(box, np.float64) - (x0, y0, x0, y0), "name": f"{name}#{k}"})

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.items)

    def snip(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Snip i of this epoch at the training size: (uint8 h×w×3, bool h×w)."""
        it = self.items[i]
        box = it["box"]
        rng = epoch_rng(self.seed, self.epoch, i) if self.augment is not None else None
        if rng is not None and hasattr(self.augment, "jitter_box"):
            box = self.augment.jitter_box(box, rng)
        s = cut_snip(it["image"], box, self.pad, it["mask"])
        if rng is not None and s["image"].shape[0] >= 2 and s["image"].shape[1] >= 2:
            h, w = s["image"].shape[:2]
            aug = self.augment({"image": s["image"], "boxes": np.array([[0, 0, w, h]], np.float32),
                                "masks": s["mask"][None], "has_mask": np.ones(1, bool)}, rng)
            s["image"], s["mask"] = aug["image"], aug["masks"][0]
        return resize_snip(s["image"], s["mask"], self.height, self.max_width)

    def __getitem__(self, i: int):
        import torch

        img, mask = self.snip(i)
        return (torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1).float().div_(255.0),
                torch.from_numpy(np.ascontiguousarray(mask))[None].float())


def snip_collate(batch, multiple: int = 32):
    """Pad a batch of snips to a common size (a multiple of ``multiple``): (images B×3×H×W,
    {'mask' B×1×H×W, 'valid' B×1×H×W}). Images are padded by repeating their edge (as the
    segmenter pads its input itself); ``valid`` is 0 on the padding, which the loss ignores."""
    import torch
    import torch.nn.functional as F

    H = -(-max(im.shape[1] for im, _ in batch) // multiple) * multiple
    W = -(-max(im.shape[2] for im, _ in batch) // multiple) * multiple
    ims, masks, valid = [], [], []
    for im, m in batch:
        pad = (0, W - im.shape[2], 0, H - im.shape[1])
        ims.append(F.pad(im[None], pad, mode="replicate")[0] if any(pad) else im)
        masks.append(F.pad(m, pad))
        valid.append(F.pad(torch.ones_like(m), pad))
    return torch.stack(ims), {"mask": torch.stack(masks), "valid": torch.stack(valid)}
