"""The duality-edge method (DEM) for tomato main and lateral stems in colour night images.

A stem is a long, narrow bright band in the colour-difference image G − R, so its outline is a pair of
*dual* edges: a LEFT boundary (dark → bright going right) facing a RIGHT boundary (bright → dark) a
stem-width away on the same row (main stems, roughly vertical), or an UP boundary facing a DOWN boundary
a stem-width below it on the same column (lateral stems, roughly horizontal).  Leaves are bright too,
but their boundaries face each other across much more than a stem width, and their pair rectangles are
not elongated.

The eight steps, each a pure function:

1. :func:`colour_difference` and :func:`pcnn_segment` (or :func:`otsu_segment`): plant segmentation;
2. :func:`edges`: Canny on the smoothed colour difference, short components removed;
3. :func:`sort_edges`: edge pixels traced into ordered chains, forks split into main path + branches;
4. :func:`edge_types`: LEFT / RIGHT / UP / DOWN per chain point from the gradient signs, smoothed;
5. :func:`split_by_type`: chains cut where their type changes;
6. :func:`find_pairs`: LEFT→RIGHT and UP→DOWN dual-edge search (vectorised scan);
7. :func:`rectangle_filter`: keep pairs whose minimum bounding rectangle is elongated;
8. :func:`fill_pairs`: fill between the dual edges, AND with the segmentation;

and :func:`recognise` running them all.  Images are numpy arrays, row-major; points are (row, col)
integer pixel indices; distances are in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import cv2
import numpy as np

LEFT, RIGHT, UP, DOWN = 0, 1, 2, 3
TYPE_NAMES = ("LEFT", "RIGHT", "UP", "DOWN")
# scanning type → (dual type, (d_row, d_col) scan direction)
SCANS = {LEFT: (RIGHT, (0, 1)), UP: (DOWN, (1, 0))}

# 8-neighbourhood offsets, (d_row, d_col)
_OFFSETS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))
_PCNN_W = np.array([[0.5, 1.0, 0.5], [1.0, 0.0, 1.0], [0.5, 1.0, 0.5]], np.float64)


@dataclass
class DemParams:
    """Parameters of the duality-edge method (pixels unless stated)."""

    canny_low: float = 20  # Canny hysteresis thresholds on the 0–255 colour-difference image
    canny_high: float = 60
    min_edge_px: int = 20  # 8-connected edge components with fewer pixels are removed after Canny
    t_l: int = 15  # T_l: chains/typed pieces shorter than this (points) are dropped; type-vote window
    t_y: float = 25  # T_y: every dual distance of a stem pair must be below this
    scan_factor: float = 4  # the dual search scans up to scan_factor·T_y
    t_r: float = 4.5  # T_r: minimum length/width ratio of a pair's minimum-area rectangle
    min_dual_fraction: float = 0.5  # fraction of an edge's points that must find a dual on the partner
    pcnn_iterations: int = 10  # SPCNN iterations at most
    segmentation: str = "pcnn"  # "pcnn" | "otsu"
    blur_sigma: float = 2.0  # Gaussian smoothing before Canny and Sobel (0: none): stem hairs and leaf veins otherwise break the outlines

    def __post_init__(self):
        # every value in its declared type: t_y=25 given and the default 25 are one setting (a run's
        # rerun key is built from these values, where 25 and 25.0 would read as two)
        for f in fields(self):
            kind = {"float": float, "int": int, float: float, int: int}.get(f.type)
            if kind is not None and not isinstance(getattr(self, f.name), bool):
                setattr(self, f.name, kind(getattr(self, f.name)))


@dataclass(eq=False)
class Pair:
    """Two dual edges of one stem candidate.

    ``edge_a`` scans (type LEFT or UP), ``edge_b`` is its partner (RIGHT or DOWN); both are indices into
    the typed-edge list given to :func:`find_pairs`.  ``dual_index[i]`` is the index in ``chain_b`` of the
    dual of ``chain_a[i]`` (−1: no dual on the partner), ``distance[i]`` its distance in px (NaN: none).
    """

    edge_a: int
    edge_b: int
    type_a: int
    chain_a: np.ndarray  # (N, 2) int (row, col)
    chain_b: np.ndarray  # (M, 2) int (row, col)
    dual_index: np.ndarray  # (N,) int
    distance: np.ndarray  # (N,) float px
    mean_distance: float = field(init=False)
    fraction: float = field(init=False)

    def __post_init__(self):
        self.chain_a = np.asarray(self.chain_a, np.int64).reshape(-1, 2)
        self.chain_b = np.asarray(self.chain_b, np.int64).reshape(-1, 2)
        self.dual_index = np.asarray(self.dual_index, np.int64)
        self.distance = np.asarray(self.distance, np.float64)
        has = self.dual_index >= 0
        self.fraction = float(has.mean()) if len(has) else 0.0
        self.mean_distance = float(self.distance[has].mean()) if has.any() else float("nan")

    @property
    def direction(self) -> tuple[int, int]:
        """Scan direction (d_row, d_col): (0, 1) for a LEFT/RIGHT pair, (1, 0) for an UP/DOWN pair."""
        return SCANS[self.type_a][1]

    @property
    def points_a(self) -> np.ndarray:
        """(K, 2) int points of ``chain_a`` that have a dual."""
        return self.chain_a[self.dual_index >= 0]

    @property
    def points_b(self) -> np.ndarray:
        """(K, 2) int duals of :attr:`points_a` on ``chain_b``, in the same order."""
        return self.chain_b[self.dual_index[self.dual_index >= 0]]

    @property
    def points(self) -> np.ndarray:
        """All points of the pair used by the rectangle filter: all of ``chain_a`` plus the matched duals."""
        return np.concatenate([self.chain_a, self.points_b])


@dataclass(eq=False)
class DemResult:
    """Everything :func:`recognise` computed; masks are bool HxW."""

    mask: np.ndarray  # final stem mask
    segmentation: np.ndarray  # plant segmentation (PCNN or Otsu)
    edge_mask: np.ndarray  # Canny edges after short-component removal
    typed_edges: list  # [(chain (N,2) int, type int)]
    pairs: list  # all stem pairs from the dual search
    kept_pairs: list  # pairs that passed the rectangle filter
    colour_diff: np.ndarray | None = None  # float32 HxW in [0, 1]


# ---------------------------------------------------------------- 1. segmentation


def colour_difference(image_bgr: np.ndarray) -> np.ndarray:
    """G − R of a BGR image, clipped at 0 and divided by its maximum: float32 HxW in [0, 1] (all 0 if G ≤ R)."""
    img = np.asarray(image_bgr)
    if img.ndim != 3 or img.shape[2] < 3:
        raise ValueError(f"expected a BGR image HxWx3, got shape {img.shape}")
    d = np.clip(img[..., 1].astype(np.float32) - img[..., 2].astype(np.float32), 0, None)
    d[~np.isfinite(d)] = 0
    m = float(d.max()) if d.size else 0.0
    return d / m if m > 0 else np.zeros(d.shape, np.float32)


def _normalise(grey: np.ndarray) -> np.ndarray | None:
    """Min–max normalised float64 copy in [0, 1], or None when the image is constant/empty/non-finite."""
    g = np.asarray(grey, np.float64)
    if g.ndim != 2 or g.size == 0:
        raise ValueError(f"expected a 2-D image, got shape {g.shape}")
    g = np.where(np.isfinite(g), g, 0.0)
    lo, hi = float(g.min()), float(g.max())
    if not hi > lo:
        return None
    return (g - lo) / (hi - lo)


def otsu_threshold(s: np.ndarray) -> float:
    """Otsu's threshold of values in [0, 1] on 256 levels, as a float in [0, 1].

    Returned between the two classes: ``(t + 0.5) / 255`` for the boundary after level ``t``; where the
    between-class variance is flat over a run of empty levels, the middle of that run is taken (so a
    two-valued image gets the midpoint, not the lower value).
    """
    q = np.clip(np.rint(np.asarray(s, np.float64) * 255), 0, 255).astype(np.int64)
    hist = np.bincount(q.ravel(), minlength=256).astype(np.float64)
    p = hist / hist.sum()
    w0 = np.cumsum(p)
    mu = np.cumsum(p * np.arange(256))
    mu_t = mu[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        var = (mu_t * w0 - mu) ** 2 / (w0 * (1 - w0))
    var = np.where(np.isfinite(var), var, -1.0)[:255]  # t = 255 leaves class 1 empty
    best = float(var.max())
    t0 = int(np.argmax(var))
    t1 = t0
    while t1 + 1 < len(var) and var[t1 + 1] >= best * (1 - 1e-12):
        t1 += 1
    return ((t0 + t1) / 2 + 0.5) / 255


def otsu_segment(grey: np.ndarray) -> np.ndarray:
    """Bright class of Otsu's threshold on the min–max normalised image: bool HxW (all False if constant)."""
    s = _normalise(grey)
    if s is None:
        return np.zeros(np.shape(grey), bool)
    return s > otsu_threshold(s)


def spcnn_parameters(s: np.ndarray) -> dict | None:
    """Chen et al. (2011) automatic SPCNN parameters for a normalised stimulus ``s`` in [0, 1].

    Returns a dict with alpha_f, beta, v_l, v_e, alpha_e and the Otsu threshold s_prime (all floats), or
    None where they are undefined (zero deviation, Otsu threshold not inside (0, S_max)).
    """
    sigma = float(s.std())
    s_max = float(s.max())
    s_prime = otsu_threshold(s)
    if not (0 < sigma < 1) or not (0 < s_prime < s_max):
        return None
    alpha_f = math.log(1 / sigma)
    ef = math.exp(-alpha_f)
    beta = (s_max / s_prime - 1) / 6
    v_l = 1.0
    v_e = ef + 1 + 6 * beta
    denom = s_prime * (1 - math.exp(-3 * alpha_f)) / (1 - ef) + 6 * beta * v_l * ef
    alpha_e = math.log(v_e / denom)
    return {"alpha_f": alpha_f, "beta": beta, "v_l": v_l, "v_e": v_e, "alpha_e": alpha_e, "s_prime": s_prime}


def pcnn_segment(grey: np.ndarray, params: DemParams = DemParams()) -> np.ndarray:
    """Bright (plant) class of a simplified PCNN with Chen et al.'s automatic parameters: bool HxW.

    Stimulus S: the min–max normalised image.  Initial state U[0] = 0, Y[0] = 0, E[0] = 0 — the
    convention under which Chen et al.'s parameters are derived: at n = 1 every neuron with S > 0
    fires (a trivial wave) and its threshold jumps to V_E = e^{−α_f} + 1 + 6β, which is just enough that
    none fires at n = 2; α_e is set so that a neuron at the Otsu level S' (with its whole neighbourhood
    having fired) reaches the decayed threshold at n = 3 (the three-step sum S'(1 − e^{−3α_f})/(1 − e^{−α_f})
    in α_e).  The result is the first non-trivial firing wave, i.e. the neurons that fire at the first
    n ≥ 2 at which any fires (n = 3 in practice).  Because the formula's linking term 6βV_L·e^{−α_f} is
    not scaled by S', a neuron with S < S_max must exceed S* = (S'·k + 6βe^{−α_f}) / (k + 6βe^{−α_f}),
    k = (1 − e^{−3α_f})/(1 − e^{−α_f}), to fire in that wave: the result is a somewhat stricter bright
    class than Otsu's (exactly Otsu's on a two-valued image); later waves mix in darker pixels whose
    thresholds have decayed, so they are not used.  V_E is raised by a relative 1e−9 so that rounding
    cannot make the brightest pixels re-fire at n = 2.  All-False for constant or all-zero images, or if
    no wave fires within ``params.pcnn_iterations``.
    """
    shape = np.shape(grey)
    s = _normalise(grey)
    if s is None:
        return np.zeros(shape, bool)
    p = spcnn_parameters(s)
    if p is None:
        return np.zeros(shape, bool)
    ef, ee = math.exp(-p["alpha_f"]), math.exp(-p["alpha_e"])
    beta_vl, v_e = p["beta"] * p["v_l"], p["v_e"] * (1 + 1e-9)
    u = np.zeros_like(s)
    e = np.zeros_like(s)
    y = np.zeros_like(s)
    # the plant is the union of the firing waves after the trivial first one, taken until they
    # hold as many pixels as Otsu's bright class: the first wave alone is only the brightest
    # (flash-lit) plant pixels, and later waves fire neurons pulled in by their neighbours' firing,
    # which keeps the plant in one piece where a plain threshold breaks it up
    target = int(np.count_nonzero(s > p["s_prime"]))
    plant = np.zeros(shape, bool)
    for n in range(1, int(params.pcnn_iterations) + 1):
        link = cv2.filter2D(y, cv2.CV_64F, _PCNN_W, borderType=cv2.BORDER_CONSTANT)
        u = ef * u + s * (1 + beta_vl * link)
        fired = u > e
        e = ee * e + v_e * fired
        y = fired.astype(np.float64)
        if n >= 2:
            plant |= fired
            if np.count_nonzero(plant) >= target:
                break
    return plant


def segment(grey: np.ndarray, params: DemParams = DemParams()) -> np.ndarray:
    """Plant segmentation of the colour-difference image by ``params.segmentation``: bool HxW."""
    if params.segmentation == "pcnn":
        return pcnn_segment(grey, params)
    if params.segmentation == "otsu":
        return otsu_segment(grey)
    raise ValueError(f"segmentation must be 'pcnn' or 'otsu', not {params.segmentation!r}")


# ---------------------------------------------------------------- 2. edges


def _grey_float(image: np.ndarray) -> np.ndarray:
    """Colour difference of a BGR image, a uint8 grey image / 255, or a float grey image as is: float32 HxW."""
    img = np.asarray(image)
    if img.ndim == 3:
        return colour_difference(img)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255
    g = img.astype(np.float32)
    g[~np.isfinite(g)] = 0
    return g


def _smooth(grey: np.ndarray, params: DemParams) -> np.ndarray:
    """Gaussian-smoothed float32 copy (σ = ``params.blur_sigma``)."""
    g = np.asarray(grey, np.float32)
    if params.blur_sigma and params.blur_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), float(params.blur_sigma))
    return g


def edges(image: np.ndarray, params: DemParams = DemParams()) -> np.ndarray:
    """Canny edges of the smoothed colour difference (BGR input) or grey image: bool HxW.

    A grey image is float in [0, 1] or uint8.  Canny runs on the smoothed image scaled to 0–255 with
    ``canny_low``/``canny_high``; 8-connected edge components with fewer than ``min_edge_px`` pixels are
    then removed.
    """
    g = _smooth(_grey_float(image), params)
    u8 = np.clip(np.rint(g * 255), 0, 255).astype(np.uint8)
    e = cv2.Canny(u8, float(params.canny_low), float(params.canny_high)) > 0
    if params.min_edge_px > 1 and e.any():
        n, lab, stats, _ = cv2.connectedComponentsWithStats(e.astype(np.uint8), connectivity=8)
        keep = stats[:, cv2.CC_STAT_AREA] >= params.min_edge_px
        keep[0] = False
        e = keep[lab]
    return e


def gradients(image: np.ndarray, params: DemParams = DemParams()) -> tuple[np.ndarray, np.ndarray]:
    """Sobel (3×3) gradients (gx along +col, gy along +row) of the smoothed colour difference: float32 HxW each."""
    g = _smooth(_grey_float(image), params)
    return cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)


# ---------------------------------------------------------------- 3. chains


# ring order E, NE, N, NW, W, SW, S, SE (x1..x8 of the Yokoi connectivity number)
_RING = ((0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1))


def thin(mask: np.ndarray, max_iterations: int = 10) -> np.ndarray:
    """1-px-wide 8-connected version of a (Canny) edge mask: bool HxW.

    Canny edges are one pixel wide except for staircase corners on diagonal runs (a pixel whose two
    orthogonal 4-neighbours, e.g. N and E, already touch diagonally) and occasional 2×2 blocks.  Such a
    pixel is removed when it is *simple* (Yokoi 8-connectivity number 1, so removing it keeps the
    neighbours connected) and not an end point (≥ 2 neighbours).  Pixels are visited in four
    orientation passes × four 2×2 subfields, so no two pixels removed together are neighbours and the
    topology is kept; line ends are never eroded (unlike Zhang–Suen, which eats 4-connected diagonals).
    """
    m = np.pad(np.asarray(mask, bool), 1).astype(np.uint8)
    for _ in range(max_iterations):
        changed = False
        every = np.argwhere(m)
        subfields = [every[(every[:, 0] % 2 == sr) & (every[:, 1] % 2 == sc)] for sr in (0, 1) for sc in (0, 1)]
        for k1, k2 in ((2, 0), (0, 6), (6, 4), (4, 2)):  # N&E, E&S, S&W, W&N
            for pts in subfields:
                if len(pts):
                    pts = pts[m[pts[:, 0], pts[:, 1]] == 1]
                if not len(pts):
                    continue
                x = [m[pts[:, 0] + dr, pts[:, 1] + dc].astype(np.int16) for dr, dc in _RING]
                cand = (x[k1] == 1) & (x[k2] == 1)
                if not cand.any():
                    continue
                xb = [1 - v for v in x]
                yokoi = sum(xb[k] - xb[k] * xb[(k + 1) % 8] * xb[(k + 2) % 8] for k in (0, 2, 4, 6))
                dele = cand & (yokoi == 1) & (sum(x) >= 2)
                if dele.any():
                    d = pts[dele]
                    m[d[:, 0], d[:, 1]] = 0
                    changed = True
        if not changed:
            break
    return m[1:-1, 1:-1].astype(bool)


def sort_edges(edge_mask: np.ndarray, params: DemParams = DemParams()) -> list[np.ndarray]:
    """Ordered 8-connected edge chains: list of (N, 2) int arrays of (row, col), N ≥ ``t_l``.

    The mask is thinned first (:func:`thin`).  In each connected component the longest path (the
    geodesic diameter: farthest pixel from any pixel, then farthest from that, by breadth-first search)
    becomes the main edge; its pixels are removed and each remaining sub-component (a side branch, or the
    other half of a closed contour) is decomposed the same way, giving the lateral edges.  A component
    whose longest path is shorter than ``t_l`` is dropped with all its branches.  Chains come main edge
    first, ordered from one end to the other.
    """
    m = thin(edge_mask)
    pts = np.argwhere(m)
    n = len(pts)
    if n == 0:
        return []
    h, w = m.shape
    idx = np.full((h + 2, w + 2), -1, np.int64)
    idx[pts[:, 0] + 1, pts[:, 1] + 1] = np.arange(n)
    nb = np.stack([idx[pts[:, 0] + 1 + dr, pts[:, 1] + 1 + dc] for dr, dc in _OFFSETS], 1)
    nbl = [[v for v in row if v >= 0] for row in nb.tolist()]
    alive = bytearray(b"\x01") * n
    t_l = int(params.t_l)

    def bfs(src):
        parent = {src: -1}
        order = [src]
        i = 0
        while i < len(order):
            u = order[i]
            i += 1
            for v in nbl[u]:
                if alive[v] and v not in parent:
                    parent[v] = u
                    order.append(v)
        return order, parent

    chains = []
    for seed in range(n):
        if not alive[seed]:
            continue
        work = [seed]
        while work:
            s = work.pop()
            if not alive[s]:
                continue
            order, _ = bfs(s)
            order, parent = bfs(order[-1])
            v, path = order[-1], []
            while v != -1:
                path.append(v)
                v = parent[v]
            if len(path) < t_l:
                for v in order:
                    alive[v] = 0
                continue
            chains.append(pts[path[::-1]])
            for v in path:
                alive[v] = 0
            rest = [v for v in order if alive[v]]
            work.extend(rest[::-1])
    return chains


# ---------------------------------------------------------------- 4–5. types


def raw_edge_types(chain: np.ndarray, grad_x: np.ndarray, grad_y: np.ndarray) -> np.ndarray:
    """Per-point type from the gradient signs, before smoothing: (N,) int in {LEFT, RIGHT, UP, DOWN}.

    |gx| ≥ |gy|: gx > 0 (dark → bright going right) → LEFT boundary of a bright object, else RIGHT;
    otherwise gy > 0 (dark → bright going down) → UP (top boundary), else DOWN.
    """
    c = np.asarray(chain, np.int64).reshape(-1, 2)
    gx = grad_x[c[:, 0], c[:, 1]]
    gy = grad_y[c[:, 0], c[:, 1]]
    horiz = np.abs(gx) >= np.abs(gy)
    return np.where(horiz, np.where(gx > 0, LEFT, RIGHT), np.where(gy > 0, UP, DOWN)).astype(np.int64)


def edge_types(chain: np.ndarray, grad_x: np.ndarray, grad_y: np.ndarray,
               params: DemParams = DemParams()) -> np.ndarray:
    """Type of each chain point: (N,) int in {LEFT=0, RIGHT=1, UP=2, DOWN=3}.

    :func:`raw_edge_types`, then each point relabelled to the majority type among the ``t_l`` points
    centred on it along the chain (window clipped at the chain ends; a tie keeps the point's own type
    when it is among the tied, else the lowest type).
    """
    t = raw_edge_types(chain, grad_x, grad_y)
    n = len(t)
    if n == 0:
        return t
    onehot = np.zeros((n + 1, 4), np.int64)
    onehot[np.arange(1, n + 1), t] = 1
    cs = np.cumsum(onehot, 0)
    half = max(int(params.t_l), 1) // 2
    i = np.arange(n)
    lo, hi = np.clip(i - half, 0, n), np.clip(i + half + 1, 0, n)
    counts = cs[hi] - cs[lo]
    best = counts.argmax(1)
    own = counts[i, t] == counts[i, best]
    return np.where(own, t, best)


def split_by_type(chains: list[np.ndarray], types: list[np.ndarray],
                  params: DemParams = DemParams()) -> list[tuple[np.ndarray, int]]:
    """Chains cut where their type changes: list of (piece (K, 2) int, type int), pieces shorter than ``t_l`` dropped."""
    out = []
    for chain, t in zip(chains, types):
        t = np.asarray(t)
        if len(t) == 0:
            continue
        cuts = np.flatnonzero(np.diff(t) != 0) + 1
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(t)]):
            if b - a >= params.t_l:
                out.append((np.asarray(chain[a:b]), int(t[a])))
    return out


# ---------------------------------------------------------------- 6. dual search


def find_pairs(typed_edges: list[tuple[np.ndarray, int]], shape: tuple[int, int],
               params: DemParams = DemParams()) -> list[Pair]:
    """Stem pairs of dual edges: list of :class:`Pair`.

    From every point of a LEFT edge the row is scanned to the right (+col), from every point of an UP
    edge the column downwards (+row), 1 … ``scan_factor·t_y`` px, for the nearest pixel of the dual type
    (RIGHT, DOWN) on any typed edge (other pixels are passed over).  The partner is the edge reached by
    most points; the edges form a stem pair when at least ``min_dual_fraction`` of the scanning edge's
    points have their dual on the partner and every one of those dual distances is < ``t_y``.  Duals on
    other edges are ignored (``dual_index`` −1).  The scan is vectorised over all points of a type.
    """
    h, w = int(shape[0]), int(shape[1])
    eid = np.full((h, w), -1, np.int64)
    pos = np.full((h, w), -1, np.int64)
    timg = np.full((h, w), -1, np.int8)
    for k, (ch, t) in enumerate(typed_edges):
        ch = np.asarray(ch).reshape(-1, 2)
        eid[ch[:, 0], ch[:, 1]] = k
        pos[ch[:, 0], ch[:, 1]] = np.arange(len(ch))
        timg[ch[:, 0], ch[:, 1]] = t
    reach = max(int(math.ceil(params.scan_factor * params.t_y)), 1)
    steps = np.arange(1, reach + 1)
    pairs = []
    for src_type, (dual_type, (dr, dc)) in SCANS.items():
        ks = [k for k, (_, t) in enumerate(typed_edges) if t == src_type]
        if not ks:
            continue
        chs = [np.asarray(typed_edges[k][0]).reshape(-1, 2) for k in ks]
        pts = np.concatenate(chs)
        bounds = np.cumsum([0] + [len(c) for c in chs])
        rr = pts[:, :1] + dr * steps
        cc = pts[:, 1:] + dc * steps
        inside = (rr < h) & (cc < w)
        rr_c, cc_c = np.minimum(rr, h - 1), np.minimum(cc, w - 1)
        hit = inside & (timg[rr_c, cc_c] == dual_type)
        found = hit.any(1)
        first = hit.argmax(1)
        i = np.arange(len(pts))
        hr, hc = rr_c[i, first], cc_c[i, first]
        hit_edge = np.where(found, eid[hr, hc], -1)
        hit_pos = np.where(found, pos[hr, hc], -1)
        dist = np.where(found, first + 1, np.nan).astype(np.float64)
        for j, k in enumerate(ks):
            s, e = bounds[j], bounds[j + 1]
            he = hit_edge[s:e]
            valid = he >= 0
            if not valid.any():
                continue
            cand, counts = np.unique(he[valid], return_counts=True)
            partner = int(cand[counts.argmax()])
            on = he == partner
            if on.mean() < params.min_dual_fraction or not (dist[s:e][on] < params.t_y).all():
                continue
            pairs.append(Pair(edge_a=k, edge_b=partner, type_a=src_type, chain_a=chs[j],
                              chain_b=np.asarray(typed_edges[partner][0]).reshape(-1, 2),
                              dual_index=np.where(on, hit_pos[s:e], -1),
                              distance=np.where(on, dist[s:e], np.nan)))
    return pairs


# ---------------------------------------------------------------- 7. rectangle filter


def rectangle_ratio(pair: Pair) -> float:
    """Length/width of ``cv2.minAreaRect`` of :attr:`Pair.points` (width floored at 1 px): float."""
    pts = pair.points[:, ::-1].astype(np.float32)  # (x, y)
    if len(pts) < 2:
        return 0.0
    (_, _), (rw, rh), _ = cv2.minAreaRect(pts)
    return float(max(rw, rh) / max(min(rw, rh), 1.0))


def rectangle_filter(pairs: list[Pair], params: DemParams = DemParams()) -> list[Pair]:
    """Pairs whose minimum-area rectangle has length/width > ``t_r``: list of :class:`Pair` (order kept)."""
    return [p for p in pairs if rectangle_ratio(p) > params.t_r]


# ---------------------------------------------------------------- 8. fill


def fill_pairs(pairs: list[Pair], shape: tuple[int, int], segmentation: np.ndarray | None = None,
               params: DemParams = DemParams()) -> np.ndarray:
    """Stem region between the dual edges of ``pairs``, AND the segmentation: bool HxW.

    Each point of ``chain_a`` is joined to its dual; a point without one is joined to the point
    ``round(mean_distance)`` px away in the scan direction.  Consecutive joins along ``chain_a`` bound
    filled quadrilaterals; a quadrilateral is skipped (its two joins still drawn) where the far ends of
    consecutive joins jump by more than max(3, mean_distance/2) px (Chebyshev), i.e. where the dual side
    is not continuous.  ``segmentation`` None: no AND.
    """
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), np.uint8)
    for p in pairs:
        a = p.chain_a
        if len(a) == 0 or not np.isfinite(p.mean_distance):
            continue
        dr, dc = p.direction
        ext = int(round(p.mean_distance))
        b = a + np.array([dr * ext, dc * ext])
        has = p.dual_index >= 0
        b[has] = p.chain_b[p.dual_index[has]]
        axy, bxy = a[:, ::-1].astype(np.int32), b[:, ::-1].astype(np.int32)
        for (x0, y0), (x1, y1) in zip(axy, bxy):
            cv2.line(out, (int(x0), int(y0)), (int(x1), int(y1)), 1, 1, cv2.LINE_8)
        jump = np.abs(np.diff(b, axis=0)).max(1) if len(b) > 1 else np.zeros(0)
        limit = max(3.0, p.mean_distance / 2)
        for i in np.flatnonzero(jump <= limit):
            quad = np.array([axy[i], axy[i + 1], bxy[i + 1], bxy[i]], np.int32)
            cv2.fillPoly(out, [quad], 1)
    mask = out > 0
    if segmentation is not None:
        mask &= np.asarray(segmentation, bool)
    return mask


# ---------------------------------------------------------------- all steps


def recognise(image_bgr: np.ndarray, params: DemParams = DemParams()) -> DemResult:
    """Run the eight DEM steps on a BGR night image: :class:`DemResult` (``mask``: bool HxW stems)."""
    cd = colour_difference(image_bgr)
    seg = segment(cd, params)
    edge_mask = edges(cd, params)
    chains = sort_edges(edge_mask, params)
    gx, gy = gradients(cd, params)
    typed = split_by_type(chains, [edge_types(c, gx, gy, params) for c in chains], params)
    pairs = find_pairs(typed, cd.shape, params)
    kept = rectangle_filter(pairs, params)
    mask = fill_pairs(kept, cd.shape, seg, params)
    return DemResult(mask=mask, segmentation=seg, edge_mask=edge_mask, typed_edges=typed, pairs=pairs,
                     kept_pairs=kept, colour_diff=cd)
