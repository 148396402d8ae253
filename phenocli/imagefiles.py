"""Image files as the pipeline sees them: pixels as stored (no EXIF rotation), 16-bit scaled by the
bits the camera used, truncated JPEGs refused. Training reads its images the same way, so a model
learns on the pixels it will later be run on."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import FrameError


def jpeg_is_complete(data: bytes) -> bool:
    """False for a JPEG cut short: its last scan (SOS, FF DA) has no end-of-image marker (FF D9) after it.

    OpenCV decodes such a file without an error (libjpeg only prints a warning and greys out the
    rest), so a frame cut short by a full disk or a pulled card would pass for a real one.
    Entropy-coded data cannot hold FF D9, so any after the last scan is the real end.
    """
    return data.rfind(b"\xff\xd9") > data.rfind(b"\xff\xda") >= 0


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_is_complete(read, size: int) -> bool:
    """Whether a PNG reaches its closing IEND chunk, walking its chunks (4-byte length, 4-byte type,
    data, 4-byte CRC) from the signature on. ``read(offset, n)`` gives n bytes at ``offset`` of a
    file of ``size`` bytes, so a file on disk is walked by seeking, not read whole. Bytes some
    writers leave after IEND are allowed."""
    pos = len(PNG_SIGNATURE)
    while pos + 8 <= size:
        head = read(pos, 8)
        length = int.from_bytes(head[:4], "big")
        pos += 12 + length
        if head[4:8] == b"IEND":
            return pos <= size
    return False


def _jpeg_tail_is_complete(tail: bytes) -> bool:
    # the end-of-image marker, with no scan after it (entropy-coded data never holds FF D9)
    return tail.rfind(b"\xff\xd9") > tail.rfind(b"\xff\xda")


def path_is_complete(path: Path) -> bool:
    """False for a JPEG or PNG on disk that is cut short (the checks :func:`read_raw` makes), reading
    only its head and tail (JPEG) or its chunk headers (PNG): cheap enough to check thousands of
    training images before the first epoch. True for any other file, which cannot be told."""
    with open(path, "rb") as fh:
        size = fh.seek(0, 2)
        fh.seek(0)
        head = fh.read(8)
        if head[:2] == b"\xff\xd8":
            fh.seek(max(0, size - 65536))
            return _jpeg_tail_is_complete(fh.read())
        if head == PNG_SIGNATURE:
            def read(at, n):
                fh.seek(at)
                return fh.read(n)
            return png_is_complete(read, size)
    return True


def stored_size(path: Path) -> tuple[int, int] | None:
    """(H, W) in pixels as the file stores them (no EXIF turn), read from its header alone; None when
    the header does not tell (not an image, or a format only OpenCV reads)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
    except Exception:       # PIL's errors for unreadable files vary by format; decoding will say why
        return None
    return int(h), int(w)


def read_raw(path: Path) -> np.ndarray:
    """The image's pixels as stored (8- or 16-bit, 1, 3 or 4 channels); FrameError when unreadable."""
    try:
        data = Path(path).read_bytes()
    except OSError as e:
        raise FrameError(path, f"cannot read image: {e.strerror or e}") from None
    if data[:2] == b"\xff\xd8" and not jpeg_is_complete(data):
        raise FrameError(path, "truncated JPEG (no end-of-image marker after its last scan)")
    if data[:8] == PNG_SIGNATURE and not png_is_complete(lambda at, n: data[at:at + n], len(data)):
        raise FrameError(path, "truncated PNG (no IEND chunk at its end)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if img is None:
        raise FrameError(path, "cannot read image (missing, truncated or not an image)")
    if img.dtype not in (np.uint8, np.uint16):
        raise FrameError(path, f"unsupported pixel type {img.dtype} (expected 8- or 16-bit)")
    return img


def bit_depth(*images: np.ndarray) -> int:
    """Bits used by 16-bit images (10–16: the largest value over all of them), at least 8."""
    top = max(int(im.max()) for im in images)
    return max(8, int(np.ceil(np.log2(top + 1))))


def to_bgr8(img: np.ndarray, bits: int) -> np.ndarray:
    if img.dtype == np.uint16:
        img = (img >> (bits - 8)).astype(np.uint8) if bits > 8 else img.astype(np.uint8)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def read_image(path: Path) -> np.ndarray:
    """An image as 8-bit BGR. 16-bit images (10–16 bits used) are scaled by their bit depth, not cut."""
    img = read_raw(path)
    return to_bgr8(img, bit_depth(img) if img.dtype == np.uint16 else 8)
