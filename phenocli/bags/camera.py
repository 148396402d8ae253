"""One camera's images of a bag as a folder of images: what ``phenocli stems`` reads.

Writes ``OUT/images/NAME.ext`` for each image message of one topic (:func:`.topics.choose_camera`)
in the window and sampling asked for, ``OUT/stamps.csv`` (frame, stamp_ns), ``OUT/failures.csv``
(frame, problem) for images that could not be decoded or are not in colour, and
``OUT/extract.json`` (provenance). Names, payloads and reruns are as for stereo extraction
(:mod:`.extract`): NAME is the header stamp, compressed payloads are written as they are, a file
already there is rewritten only where its bytes differ, a bag unchanged since the last extraction
is not read again, and OUT ends up holding exactly the images this run selects.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import PhenoError
from ..reports import atomic_write_csv, atomic_write_json
from . import images as img_codec
from . import topics as tp
from .extract import (IMAGE_EXTS, ExtractOptions, ExtractResult, begin, check_start, choose_topics, frame_files,
                      has_file, header_stamp_ns, image_bytes, payload_digest, provenance, remove_unselected,
                      replayed, same_source, start_writing, undecodable, unique_name, write_failures,
                      write_if_changed)
from .reader import Bag

IMAGES = "images"


def _unchanged(out: Path, bag_path: Path, opts: ExtractOptions, topic: str | None, last: dict) -> ExtractResult | None:
    """The last extraction's result (``last``: its extract.json) when OUT holds it whole and neither
    the bag, the options, the topic asked for nor phenocli have changed; None when the bag must be
    read again."""
    try:
        if last.get("topic_asked", "-") != topic or not same_source(last, bag_path, opts):
            return None
        present = {f.stem for f in frame_files(out / IMAGES)}
        names = pd.read_csv(out / "stamps.csv", dtype={"frame": str}, keep_default_na=False)["frame"]
        if len(present) != last["result"]["frames"] or set(names) != present:
            return None
        return replayed(last["result"], bag_path, out)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):   # a damaged or hand-edited record
        return None


def first_image_is_colour(bag: Bag, topic: str) -> bool | None:
    """Whether the first image of ``topic`` is in colour; None when there is none or it cannot be decoded."""
    for m in bag.messages([topic]):
        try:
            msg = bag.decode(m)
            arr = img_codec.image_to_array(msg) if m.msgtype == tp.IMAGE else img_codec.compressed_to_array(msg)
        except (PhenoError, img_codec.ImageDecodeError):
            return None
        return img_codec.is_colour(arr)
    return None


def extract_camera(bag_path: Path | str, out: Path | str, opts: ExtractOptions | None = None,
                   topic: str | None = None, log: Callable[[str], None] | None = None) -> ExtractResult:
    """Extract one camera's colour images of a bag into ``out/images/``; return what was written.

    ``topic`` names the image topic (default: :func:`.topics.choose_camera`, which looks at each
    candidate's first image to pass over grey ones); ``opts`` gives the window
    (``start_s``/``end_s``), ``every``, the format of raw images and the progress bar, and its
    stereo and position fields are not used. The result's ``left_topic`` is the camera's topic and
    ``right_topic`` is empty. PhenoError (one line, naming the bag) for a bag that cannot be
    opened, a topic that is not there, bad options, an OUT holding another bag's images or a stereo
    extraction, and a window with no colour image (OUT is then left as it was); an image that
    cannot be decoded or is grey is a row of failures.csv; damage part-way through ends the
    extraction there, with what came before it kept (:attr:`ExtractResult.damage`).
    """
    t_start = time.time()
    opts, out, log, last, before = begin(bag_path, out, opts, log, mode="camera")
    again = _unchanged(out, Path(bag_path), opts, topic, last)
    if again is not None:
        log(f"extract: {again.frames} image(s) of {again.left_topic} in {out / IMAGES}")   # the notes say why
        return again
    start_writing(out, last)
    with Bag(bag_path) as bag:
        info = bag.info
        camera = choose_topics(bag, lambda i: tp.choose_camera(i, topic, lambda t: first_image_is_colour(bag, t)))
        res = ExtractResult(Path(bag_path), out, camera, "")
        check_start(bag, opts)
        res.notes += [n for n in info.notes if not n.startswith("damaged")]
        t0 = info.start_ns or 0
        lo = None if opts.start_s is None else t0 + int(opts.start_s * 1e9)
        hi = None if opts.end_s is None else t0 + int(opts.end_s * 1e9)
        (out / IMAGES).mkdir(parents=True, exist_ok=True)
        kept: list[tuple[str, int]] = []
        used: set[str] = set()
        digests: dict[str, str] = {}
        bar = None
        if opts.progress:
            from tqdm import tqdm
            whole = opts.start_s is None and opts.end_s is None
            bar = tqdm(total=info.topics[camera].count if whole else None, unit="image",
                       desc=f"extract {Path(bag_path).name}", dynamic_ncols=True)
        for m in bag.messages([camera], lo, hi):
            if bar is not None:
                bar.update(1)
            try:
                msg = bag.decode(m)
            except PhenoError as exc:
                res.failures.append(undecodable(m.log_ns, exc))
                continue
            stamp = header_stamp_ns(msg)
            name = unique_name(stamp, m.log_ns, used, res.notes)
            res.pairs += 1
            if (res.pairs - 1) % opts.every:
                res.sampled_out += 1
                continue
            dig, rel = payload_digest(m), f"{IMAGES}/{name}"
            if before.get(rel) == dig and has_file(out / IMAGES, name):
                res.existing += 1          # the message of the file there: nothing to decode
            else:
                try:
                    data, ext = image_bytes(msg, m.msgtype, opts.image_format, colour=True)
                except img_codec.ImageDecodeError as exc:
                    res.failures.append((name, str(exc)))
                    continue
                if write_if_changed(out / IMAGES, name, data, ext):
                    res.written += 1
                else:
                    res.existing += 1
            digests[rel] = dig
            kept.append((name, stamp))
        if bar is not None:
            bar.close()
        res.damage = bag.damage or next((n for n in info.notes if n.startswith("damaged")), None)
        if res.damage:
            res.notes = [n for n in res.notes if res.damage not in n]

    if not kept:     # nothing to run on: what an earlier run extracted (and was run on) stays as it is
        why = f": {res.failures[0][1]}" if res.failures else ""
        lost = "; ".join(([res.damage] if res.damage else []) +
                         ([f"{len(res.failures)} image(s) grey or undecodable"] if res.failures else []))
        raise PhenoError(res.bag, f"no colour images extracted from {camera}{why}" + (f" ({lost})" if lost else ""))
    removed = remove_unselected(out, {n for n, _ in kept}, ((IMAGES, IMAGE_EXTS),))
    if removed:
        res.notes.append(f"removed {removed} image(s) an earlier run wrote that this run does not select")
    kept.sort(key=lambda k: k[1])
    atomic_write_csv(pd.DataFrame({"frame": [n for n, _ in kept],
                                   "stamp_ns": np.array([s for _, s in kept], np.int64)}), out / "stamps.csv")
    write_failures(out, res.failures)
    atomic_write_json(provenance(res, opts, bag_path, info, time.time() - t_start, "camera", digests)
                      | {"topic_asked": topic}, out / "extract.json")
    log(f"extract: {res.frames} image(s) of {camera} in {out / IMAGES} ({res.written} new or changed, "
        f"{res.existing} already there) from {res.pairs} message(s)")
    return res
