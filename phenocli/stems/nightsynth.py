"""Night-time greenhouse tomato images with exact stem masks (procedural, seeded).

The setting is that of tomato main and lateral stem recognition at night under active lighting:
a camera 300-600 mm from a row of tomato plants in a dark greenhouse, lit by its own lights.

* ``"led"``: 2 W LEDs above and below the camera. Light falls off from the top and bottom image
  edges toward the middle; it is dim, so the sensor gain is high (more noise) and the contrast
  is low; the lights sit close to the lens, so shadows are small and soft.
* ``"lamp"``: 15 W lamps facing each other from the left and the right. The image is brighter
  and side-lit (both flanks of a stem lit, one more than the other), specular spots are
  stronger and shadows harder and longer.

Each image holds one main stem (sometimes two), 2-5 lateral stems with compound leaves,
leaflets in front of and behind the stems, a support pole in about half the images, pale
support twine near the stems (the pole and twine are long parallel-edged objects that are not
stems: bait for an edge-pair detector), flash spots, vignetting, cast shadows and sensor noise.
Stems are olive green and their colour is close to the leaves' (G-R only modestly lower).

The scene is painted in 2D with a z-buffer (each pixel remembers the depth of what is drawn
there, so occlusion is exact whatever the drawing order), then shaded in one pass from a
normal map (deferred shading: diffuse + specular from each light, with cast shadows from the
z-buffer). The ground truth is the z-buffer's winner at each pixel: the visible pixels of the
stems after occlusion by leaves, twine and poles.

Sizes: ``PX_PER_MM_AT_300`` pixels per millimetre at 300 mm in a 640-px-wide image, scaled by
300 / distance and by width / 640. A main stem is 10.5-14 mm thick (about 19-25 px at 300 mm,
9-13 px at 600 mm); laterals are about half of that. Random draws are made in millimetres and
image fractions from streams that do not depend on the distance, so one seed gives the same
plant at every distance and under both lightings (only the camera and the leaf filling change).

Pure core :func:`render_night_scene`; file layer :func:`write_night_scenes`.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..atomic import atomic_write_bytes

LIGHTINGS = ("led", "lamp")
DISTANCES_MM = (300, 450, 600)

# Class codes of NightScene.labels (what is visible at each pixel).
LABEL_BACKGROUND, LABEL_LEAF, LABEL_STEM, LABEL_POLE, LABEL_STRING = 0, 1, 2, 3, 4

PX_PER_MM_AT_300 = 1.8       # 640-px-wide image at 300 mm (about 60° across: 355 mm of row); a 12 mm stem is 22 px

# Depths in the z-buffer (larger = nearer the camera). Stems sit at 2; back leaflets between
# the pole and the stems, front leaflets in front of them.
_Z_BG, _Z_POLE_BACK, _Z_LATERAL, _Z_MAIN, _Z_POLE_FRONT = 0.0, 1.0, 2.0, 2.05, 2.08
_Z_BACK_LEAF = (1.05, 1.95)
_Z_FRONT_LEAF = (2.1, 2.9)

_MIN_VISIBLE = {"main": 0.6, "lateral": 0.4}   # front leaflets may hide at most 40 % / 60 % of a stem
_MASK64 = (1 << 64) - 1


@dataclass
class NightScene:
    """One rendered night image and its truth.

    image: (H, W, 3) uint8 BGR. stem_mask: (H, W) bool, the visible stem pixels (main and
    laterals). instances: (kind, (H, W) bool mask) per visible stem, kind "main" or "lateral";
    they are disjoint and their union is stem_mask (a lateral's base inside the main stem
    belongs to the main stem). lighting: "led" or "lamp". distance_mm: camera distance (mm).
    seed: the scene seed. labels: (H, W) uint8 class of the visible surface (LABEL_* codes:
    background, leaf (leaflets and their stalks), stem, pole, string); None only when built by hand.
    """

    image: np.ndarray
    stem_mask: np.ndarray
    instances: list[tuple[str, np.ndarray]]
    lighting: str
    distance_mm: int
    seed: int
    labels: np.ndarray | None = field(default=None, repr=False)


# ----------------------------------------------------------------------------------------------
# small geometry and noise helpers


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _smooth_noise(rng: np.random.Generator, h: int, w: int, cell: float) -> np.ndarray:
    """Smooth zero-mean unit-variance noise (H, W) float32 with features about ``cell`` px wide."""
    gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    n = cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
    return (n - n.mean()) / max(float(n.std()), 1e-6)


def _catmull_rom(ctrl: np.ndarray, per_seg: int) -> np.ndarray:
    """Points (M, 2) of a Catmull-Rom spline through control points (K, 2), ``per_seg`` per span."""
    p = np.vstack([2 * ctrl[0] - ctrl[1], ctrl, 2 * ctrl[-1] - ctrl[-2]])
    t = np.linspace(0.0, 1.0, per_seg, endpoint=False)[:, None]
    out = []
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        out.append(0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                          + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3))
    out.append(ctrl[-1][None])
    return np.vstack(out)


def _bezier(p0, p1, p2, n: int) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * np.asarray(p0) + 2 * (1 - t) * t * np.asarray(p1) + t ** 2 * np.asarray(p2)


@dataclass
class _Tube:
    """A tube rasterised in the bounding box [y0:y0+h, x0:x0+w] of the image."""

    y0: int
    x0: int
    cover: np.ndarray     # (h, w) bool: inside the tube
    t: np.ndarray         # (h, w) signed across coordinate, -1..1 (edge to edge)
    s: np.ndarray         # (h, w) arc-length fraction along the centre line, 0..1
    nx: np.ndarray        # (h, w) unit image-plane normal of the nearest segment (the +t side)
    ny: np.ndarray


def _tube(pts: np.ndarray, radii: np.ndarray, h: int, w: int) -> _Tube | None:
    """Rasterise a tube of varying radius (px) along a polyline (N, 2) of (x, y) pixel centres.

    Each pixel takes the segment nearest in units of the local radius (so tapering is exact);
    returns None when the tube misses the image.
    """
    pts = np.asarray(pts, np.float64)
    radii = np.asarray(radii, np.float64)
    rmax = float(radii.max())
    x0 = max(0, int(math.floor(pts[:, 0].min() - rmax - 1)))
    x1 = min(w, int(math.ceil(pts[:, 0].max() + rmax + 2)))
    y0 = max(0, int(math.floor(pts[:, 1].min() - rmax - 1)))
    y1 = min(h, int(math.ceil(pts[:, 1].max() + rmax + 2)))
    if x0 >= x1 or y0 >= y1:
        return None
    bh, bw = y1 - y0, x1 - x0
    best = np.full((bh, bw), np.inf, np.float32)
    t = np.zeros((bh, bw), np.float32)
    s = np.zeros((bh, bw), np.float32)
    nxm = np.zeros((bh, bw), np.float32)
    nym = np.zeros((bh, bw), np.float32)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)]) / max(float(seg.sum()), 1e-9)
    for k in range(len(pts) - 1):
        (ax, ay), (bx, by) = pts[k], pts[k + 1]
        ra, rb = radii[k], radii[k + 1]
        r = max(ra, rb)
        sx0 = max(x0, int(math.floor(min(ax, bx) - r - 1)))
        sx1 = min(x1, int(math.ceil(max(ax, bx) + r + 2)))
        sy0 = max(y0, int(math.floor(min(ay, by) - r - 1)))
        sy1 = min(y1, int(math.ceil(max(ay, by) + r + 2)))
        if sx0 >= sx1 or sy0 >= sy1:
            continue
        dx, dy = bx - ax, by - ay
        l2 = dx * dx + dy * dy
        if l2 < 1e-12:
            continue
        ln = math.sqrt(l2)
        xx = np.arange(sx0, sx1, dtype=np.float32)[None, :] - ax
        yy = np.arange(sy0, sy1, dtype=np.float32)[:, None] - ay
        u = np.clip((xx * dx + yy * dy) / l2, 0.0, 1.0)
        ex, ey = xx - u * dx, yy - u * dy
        rad = ra + u * (rb - ra)
        nd = np.sqrt(ex * ex + ey * ey) / rad
        nx, ny = dy / ln, -dx / ln            # for a stem drawn top to bottom, +t is +x
        win = (slice(sy0 - y0, sy1 - y0), slice(sx0 - x0, sx1 - x0))
        upd = nd < best[win]
        if not upd.any():
            continue
        best[win][upd] = nd[upd]
        t[win][upd] = ((ex * nx + ey * ny) / rad)[upd]
        s[win][upd] = (cum[k] + u * (cum[k + 1] - cum[k]))[upd]
        nxm[win][upd] = nx
        nym[win][upd] = ny
    cover = best < 1.0
    if not cover.any():
        return None
    return _Tube(y0, x0, cover, np.clip(t, -1.0, 1.0), s, nxm, nym)


def _cylinder_normal(tb: _Tube) -> np.ndarray:
    """Normal map (h, w, 3) of a round tube seen side-on: tilted across it, facing the camera at its axis."""
    nz = np.sqrt(np.clip(1.0 - tb.t * tb.t, 0.04, 1.0))
    return np.stack([tb.t * tb.nx, tb.t * tb.ny, nz], axis=-1)


# ----------------------------------------------------------------------------------------------
# the canvas: a z-buffer with the surface attributes deferred shading needs


class _Canvas:
    def __init__(self, h: int, w: int):
        self.h, self.w = h, w
        self.albedo = np.zeros((h, w, 3), np.float32)       # BGR, image grey levels at unit light
        self.normal = np.zeros((h, w, 3), np.float32)
        self.normal[..., 2] = 1.0
        self.ks = np.zeros((h, w), np.float32)              # specular strength
        self.shin = np.ones((h, w), np.float32)             # specular exponent
        self.z = np.full((h, w), -1.0, np.float32)
        self.label = np.zeros((h, w), np.uint8)
        self.inst = np.zeros((h, w), np.int16)              # stem instance id, 0 = none
        self.area: np.ndarray | None = None                 # stem pixels before leaves (per instance)
        self.kinds: list[str] = []                          # kind of instance id k is kinds[k - 1]

    def freeze_stems(self) -> None:
        """Remember each stem's visible area before the leaves, to cap how much leaves hide."""
        self.area = np.bincount(self.inst.ravel(), minlength=len(self.kinds) + 1).astype(np.int64)
        self.vis = self.area.copy()

    def paint(self, y0, x0, cover, z, albedo, normal, ks, shin, label, inst=0, protect=False) -> bool:
        """Draw a surface where it is nearer than what is there; returns whether any pixel won.

        With ``protect`` (leaves), a surface that would hide too much of a stem is pushed
        behind the stems instead, so every stem stays visible enough to be annotated.
        """
        h, w = cover.shape
        sl = (slice(y0, y0 + h), slice(x0, x0 + w))
        zb = self.z[sl]
        win = cover & (z > zb)
        if protect and self.area is not None and np.any(np.asarray(z) > _Z_LATERAL):
            lost = np.bincount(self.inst[sl][win].ravel(), minlength=len(self.area))
            left = self.vis - lost
            limit = np.array([0.0] + [_MIN_VISIBLE[k] for k in self.kinds]) * self.area
            if np.any(left[1:] < limit[1:]):
                z = _Z_BACK_LEAF[0] + (np.asarray(z, np.float32) - _Z_FRONT_LEAF[0]) * 0.5
                win = cover & (z > zb)
        if not win.any():
            return False
        if self.area is not None:
            self.vis -= np.bincount(self.inst[sl][win].ravel(), minlength=len(self.area))
        zb[win] = z[win] if np.ndim(z) == 2 else z
        for dst, val in ((self.albedo[sl], albedo), (self.normal[sl], normal)):
            dst[win] = val[win] if np.ndim(val) == 3 else val
        for dst, val in ((self.ks[sl], ks), (self.shin[sl], shin)):
            dst[win] = val[win] if np.ndim(val) == 2 else val
        self.label[sl][win] = label
        self.inst[sl][win] = inst
        return True


# ----------------------------------------------------------------------------------------------
# scene content


@dataclass
class _Palette:
    stem: np.ndarray        # BGR albedo of the stems
    leaf: np.ndarray        # BGR albedo of a typical leaflet (upper side)
    petiole: np.ndarray


def _palette(rng: np.random.Generator) -> _Palette:
    """Per-image colours. Stems are olive (more red than leaves), but only modestly, so G-R alone
    does not separate them; both are far greener than the night background."""
    g_s = rng.uniform(128, 152)
    gr_s = rng.uniform(39, 50)                 # G-R of the stems at unit light
    stem = np.array([rng.uniform(50, 72), g_s, g_s - gr_s])
    g_l = rng.uniform(118, 142)
    gr_l = gr_s + rng.uniform(6, 18)          # leaves a little greener than stems
    leaf = np.array([rng.uniform(40, 62), g_l, g_l - gr_l])
    petiole = 0.5 * (stem + leaf)
    return _Palette(stem, leaf, petiole)


@dataclass
class _StemGeom:
    kind: str
    pts: np.ndarray
    radii: np.ndarray
    inst: int


def _main_stem_line(rng, w: int, h: int, x_mid: float, r_mid: float, taper: float,
                    nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre line (M, 2) and radii (M,) of a main stem from above the top to below the bottom edge.

    x wanders smoothly by up to ~15 % of the width; the radius shrinks upward by ``taper`` over
    the height and swells a little at the nodes (branch points, y in px) as real stems do.
    """
    k = 5
    ys = np.linspace(-0.06 * h, 1.06 * h, k)
    xs = rng.standard_normal(k) + np.linspace(-1.0, 1.0, k) * rng.normal(0.0, 1.2)
    xs -= xs.mean()
    xs = x_mid + xs / max(float(np.ptp(xs)), 1e-6) * rng.uniform(0.03, 0.15) * w
    pts = _catmull_rom(np.stack([xs, ys], 1), per_seg=max(4, int(h / (5 * k) / max(r_mid / 12, 1))))
    f = np.clip(pts[:, 1] / h, 0.0, 1.0)
    radii = r_mid * (1.0 + taper * (f - 0.5))
    for yn in nodes:
        radii *= 1.0 + 0.1 * np.exp(-(((pts[:, 1] - yn) / (1.6 * r_mid)) ** 2))
    return pts, radii


def _paint_stem(cv: _Canvas, g: _StemGeom, pal: _Palette, fine: np.ndarray, lo: np.ndarray,
                z: float, rng) -> _Tube | None:
    tb = _tube(g.pts, g.radii, cv.h, cv.w)
    if tb is None:
        return None
    hh, ww = tb.cover.shape
    sl = (slice(tb.y0, tb.y0 + hh), slice(tb.x0, tb.x0 + ww))
    at = np.abs(tb.t)
    # Longitudinal ridges and fine speckle (hairs, epidermis) plus a lighter hairy rim: the rim
    # is what makes a tomato stem's silhouette glow against the dark under a flash.
    ridges = np.cos(tb.t * math.pi * rng.uniform(2.5, 4.5) + rng.uniform(0, 2 * math.pi))
    tex = 1.0 + 0.11 * fine[sl] + 0.04 * ridges + 0.05 * lo[sl]
    rim = 1.0 + rng.uniform(0.25, 0.45) * _smoothstep(0.72, 1.0, at)
    # older, lower parts are a touch more yellow-brown
    age = (tb.s - 0.5) * (1 if g.kind == "main" else -0.5) * rng.uniform(0.0, 0.12)
    alb = pal.stem[None, None, :] * (tex * rim)[..., None]
    alb[..., 2] *= 1.0 + age
    cv.paint(tb.y0, tb.x0, tb.cover, z, alb.astype(np.float32), _cylinder_normal(tb),
             rng.uniform(0.10, 0.22), rng.uniform(8, 16), LABEL_STEM, inst=g.inst)
    return tb


def _leaflet(cv: _Canvas, rng, base, theta: float, length: float, width: float, colour: np.ndarray,
             z: float, fine, lo, wave_x, wave_y) -> None:
    """One serrated leaflet from ``base`` (x, y) along angle ``theta`` (rad), sizes in px."""
    n = 72
    u = np.linspace(0.0, 1.0, n)
    # ovate to lanceolate with a drawn-out tip; margins irregularly toothed, sometimes lobed
    prof = u ** rng.uniform(0.4, 0.75) * (1 - u) ** rng.uniform(0.6, 1.1) * (1.0 - 0.35 * u ** 6)
    prof /= prof.max()
    lobes = 1.0 + rng.uniform(0.0, 0.12) * np.sin(2 * math.pi * u * rng.integers(2, 4) + rng.uniform(0, 6.3))
    teeth = rng.uniform(7, 14)
    half = []
    for _ in range(2):
        rate = teeth * (1.0 + 0.5 * rng.uniform(-1, 1, n))
        saw = (np.cumsum(rate) / n + rng.uniform(0, 1)) % 1.0
        edge = 1.0 - rng.uniform(0.06, 0.2) * saw
        if rng.random() < 0.35:             # one or two deep notches (lobed leaflets)
            for uk in rng.uniform(0.15, 0.6, int(rng.integers(1, 3))):
                edge *= 1.0 - rng.uniform(0.3, 0.6) * np.exp(-(((u - uk) / 0.035) ** 2))
        half.append(0.5 * width * prof * lobes * edge * rng.uniform(0.8, 1.0))
    uu = np.concatenate([u, u[::-1]]) * length
    vv = np.concatenate([half[0], -half[1][::-1]])
    c, s = math.cos(theta), math.sin(theta)
    px = base[0] + uu * c - vv * s
    py = base[1] + uu * s + vv * c
    x0, x1 = max(0, int(px.min()) - 1), min(cv.w, int(px.max()) + 2)
    y0, y1 = max(0, int(py.min()) - 1), min(cv.h, int(py.max()) + 2)
    if x0 >= x1 or y0 >= y1:
        return
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    poly = np.stack([px - x0, py - y0], 1)
    cv2.fillPoly(m, [np.round(poly * 4).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=2)
    cover = m.astype(bool)
    if not cover.any():
        return
    sl = (slice(y0, y1), slice(x0, x1))
    xx = np.arange(x0, x1, dtype=np.float32)[None, :] - base[0]
    yy = np.arange(y0, y1, dtype=np.float32)[:, None] - base[1]
    lu = xx * c + yy * s                    # along the midrib (px)
    lv = -xx * s + yy * c                   # across it
    fu = np.clip(lu / length, 0.0, 1.0)
    # Midrib and secondary veins: lighter lines (vein tissue is paler than the blade).
    mid = np.exp(-((lv / np.maximum(0.8, 0.025 * width * (1.2 - fu))) ** 2))
    spacing = length / rng.uniform(5, 8)
    k = rng.uniform(0.6, 1.1)
    d = np.abs(((lu - np.abs(lv) * k) / spacing + 0.5) % 1.0 - 0.5) * spacing
    vein = np.exp(-((d / 0.9) ** 2)) * (1.0 - np.clip(np.abs(lv) / (0.5 * width), 0, 1)) * (fu > 0.05)
    curl = 1.0 - 0.18 * np.clip(np.abs(lv) / (0.5 * width), 0, 1) ** 2     # curled margins catch less light
    tex = (1.0 + 0.06 * fine[sl] + 0.05 * lo[sl] + 0.13 * vein + 0.3 * mid) * curl
    alb = colour[None, None, :] * tex[..., None]
    alb[..., 2] += 0.25 * mid * 25.0        # the midrib is yellower (less G-R)
    # Normal: a random tilt, a fold about the midrib (the two halves face different ways) and
    # waviness from shared smooth noise, so specular light breaks up into spots.
    n0 = np.array([rng.normal(0, 0.35), rng.normal(0, 0.35), 1.0])
    fold = rng.uniform(-0.6, 0.6) * np.sign(lv) + rng.uniform(-0.4, 0.4) * lv / (0.5 * width)
    ax_x, ax_y = -s, c
    nrm = np.empty(cover.shape + (3,), np.float32)
    wave = rng.uniform(0.08, 0.22)          # puckered (rugose) blade between the veins
    nrm[..., 0] = n0[0] + fold * ax_x + wave * wave_x[sl]
    nrm[..., 1] = n0[1] + fold * ax_y + wave * wave_y[sl]
    nrm[..., 2] = n0[2]
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    cv.paint(y0, x0, cover, z, alb.astype(np.float32), nrm, rng.uniform(0.08, 0.35), rng.uniform(10, 40),
             LABEL_LEAF, protect=True)


def _leaf_colour(rng, pal: _Palette, dim: float = 1.0) -> np.ndarray:
    """A leaflet's albedo: darker and lighter greens, a few showing their paler underside."""
    col = pal.leaf * rng.uniform(0.8, 1.2) * dim
    col = col + np.array([0.0, 0.0, rng.normal(0.0, 5.0)])
    if rng.random() < 0.15:
        col = 0.65 * col + 0.35 * np.array([100.0, 148.0, 118.0]) * dim
    return col


def _petiolule(cv, rng, a, b, r: float, pal, z: float, fine) -> None:
    tb = _tube(np.array([a, b]), np.array([r, 0.8 * r]), cv.h, cv.w)
    if tb is None:
        return
    sl = (slice(tb.y0, tb.y0 + tb.cover.shape[0]), slice(tb.x0, tb.x0 + tb.cover.shape[1]))
    alb = pal.petiole[None, None, :] * (1.0 + 0.08 * fine[sl])[..., None]
    cv.paint(tb.y0, tb.x0, tb.cover, z, alb.astype(np.float32), _cylinder_normal(tb), 0.1, 10.0,
             LABEL_LEAF, protect=True)


def _compound_leaf(cv, rng, pts: np.ndarray, ppm: float, pal, fine, lo, wx, wy, z_range,
                   r_pet: float, dim: float = 1.0, tip: bool = True) -> None:
    """Leaflets along a rachis (polyline, px): opposite pairs on short stalks and a terminal one."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    n_pairs = int(rng.integers(1, 4))
    where = np.sort(rng.uniform(0.3, 0.92, n_pairs))
    spots = [(f, side) for f in where for side in (-1, 1)]
    if tip:
        spots.append((1.0, 0))
    for f, side in spots:
        i = min(int(np.searchsorted(cum, f * total)), len(pts) - 1)
        d = pts[min(i + 1, len(pts) - 1)] - pts[max(i - 1, 0)]
        ang = math.atan2(d[1], d[0])
        theta = ang + side * math.radians(rng.uniform(40, 80)) + rng.normal(0, 0.15)
        length = rng.uniform(22, 50) * ppm * (1.2 if side == 0 else 1.0)
        width = length * rng.uniform(0.38, 0.58)
        z = rng.uniform(*z_range) if rng.random() < 0.5 else rng.uniform(*_Z_BACK_LEAF)
        stalk = rng.uniform(2, 7) * ppm
        a = pts[i]
        b = a + stalk * np.array([math.cos(theta), math.sin(theta)])
        _petiolule(cv, rng, a, b, r_pet, pal, min(z, _Z_LATERAL) - 0.01, fine)
        _leaflet(cv, rng, b, theta, length, width, _leaf_colour(rng, pal, dim), z, fine, lo, wx, wy)


def _background(cv: _Canvas, rng, ppm: float) -> None:
    """Night background: near black, with dim out-of-focus plants of other rows and pure dark holes.

    The next row is two to four times further than the plant, so its leaves are small, dim (the
    light falls off with distance) and blurred (out of the depth of field).
    """
    h, w = cv.h, cv.w
    sh, sw = max(16, h // 4), max(16, w // 4)
    small = np.zeros((sh, sw, 3), np.float32)
    far = rng.uniform(0.25, 0.5)                       # their scale relative to the plant
    for _ in range(int(rng.integers(25, 60))):
        c = (int(rng.uniform(0, sw)), int(rng.uniform(0, sh)))
        ln = rng.uniform(15, 45) * ppm * far / 4 + 1
        ax = (int(ln), int(ln * rng.uniform(0.3, 0.6)) + 1)
        col = np.array([rng.uniform(8, 20), rng.uniform(24, 58), rng.uniform(12, 30)]) * rng.uniform(0.2, 1.0)
        cv2.ellipse(small, c, ax, rng.uniform(0, 180), 0, 360, col.tolist(), -1)
    for _ in range(int(rng.integers(0, 3))):           # stems of the next row: dim blurred bands
        x = int(rng.uniform(0, sw))
        cv2.line(small, (x, 0), (x + int(rng.normal(0, sw * 0.05)), sh),
                 (rng.uniform(8, 16), rng.uniform(25, 45), rng.uniform(16, 30)), max(1, int(12 * ppm * far / 4)))
    small = cv2.GaussianBlur(small, (0, 0), rng.uniform(1.0, 2.2))
    bg = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    holes = _smoothstep(-0.8, 0.3, _smooth_noise(rng, h, w, w / 5))    # 0 = pure dark region
    bg = (bg + rng.uniform(2.0, 6.0)) * holes[..., None] + 1.0
    cv.albedo[:] = np.maximum(bg, 0)
    cv.z[:] = _Z_BG
    cv.label[:] = LABEL_BACKGROUND


def _pole(cv: _Canvas, rng, ppm: float, avoid: list[tuple[float, float]]) -> None:
    """A vertical support pole, whitish galvanised or dark metal, kept clear of the main stems."""
    r = rng.uniform(7, 12) * ppm
    cands = rng.uniform(-0.05 * cv.w, 1.05 * cv.w, 12)
    tilt = rng.normal(0, 0.02) * cv.h
    front = rng.random() < 0.25
    grey = rng.uniform(110, 170) if rng.random() < 0.55 else rng.uniform(38, 70)
    tint = np.array([1.04, 1.0, 0.97]) * grey
    for x in cands:
        if all(abs(x - xm) > r + 2.5 * rm + 0.06 * cv.w for xm, rm in avoid):
            pts = np.array([[x - tilt / 2, -r], [x + tilt / 2, cv.h + r]])
            tb = _tube(pts, np.array([r, r]), cv.h, cv.w)
            if tb is None:
                return
            streak = 1.0 + 0.05 * cv2.blur(rng.standard_normal(tb.cover.shape).astype(np.float32), (1, 15))
            alb = tint[None, None, :] * streak[..., None]
            cv.paint(tb.y0, tb.x0, tb.cover, _Z_POLE_FRONT if front else _Z_POLE_BACK, alb.astype(np.float32),
                     _cylinder_normal(tb), rng.uniform(0.4, 0.8), rng.uniform(25, 60), LABEL_POLE)
            return


def _strings(cv: _Canvas, rng, ppm: float, mains: list[_StemGeom]) -> None:
    """1-2 pale support twines running near vertical; the first usually winds round a main stem.

    A stem wound round its twine (or twine round the stem) projects as a helix: the twine swings
    from one flank of the stem to the other, in front of it on one half-turn, behind on the next.
    """
    for j in range(int(rng.integers(1, 3))):
        r = rng.uniform(0.6, 1.25) * ppm
        near = bool(mains) and j == 0 and rng.random() < 0.7
        if near:
            m = mains[int(rng.integers(len(mains)))]
            ys = np.linspace(-2 * r, cv.h + 2 * r, 96)
            xc = np.interp(ys, m.pts[:, 1], m.pts[:, 0])
            rc = np.interp(ys, m.pts[:, 1], m.radii)
            period = rng.uniform(100, 250) * ppm
            phase = 2 * math.pi * ys / period + rng.uniform(0, 2 * math.pi)
            pts = np.stack([xc + 0.95 * (rc + r) * np.sin(phase), ys], 1)
        else:
            xt = rng.uniform(0, cv.w)
            xb = xt + rng.normal(0, 0.06) * cv.w
            sag = rng.normal(0, 0.02) * cv.w
            pts = _bezier([xt, -r], [0.5 * (xt + xb) + sag, 0.5 * cv.h], [xb, cv.h + r], 24)
        tb = _tube(pts, np.full(len(pts), r), cv.h, cv.w)
        if tb is None:
            continue
        if near:
            ph = np.interp(tb.s, np.linspace(0, 1, len(phase)), phase)
            z = np.where(np.cos(ph) > 0, _Z_MAIN + 0.02, 1.97).astype(np.float32)
        else:
            z = np.float32(rng.uniform(1.97, 2.3))
        grey = rng.uniform(150, 205)
        col = np.array([0.88, 0.97, 1.0]) * grey            # beige-white jute/polypropylene
        length = float(np.hypot(*np.diff(pts, axis=0).T).sum())
        twist = 1.0 + 0.14 * np.cos(2 * math.pi * (tb.s * length / (3.0 * r + 1) + 1.5 * tb.t))
        alb = col[None, None, :] * twist[..., None]
        cv.paint(tb.y0, tb.x0, tb.cover, z, alb.astype(np.float32), _cylinder_normal(tb), 0.15, 8.0, LABEL_STRING)


# ----------------------------------------------------------------------------------------------
# lights, shading, camera


@dataclass
class _Light:
    direction: np.ndarray        # unit vector from the surface toward the light (x right, y down, z to camera)
    field: np.ndarray            # (H, W) irradiance falloff over the image
    shadow_px: tuple[float, float]   # offset (px) toward the light of an occluder 6 mm in front
    softness: float              # shadow blur sigma (px)
    strength: float              # how dark a full shadow is (0..1)


def _lights(rng, lighting: str, h: int, w: int, distance_mm: float, ppm: float,
            r_shadow: np.random.Generator) -> list[_Light]:
    yy = (np.arange(h, dtype=np.float32) / h)[:, None]
    xx = (np.arange(w, dtype=np.float32) / w)[None, :]
    lights = []
    if lighting == "led":
        # LEDs ~60-100 mm above and below the lens: light comes nearly from the camera, and each
        # LED lights the image edge nearest to it best; the middle band gets least.
        for sign in (-1, 1):
            beta = math.atan(rng.uniform(60, 100) / distance_mm)
            d = np.array([0.0, sign * math.sin(beta), math.cos(beta)])
            tau = rng.uniform(0.24, 0.36)
            edge = yy if sign < 0 else 1.0 - yy
            f = (0.15 + np.exp(-edge / tau)) * np.exp(-((xx - 0.5) ** 2) * rng.uniform(0.6, 1.4))
            off = 6.0 * math.tan(beta) * ppm
            lights.append(_Light(d, f.astype(np.float32), (0.0, sign * off), rng.uniform(3, 6), rng.uniform(0.4, 0.6)))
        target = rng.uniform(0.95, 1.1)
    else:
        # Lamps facing each other from the left and the right: grazing light on both flanks,
        # one lamp usually a bit nearer; hard, long shadows.
        near = rng.uniform(0.65, 1.0)
        for sign, wgt in ((-1, 1.0), (1, near)) if rng.random() < 0.5 else ((-1, near), (1, 1.0)):
            alpha = math.radians(rng.uniform(40, 60))
            d = np.array([sign * math.sin(alpha), 0.0, math.cos(alpha)])
            tau = rng.uniform(0.4, 0.7)
            edge = xx if sign < 0 else 1.0 - xx
            f = wgt * (0.6 + np.exp(-edge / tau)) * np.exp(-((yy - 0.5) ** 2) * rng.uniform(0.5, 1.2))
            off = 6.0 * math.tan(alpha) * ppm
            lights.append(_Light(d, f.astype(np.float32), (sign * off, 0.0), rng.uniform(0.8, 1.8),
                                 rng.uniform(0.65, 0.85)))
        target = rng.uniform(1.35, 1.5)
    # Scale so that a surface facing the camera gets `target` on average: lamps (15 W) are
    # brighter than the LEDs (2 W) by design.
    frontal = sum(float(l.field.mean()) * l.direction[2] for l in lights)
    for l in lights:
        l.field *= target / frontal
    if r_shadow.random() < 0.4:
        # A big soft shadowed area (a neighbouring plant in the light's way). Drawn from its own
        # stream so both lightings of a seed share it and differ only in the lights themselves.
        cy, cx = r_shadow.uniform(0, 1), r_shadow.uniform(0, 1)
        sig = r_shadow.uniform(0.15, 0.3)
        depth = r_shadow.uniform(0.35, 0.6)
        blob = np.exp(-(((yy - cy) * h / w) ** 2 + (xx - cx) ** 2) / (2 * sig ** 2))
        for l in lights:
            l.field *= (1.0 - depth * blob).astype(np.float32)
    return lights


def _shift(a: np.ndarray, dx: int, dy: int, fill: float) -> np.ndarray:
    """out[y, x] = a[y + dy, x + dx] (fill outside)."""
    h, w = a.shape
    out = np.full_like(a, fill)
    if abs(dx) >= w or abs(dy) >= h:
        return out
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = a[ys, xs]
    return out


def _shadow(z: np.ndarray, light: _Light, w: int) -> np.ndarray:
    """Light reaching each pixel (0..1): dimmed where a nearer surface lies toward the light.

    Plants shadow plants across a small offset (occluders a few mm in front); the far background
    gets the shadow of the whole plant displaced much further.
    """
    ox, oy = light.shadow_px
    occ_near = _shift(z, int(round(ox)), int(round(oy)), -1.0) > z + 0.04
    k = min(12.0, 0.25 * w / max(math.hypot(ox, oy), 1.0))
    occ_far = _shift(z, int(round(ox * k)), int(round(oy * k)), -1.0) > 0.5
    occ = np.where(z > 0.5, occ_near, occ_far).astype(np.float32)
    occ = cv2.GaussianBlur(occ, (0, 0), light.softness)
    return 1.0 - light.strength * occ


def _shade(cv: _Canvas, lights: list[_Light], tint: np.ndarray, ambient: float) -> tuple[np.ndarray, np.ndarray]:
    """Deferred shading: (image (H, W, 3) float, total frontal irradiance (H, W))."""
    diffuse = np.full((cv.h, cv.w), ambient, np.float32)
    spec = np.zeros((cv.h, cv.w), np.float32)
    irr = np.zeros((cv.h, cv.w), np.float32)
    view = np.array([0.0, 0.0, 1.0])
    for l in lights:
        lit = l.field * _shadow(cv.z, l, cv.w)
        ndl = np.clip(cv.normal @ l.direction.astype(np.float32), 0.0, None)
        half = l.direction + view
        half /= np.linalg.norm(half)
        ndh = np.clip(cv.normal @ half.astype(np.float32), 0.0, 1.0)
        diffuse += lit * ndl
        spec += lit * cv.ks * np.power(ndh, cv.shin)
        irr += lit * l.direction[2]
    img = cv.albedo * diffuse[..., None] + (255.0 * spec)[..., None]
    return img * tint[None, None, :], irr


def _hairs(cv: _Canvas, rng, stems: list[_StemGeom]) -> np.ndarray:
    """Trichomes as fine light lines sticking out of the stems' flanks (H, W) float 0..1.

    Not part of the mask: annotators draw the stem's body, not its fuzz.
    """
    canvas = np.zeros((cv.h, cv.w), np.float32)
    for g in stems:
        seg = np.hypot(*np.diff(g.pts, axis=0).T)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        n = int(cum[-1] / 1.4)
        if n == 0:
            continue
        at = rng.uniform(0, cum[-1], n)
        i = np.clip(np.searchsorted(cum, at) - 1, 0, len(seg) - 1)
        f = ((at - cum[i]) / np.maximum(seg[i], 1e-9))[:, None]
        c = g.pts[i] * (1 - f) + g.pts[i + 1] * f
        r = (g.radii[i] * (1 - f[:, 0]) + g.radii[i + 1] * f[:, 0])
        d = (g.pts[i + 1] - g.pts[i]) / np.maximum(seg[i], 1e-9)[:, None]
        nrm = np.stack([d[:, 1], -d[:, 0]], 1) * rng.choice([-1.0, 1.0], n)[:, None]
        ang = rng.uniform(-0.9, 0.9, n)
        ca, sa = np.cos(ang), np.sin(ang)
        hd = np.stack([nrm[:, 0] * ca - nrm[:, 1] * sa, nrm[:, 0] * sa + nrm[:, 1] * ca], 1)
        p1 = c + nrm * (r * rng.uniform(0.8, 1.0, n))[:, None]
        p2 = p1 + hd * (r * rng.uniform(0.1, 0.3, n) + 1.5)[:, None]
        val = rng.uniform(0.3, 1.0, n)
        q1 = np.round(p1 * 4).astype(np.int64)
        q2 = np.round(p2 * 4).astype(np.int64)
        lim = 4 * max(cv.w, cv.h) * 4
        for k in range(n):
            if abs(q1[k, 0]) > lim or abs(q1[k, 1]) > lim:
                continue
            cv2.line(canvas, (int(q1[k, 0]), int(q1[k, 1])), (int(q2[k, 0]), int(q2[k, 1])),
                     float(val[k]), 1, cv2.LINE_AA, 2)
    canvas[cv.z > _Z_MAIN + 0.01] = 0.0          # hairs are hidden by whatever is in front of the stems
    return canvas


def _flash_spots(img: np.ndarray, cv: _Canvas, rng, lighting: str, ppm: float) -> None:
    """Saturated specular blobs on leaves and stems (wet or waxy spots facing a light)."""
    plant = np.flatnonzero((cv.label == LABEL_LEAF) | (cv.label == LABEL_STEM))
    if plant.size == 0:
        return
    n = int(rng.integers(1, 5)) if lighting == "led" else int(rng.integers(3, 9))
    amp = (160, 260) if lighting == "led" else (230, 380)
    for p in rng.choice(plant, n):
        y, x = divmod(int(p), cv.w)
        a = rng.uniform(0.6, 2.2) * ppm * (0.7 if lighting == "led" else 1.0)
        b = a * rng.uniform(0.35, 1.0)
        th = rng.uniform(0, math.pi)
        rr = int(3 * a) + 1
        y0, y1, x0, x1 = max(0, y - rr), min(cv.h, y + rr + 1), max(0, x - rr), min(cv.w, x + rr + 1)
        yy = np.arange(y0, y1, dtype=np.float32)[:, None] - y
        xx = np.arange(x0, x1, dtype=np.float32)[None, :] - x
        u = xx * math.cos(th) + yy * math.sin(th)
        v = -xx * math.sin(th) + yy * math.cos(th)
        g = np.exp(-0.5 * ((u / a) ** 2 + (v / b) ** 2)) * rng.uniform(*amp)
        img[y0:y1, x0:x1] += g[..., None] * np.array([1.0, 1.0, 0.97], np.float32)


def _camera(img: np.ndarray, rng, lighting: str) -> np.ndarray:
    """Vignetting, lens blur, shot + read noise (more for the dim LEDs' higher gain), optional JPEG."""
    h, w = img.shape[:2]
    yy = (np.arange(h, dtype=np.float32)[:, None] - h / 2) / (h / 2)
    xx = (np.arange(w, dtype=np.float32)[None, :] - w / 2) / (w / 2)
    r2 = (xx * xx + yy * yy) / 2.0
    img = img * (1.0 - rng.uniform(0.35, 0.6) * r2)[..., None]
    img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 0.95))
    if lighting == "led":
        read, shot = rng.uniform(3.5, 6.0), rng.uniform(0.8, 1.3)
    else:
        read, shot = rng.uniform(1.5, 3.0), rng.uniform(0.25, 0.5)
    sig = np.sqrt(read * read + shot * np.clip(img, 0, None))
    img = img + sig * rng.standard_normal(img.shape, dtype=np.float32)
    out = np.clip(img + 0.5, 0, 255).astype(np.uint8)
    if rng.random() < 0.5:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(88, 97))])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return out


# ----------------------------------------------------------------------------------------------
# public API


def render_night_scene(seed: int, lighting: str = "led", distance_mm: int = 450,
                       width: int = 640, height: int = 480) -> NightScene:
    """Render one night image of a tomato row and its exact stem truth.

    seed: any int (the same (seed, lighting, distance_mm, width, height) always gives the same
    image, bit for bit; the plant itself depends on seed only). lighting: "led" or "lamp".
    distance_mm: camera-to-plant distance in mm, any positive value (sizes scale with
    300 / distance from ``PX_PER_MM_AT_300``). width, height: image size in px (>= 64).
    Returns a :class:`NightScene`. Raises ValueError for an unknown lighting, a distance <= 0
    or a too small image.
    """
    if lighting not in LIGHTINGS:
        raise ValueError(f"unknown lighting {lighting!r}; expected one of {LIGHTINGS}")
    try:
        dist = float(distance_mm)
    except (TypeError, ValueError):
        raise ValueError(f"distance_mm must be a number, got {distance_mm!r}") from None
    if not (dist > 0 and math.isfinite(dist)):
        raise ValueError(f"distance_mm must be positive, got {distance_mm!r}")
    w, h = int(width), int(height)
    if w < 64 or h < 64:
        raise ValueError(f"image too small: {width}x{height} (at least 64x64)")
    ppm = PX_PER_MM_AT_300 * 300.0 / dist * w / 640.0
    s = int(seed) & _MASK64
    li = LIGHTINGS.index(lighting)
    # Independent streams, so the plant (stems, colours, props) is the same at every distance
    # and lighting; only the streams that must depend on them do.
    r_plant = np.random.default_rng([s, 1])
    r_props = np.random.default_rng([s, 2])
    r_leaf = np.random.default_rng([s, 3])
    r_bg = np.random.default_rng([s, 4])
    r_tex = np.random.default_rng([s, 5])
    r_light = np.random.default_rng([s, 6, li])
    r_cam = np.random.default_rng([s, 7, li, int(round(dist * 1000)) & _MASK64])

    cv = _Canvas(h, w)
    pal = _palette(r_plant)
    fine = cv2.GaussianBlur(r_tex.standard_normal((h, w), dtype=np.float32), (0, 0), 0.7) * 2.0
    lo = _smooth_noise(r_tex, h, w, 10 * ppm / 3.9 + 4)
    wave_x = _smooth_noise(r_tex, h, w, 8 * ppm / 3.9 + 4)
    wave_y = _smooth_noise(r_tex, h, w, 8 * ppm / 3.9 + 4)

    _background(cv, r_bg, ppm)

    # --- stems: geometry first (physical units), then painting
    n_main = 2 if r_plant.random() < 0.2 else 1
    r_mids = r_plant.uniform(10.5, 13.8, 2) / 2 * ppm
    tapers = r_plant.uniform(0.15, 0.3, 2)
    x_first = r_plant.uniform(0.25, 0.75) * w
    x_cands = r_plant.uniform(0.08, 0.92, 8) * w
    xs = [x_first]
    if n_main == 2:
        ok = [x for x in x_cands if abs(x - x_first) > 6 * r_mids[0] + 0.15 * w]
        if ok:
            xs.append(ok[0])
    n_lat = int(r_plant.integers(2, 6))
    ys_c = r_plant.uniform(0.15, 0.95, 24) * h
    lat_y: list[float] = []
    for y in ys_c:
        if len(lat_y) < n_lat and all(abs(y - q) > 0.12 * h for q in lat_y):
            lat_y.append(float(y))
    owner = r_plant.integers(0, len(xs), len(lat_y))
    side0 = r_plant.choice([-1, 1], len(xs))
    mains: list[_StemGeom] = []
    for m, x in enumerate(xs):
        nodes = np.array([y for y, o in zip(lat_y, owner) if o == m])
        pts, radii = _main_stem_line(r_plant, w, h, x, r_mids[m], tapers[m], nodes)
        cv.kinds.append("main")
        mains.append(_StemGeom("main", pts, radii, len(cv.kinds)))
    laterals: list[_StemGeom] = []
    count = [0] * len(xs)
    for y, o in sorted(zip(lat_y, owner)):
        mg = mains[o]
        side = side0[o] * (1 if count[o] % 2 == 0 else -1)
        count[o] += 1
        base = np.array([np.interp(y, mg.pts[:, 1], mg.pts[:, 0]), y])
        ang = math.radians(r_plant.uniform(30, 70))
        length = r_plant.uniform(0.15, 0.4) * h
        d = np.array([side * math.sin(ang), -math.cos(ang)])
        perp = np.array([-d[1], d[0]]) * side            # points downward-outward: gravity bows it
        bow = r_plant.uniform(-0.08, 0.2) * length
        tipp = base + d * length
        pts = _bezier(base, base + 0.5 * length * d + bow * perp, tipp, 16)
        r_base = float(np.interp(y, mg.pts[:, 1], mg.radii)) * r_plant.uniform(0.42, 0.58)
        radii = np.linspace(r_base, r_base * r_plant.uniform(0.55, 0.75), len(pts))
        cv.kinds.append("lateral")
        laterals.append(_StemGeom("lateral", pts, radii, len(cv.kinds)))
    # laterals first, then mains, nearer: the lateral's base merges into the main stem
    for g in laterals:
        _paint_stem(cv, g, pal, fine, lo, _Z_LATERAL, r_plant)
    for k, g in enumerate(mains):
        _paint_stem(cv, g, pal, fine, lo, _Z_MAIN - 0.01 * k, r_plant)
    stems = mains + laterals

    # --- props: pole and twine (not stems)
    if r_props.random() < 0.5:
        _pole(cv, r_props, ppm, [(float(g.pts[:, 0].mean()), float(g.radii.mean())) for g in mains])
    _strings(cv, r_props, ppm, mains)
    cv.freeze_stems()

    # --- leaves: compound leaves on the laterals, then more leaves until the cover target
    r_main = float(np.mean(r_mids[: len(xs)]))
    for g in laterals:
        _compound_leaf(cv, r_leaf, g.pts, ppm, pal, fine, lo, wave_x, wave_y, _Z_FRONT_LEAF,
                       max(1.0, 0.22 * r_main))
    target = r_leaf.uniform(0.2, 0.45)
    for _ in range(40):
        if float((cv.label == LABEL_LEAF).mean()) >= target:
            break
        # a leaf from a node outside the frame or hidden: its rachis is not drawn
        a = np.array([r_leaf.uniform(-0.1, 1.1) * w, r_leaf.uniform(-0.1, 1.1) * h])
        th = r_leaf.uniform(0, 2 * math.pi)
        ln = r_leaf.uniform(0.3, 0.6) * h
        b = a + ln * np.array([math.cos(th), math.sin(th)])
        pts = _bezier(a, 0.5 * (a + b) + r_leaf.normal(0, 0.1 * ln, 2), b, 12)
        back = r_leaf.random() < 0.65
        zr = (_Z_BACK_LEAF[0], _Z_BACK_LEAF[1]) if back else _Z_FRONT_LEAF
        _compound_leaf(cv, r_leaf, pts, ppm, pal, fine, lo, wave_x, wave_y, zr, max(1.0, 0.22 * r_main),
                       dim=r_leaf.uniform(0.65, 0.95) if back else 1.0)

    # --- light and camera
    lights = _lights(r_light, lighting, h, w, dist, ppm, np.random.default_rng([s, 8]))
    tint = np.array([1.04, 1.0, 0.95] if lighting == "led" else [0.96, 1.0, 1.03], np.float32)
    img, irr = _shade(cv, lights, tint, ambient=r_light.uniform(0.03, 0.06))
    hair = _hairs(cv, r_plant, stems)
    hair_col = pal.stem * 0.55 + np.array([40.0, 40.0, 40.0])
    img += hair[..., None] * irr[..., None] * hair_col[None, None, :].astype(np.float32) * 0.6
    _flash_spots(img, cv, r_light, lighting, ppm)
    image = _camera(img, r_cam, lighting)

    instances = []
    for k, kind in enumerate(cv.kinds, start=1):
        m = cv.inst == k
        if m.any():
            instances.append((kind, m))
    stem_mask = cv.inst > 0
    return NightScene(image=image, stem_mask=stem_mask, instances=instances, lighting=lighting,
                      distance_mm=distance_mm, seed=int(seed), labels=cv.label)


def _rle(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE: run lengths over the column-major pixels, starting with a 0-run."""
    flat = np.asarray(mask, bool).ravel(order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    edges = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(edges).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": [int(c) for c in counts]}


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def write_night_scenes(out_dir, count: int, seed: int = 0, lightings=LIGHTINGS, distances=DISTANCES_MM,
                       width: int = 640, height: int = 480) -> list[str]:
    """Write ``count`` night scenes into ``out_dir``; returns their names, in order.

    Image i uses seed ``seed * 100003 + i`` and the (lighting, distance) combination i modulo
    the number of combinations (lightings outer, distances inner), so every combination
    appears equally often. Names are ``night_{lighting}_{distance}_{i:04d}``. Writes
    ``images/NAME.png`` (BGR), ``masks/NAME.png`` (uint8, 255 = stem, 0 = not), ``scenes.csv``
    (name, seed, lighting, distance_mm) and ``coco.json`` (one "stem" category; one
    annotation per stem instance with bbox [x, y, w, h] in px, area in px, iscrowd 0, an
    uncompressed column-major RLE segmentation and ``kind`` "main" or "lateral"). Every file
    is written atomically (temporary file in the same folder, then rename), and the scenes an
    earlier call left in ``out_dir`` (``night_*.png`` not among these) are removed afterwards, so
    images/ and masks/ hold what scenes.csv and coco.json list.
    """
    if int(count) < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    lightings, distances = tuple(lightings), tuple(distances)
    if not lightings or not distances:
        raise ValueError("lightings and distances must not be empty")
    for l in lightings:
        if l not in LIGHTINGS:
            raise ValueError(f"unknown lighting {l!r}; expected one of {LIGHTINGS}")
    for d in distances:
        if not float(d) > 0:
            raise ValueError(f"distances must be positive, got {d!r}")
    out = Path(out_dir)
    combos = [(l, d) for l in lightings for d in distances]
    names: list[str] = []
    rows = []
    images, annotations = [], []
    for i in range(int(count)):
        lighting, dist = combos[i % len(combos)]
        s = int(seed) * 100003 + i
        sc = render_night_scene(s, lighting, dist, width, height)
        name = f"night_{lighting}_{dist:g}_{i:04d}" if isinstance(dist, float) else f"night_{lighting}_{dist}_{i:04d}"
        atomic_write_bytes(out / "images" / f"{name}.png", _png(sc.image))
        atomic_write_bytes(out / "masks" / f"{name}.png", _png(sc.stem_mask.astype(np.uint8) * 255))
        names.append(name)
        rows.append((name, s, lighting, dist))
        image_id = i + 1
        images.append({"id": image_id, "file_name": f"images/{name}.png", "width": int(width), "height": int(height)})
        for kind, m in sc.instances:
            ys, xs = np.nonzero(m)
            x0, y0 = int(xs.min()), int(ys.min())
            annotations.append({
                "id": len(annotations) + 1, "image_id": image_id, "category_id": 1,
                "bbox": [x0, y0, int(xs.max()) - x0 + 1, int(ys.max()) - y0 + 1],
                "area": int(m.sum()), "iscrowd": 0, "segmentation": _rle(m), "kind": kind})
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["name", "seed", "lighting", "distance_mm"])
    wr.writerows(rows)
    atomic_write_bytes(out / "scenes.csv", buf.getvalue().encode())
    coco = {"info": {"description": "phenocli night tomato stems (synthetic)"},
            "images": images, "annotations": annotations, "categories": [{"id": 1, "name": "stem"}]}
    atomic_write_bytes(out / "coco.json", json.dumps(coco).encode())
    keep = {f"{n}.png" for n in names}
    for sub in ("images", "masks"):
        for p in (out / sub).glob("night_*.png") if (out / sub).is_dir() else []:
            if p.name not in keep:
                p.unlink()
    return names
