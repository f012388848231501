"""Laser features of Section III and their binary form.

This module owns turning laser scans (ranges over fixed beam bearings) into feature arrays
(:func:`extract_laser_features`, config section ``extract.laser``) and those arrays into labelled
blocks of bits (:func:`laser_bits`, config section ``binarise.laser``):

``laser/lines`` (Table I, 9 bits)
    Long lines.  Each scan is cut into short segments of 2–6 points by the incremental method
    (Nguyen et al. 2005): a segment grows point by point while every point lies within
    ``segment_max_residual`` of its total-least-squares line, consecutive points are at most
    ``segment_max_gap`` apart, and it holds at most ``segment_max_points`` points; a point that
    fits no segment is left out.  Adjacent segments are fused greedily, in scan order, into a
    line while the next segment starts within ``fuse_gap`` of the line's last point, its
    direction differs by at most ``fuse_angle_deg`` (tested only when both have 3+ points: two
    points a few cm apart give no reliable direction), both its end points lie within
    ``fuse_offset`` of the line, and the fused fit's RMS residual stays within ``fuse_rms``.
    Lines at least ``line_min_length`` long (extent of the end points along the line) are kept.
    A line's *distance* is the perpendicular distance of its infinite TLS line from the scanner
    origin.  Bits: ≥1/2/3 lines at 4+ m, at 2–4 m, at under 2 m (bounds and counts in
    ``binarise.laser.lines``).
``laser/boundary`` (Table II, 9 bits)
    The scan boundary is the polygon of the scanner origin and the beam end points in bearing
    order.  Every reading is clipped to ``boundary_cap`` metres and, with ``boundary_no_return:
    cap`` (default), a no-return counts as a point at the cap: free space to at least the cap,
    not a wall; with ``drop`` it is left out and the polygon joins its neighbours.  Invalid
    readings are always left out.  Area by the shoelace formula; MaxDim / MinDim are the extents
    of the boundary points (origin included) along their principal axes (PCA).  Bits: area ≥ 2,
    4, 8 m²; MaxDim ≥ 4, 8, 16 m; MaxDim/MinDim ≥ 1, 4, 8.  Row 6 (ratio ≥ 1) is always true, as
    in the paper; the FIM stage drops constant rows.
``laser/hu`` (Section III-C, vectors, binarised elsewhere)
    Contour pieces: maximal runs of consecutive valid returns whose ranges differ by at most
    ``hu_jump`` from beam to beam, with at least ``hu_min_points`` points.  Each piece is treated
    as a curve of uniform density (each point weighted by half the length of its two polyline
    edges, so the beam density does not matter) and described by the 7 Hu invariants of its
    central moments, normalised as Hu does for images, ``eta_pq = mu_pq / mu_00^(1+(p+q)/2)``,
    and log-scaled with the sign kept, ``-sign(h)·log10|h|`` (|h| floored at 1e-30).  Departure:
    with curve weights ``mu_00`` is a length, so these invariants keep the piece's size in metres
    (in a metric scan, size is information); they are invariant to rotation and translation, and
    to reflection up to the sign of h7.  The vectors are matched against a feature database by
    :mod:`bmmplace.features.featuredb` with ``binarise.laser.hu``, by default on h1-h4 only (departure:
    h5-h7 of near-symmetric pieces such as straight walls are near 0 and flip sign from scan to
    scan, and after the log scale they dominate the distance).
``laser/ranges`` (beyond the paper)
    Histogram of the valid returns' ranges in ``hist_bins`` bins over [0, ``hist_max_range``) m,
    as a share of all valid returns of the scan (no-returns and invalid readings excluded).
    By default (``binarise.laser.ranges.soft``) each return is split linearly between the two
    nearest bin centres, so a small move of the robot shifts weight between neighbouring bins
    gradually instead of flipping whole bits at a bin edge.  Each bin's share becomes thermometer
    bits on a geometric ladder of shares (0.5 % doubling to 16 %: ``binarise.laser.ranges.shares``):
    a ladder of ratios resolves a sparse bin as finely as a crowded one, where equal steps would
    spend all their bits on small shares.  ``scales`` adds the same ladder (times k) on bins of k
    merged neighbours (default 0.5 m and 2 m), so a larger pose change still leaves coarse bits
    unchanged.  This is the paper's "discretising features with continuous values"; the hard
    histogram is kept as ``range_hist`` (for the nearest-neighbour baseline).
``laser/d2`` (beyond the paper)
    The D2 shape distribution (Osada et al. 2002): the histogram of the distances between pairs
    of the scan's end points (every ``d2_step``-th valid return within ``d2_max_range``), soft
    binned in ``d2_bins`` bins.  It is invariant to the robot's heading and, within a room, to
    where it stands, so a place revisited from the other direction keeps its bits.  Each bin
    becomes a *uniform* thermometer code (``levels`` equal steps up to ``top``), whose Hamming
    distance is the histograms' L1 distance: the mixture then ranks places by it.
``laser/pairs`` (beyond the paper)
    The pair distances of D2 split by angle: every pair of end points counts, at each of its
    two ends, in the bin of its distance and of the angle (0-90°, ``pair_angle_bins`` bins)
    between the pair's line and the wall's tangent at that end — the 2-D form of the
    surflet-pair relation histograms of Wahl et al. (2003).  The tangent joins the end point's
    neighbours in beam order and is unknown at a depth jump (a step over ``pair_tangent_gap``).
    Distance and angle both ignore the robot's position and heading, and the angle separates
    pairs across a corridor from pairs along one of its walls, which D2 counts alike.  Bits: a
    uniform thermometer code per cell, as D2's (``binarise.laser.pairs``).
``laser/shape`` (beyond the paper)
    Local shape contexts of the scan's contour (after Belongie et al. 2002), a bag of words.
    Consecutive valid returns within ``shape_max_range`` form contour pieces (a piece breaks
    where two returns lie more than ``shape_gap`` apart), resampled every ``shape_step`` metres
    along the polyline so the beam density does not matter.  Every ``shape_spacing`` metres
    along a piece a key point takes a frame of its own: the wall's normal there (the chord
    ``shape_normal_radius`` either side along the piece, turned a quarter), pointing to the side
    the scanner stands on.  The descriptor is the length of contour, in metres, in each cell of a
    polar grid around the key point — rings out to each of ``shape_radii``, ``shape_sectors``
    sectors of angle from the normal (the first centred on it, a sample split between the two
    nearest) — square-rooted.  The frame moves with the wall, not with the robot, so a corner
    or a doorway seen from another spot or another heading keeps its descriptor, as long as the
    same stretch of wall is in view; the global histograms above change with every part of the
    room that comes into or out of view.  Bits: the words of k-means vocabularies fitted on the
    reference descriptors (``binarise.laser.shape``, ``features.vocabulary``), one per word of
    each vocabulary that a scan's descriptors fall nearest to.
``laser/polar`` (beyond the paper)
    A coarse polar occupancy grid: ``polar_sectors`` bearing sectors × rings between
    ``polar_ring_edges`` (the last ring is open and also takes the no-returns).  A cell's value is
    the share of its sector's beams ending in that ring.  Its bit is set when the cell or one of
    its ``dilate`` angular neighbours reaches a share; ``min_share`` is a ladder of shares, one
    thermometer bit per share and cell (as for the ranges), and the dilation tolerates small
    rotations of the robot.  Off by default (``binarise.laser.polar.enabled``): the grid is tied
    to the robot's heading, so a place revisited facing another way shares few of its bits, and
    on intel, aces and killian adding it lowered the fused recall@1 (scripts/eval_laser.py).

All extraction is deterministic (no randomness) and vectorised over scans with numpy; only the
greedy fusion of short segments into lines walks the segments in Python.
"""

from __future__ import annotations

import functools
import logging
import math

import numpy as np
from scipy.spatial.distance import pdist
from tqdm import tqdm

from bmmplace.errors import ConfigError, DataError, rerun, setting

log = logging.getLogger(__name__)

_CHUNK = 512  # scans per vectorised block (bounds the memory of the window arrays)
_HU_FLOOR = 1e-30  # |h| below this is taken as this before the log
_PIECE_APART = 1e4  # laser/shape: metres between contour pieces on the resampling axis


# ---------------------------------------------------------------------------------------------
# helpers


def _valid_masks(ranges: np.ndarray, max_range: np.ndarray):
    """(returns, no_return): a valid return is finite, > 0 and below the maximum range."""
    r = ranges.astype(np.float64)
    finite = np.isfinite(r)
    rf = np.where(finite, r, 0.0)
    ok = finite & (rf > 0)
    no_ret = ok & (rf >= max_range[:, None])
    return ok & ~no_ret, no_ret, rf


def _tls(n, sx, sy, sxx, sxy, syy):
    """Total-least-squares line from point sums: centroid, direction angle, smallest eigenvalue."""
    with np.errstate(invalid="ignore", divide="ignore"):
        cx, cy = sx / n, sy / n
        a = sxx / n - cx * cx
        b = sxy / n - cx * cy
        c = syy / n - cy * cy
    phi = 0.5 * np.arctan2(2 * b, a - c)
    lam_min = 0.5 * (a + c) - np.sqrt(0.25 * (a - c) ** 2 + b * b)
    return cx, cy, phi, np.maximum(lam_min, 0.0)


# ---------------------------------------------------------------------------------------------
# Table I: lines


def _segments(x, y, ok, kmax, max_res, max_gap):
    """Incremental short segments of 2..kmax points for a block of scans.

    Returns (scan, start, length) arrays, in scan then bearing order.
    """
    S, n = x.shape
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    # link[i]: points i and i+1 may share a segment (both returns, close enough)
    link = ok[:, :-1] & ok[:, 1:] & (np.hypot(np.diff(x, axis=1), np.diff(y, axis=1)) <= max_gap)
    # longest[s, i]: the incremental segment starting at i holds this many points (1 = none)
    longest = np.ones((S, n), np.int64)
    alive = np.zeros((S, n), bool)
    alive[:, :-1] = link
    longest[alive] = 2
    linkc = np.concatenate([np.zeros((S, 1), np.int64), np.cumsum(link, axis=1)], axis=1)
    for k in range(3, kmax + 1):
        m = n - k + 1
        if m <= 0:
            break
        # all k-1 links inside the window
        chained = (linkc[:, k - 1 : k - 1 + m] - linkc[:, :m]) == k - 1
        wx = np.lib.stride_tricks.sliding_window_view(x, k, axis=1)
        wy = np.lib.stride_tricks.sliding_window_view(y, k, axis=1)
        cx, cy = wx.mean(axis=2), wy.mean(axis=2)
        dx, dy = wx - cx[..., None], wy - cy[..., None]
        phi = 0.5 * np.arctan2(2 * (dx * dy).sum(axis=2), (dx * dx).sum(axis=2) - (dy * dy).sum(axis=2))
        res = np.abs(dx * -np.sin(phi)[..., None] + dy * np.cos(phi)[..., None]).max(axis=2)
        grow = alive[:, :m] & chained & (res <= max_res)
        longest[:, :m][grow] = k
        alive = np.zeros((S, n), bool)
        alive[:, :m] = grow
    # walk the scans: a segment ends where it cannot grow, the next starts at the next point
    pos = np.zeros(S, np.int64)
    rows = np.arange(S)
    out_s, out_i, out_k = [], [], []
    while True:
        act = pos < n
        if not act.any():
            break
        r, p = rows[act], pos[act]
        k = longest[r, p]
        keep = k >= 2
        out_s.append(r[keep])
        out_i.append(p[keep])
        out_k.append(k[keep])
        pos[act] = p + k
    s = np.concatenate(out_s)
    i = np.concatenate(out_i)
    k = np.concatenate(out_k)
    order = np.lexsort((i, s))
    return s[order], i[order], k[order]


def _lines_block(x, y, ok, cfg):
    """Long lines of a block of scans: (scan index, distance, length, normal angle) arrays."""
    kmax = cfg["segment_max_points"]
    seg_s, seg_i, seg_k = _segments(x, y, ok, kmax, cfg["segment_max_residual"], cfg["segment_max_gap"])
    fuse_gap = cfg["fuse_gap"]
    fuse_ang = math.radians(cfg["fuse_angle_deg"])
    fuse_off = cfg["fuse_offset"]
    fuse_rms2 = cfg["fuse_rms"] ** 2
    min_len = cfg["line_min_length"]
    if len(seg_s) == 0:
        return (np.zeros(0, np.int64),) + (np.zeros(0),) * 3
    # per-segment point sums through prefix sums along each scan
    S, n = x.shape
    xs, ys = np.where(ok, x, 0.0), np.where(ok, y, 0.0)

    def pref(a):
        return np.concatenate([np.zeros((S, 1)), np.cumsum(a, axis=1)], axis=1)

    sums = []
    j = seg_i + seg_k
    for a in (xs, ys, xs * xs, xs * ys, ys * ys):
        P = pref(a)
        sums.append(P[seg_s, j] - P[seg_s, seg_i])
    kk = seg_k.astype(np.float64)
    _, _, seg_phi, _ = _tls(kk, *sums)
    fx, fy = x[seg_s, seg_i], y[seg_s, seg_i]  # first point
    lx, ly = x[seg_s, j - 1], y[seg_s, j - 1]  # last point

    # greedy fusion in scan order (sequential by nature: each test is against the fused line)
    L = dict(scan=[], dist=[], length=[], angle=[])
    cols = [seg_s.tolist(), seg_k.tolist(), seg_phi.tolist(), fx.tolist(), fy.tolist(), lx.tolist(), ly.tolist()] + [
        s.tolist() for s in sums
    ]
    cos, sin, atan2, sqrt, hypot, pi = math.cos, math.sin, math.atan2, math.sqrt, math.hypot, math.pi

    def close(st):
        # st = [scan, n, sx, sy, sxx, sxy, syy, first x, first y, last x, last y, npts_max]
        scan, m, sx, sy, sxx, sxy, syy, ax, ay, bx, by = st[:11]
        cx, cy = sx / m, sy / m
        phi = 0.5 * atan2(2 * (sxy / m - cx * cy), (sxx / m - cx * cx) - (syy / m - cy * cy))
        ux, uy = cos(phi), sin(phi)
        length = abs((bx - ax) * ux + (by - ay) * uy)
        if length >= min_len:
            L["scan"].append(scan)
            L["dist"].append(abs(-cx * uy + cy * ux))
            L["length"].append(length)
            L["angle"].append(atan2(ux, -uy))  # bearing of the line's normal

    st = None
    for scan, k, phi, ax, ay, bx, by, sx, sy, sxx, sxy, syy in zip(*cols):
        if st is not None and st[0] == scan and hypot(ax - st[9], ay - st[10]) <= fuse_gap:
            m = st[1]
            cx, cy = st[2] / m, st[3] / m
            lphi = 0.5 * atan2(2 * (st[5] / m - cx * cy), (st[4] / m - cx * cx) - (st[6] / m - cy * cy))
            d = abs(phi - lphi) % pi
            d = min(d, pi - d)
            nx, ny = -sin(lphi), cos(lphi)
            if (
                (k < 3 or st[11] < 3 or d <= fuse_ang)
                and abs((ax - cx) * nx + (ay - cy) * ny) <= fuse_off
                and abs((bx - cx) * nx + (by - cy) * ny) <= fuse_off
            ):
                m2 = m + k
                t = [st[2] + sx, st[3] + sy, st[4] + sxx, st[5] + sxy, st[6] + syy]
                ccx, ccy = t[0] / m2, t[1] / m2
                a = t[2] / m2 - ccx * ccx
                b = t[3] / m2 - ccx * ccy
                c = t[4] / m2 - ccy * ccy
                lam = 0.5 * (a + c) - sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
                if lam <= fuse_rms2:
                    st = [scan, m2] + t + [st[7], st[8], bx, by, max(st[11], k)]
                    continue
        if st is not None:
            close(st)
        st = [scan, k, sx, sy, sxx, sxy, syy, ax, ay, bx, by, k]
    close(st)
    return (np.asarray(L["scan"], np.int64), np.asarray(L["dist"]), np.asarray(L["length"]), np.asarray(L["angle"]))


# ---------------------------------------------------------------------------------------------
# Table II: boundary


def _boundary_block(r, angles, ret, no_ret, cfg):
    """(S, 3) area, MaxDim, MinDim of the scan boundary polygon (see the module docstring)."""
    cap = cfg["boundary_cap"]
    mode = cfg["boundary_no_return"]
    use = ret | no_ret if mode == "cap" else ret
    rr = np.where(no_ret, cap, np.minimum(r, cap))
    x = np.where(use, rr * np.cos(angles), 0.0)
    y = np.where(use, rr * np.sin(angles), 0.0)
    # shoelace over the used points in bearing order plus the origin: an unused point is
    # replaced by the last used one before it (or the origin), which adds zero-area terms only
    S, n = r.shape
    idx = np.where(use, np.arange(n), -1)
    idx = np.maximum.accumulate(idx, axis=1)
    has = idx >= 0
    rows = np.arange(S)[:, None]
    fx = np.where(has, x[rows, np.maximum(idx, 0)], 0.0)
    fy = np.where(has, y[rows, np.maximum(idx, 0)], 0.0)
    px = np.concatenate([np.zeros((S, 1)), fx, np.zeros((S, 1))], axis=1)
    py = np.concatenate([np.zeros((S, 1)), fy, np.zeros((S, 1))], axis=1)
    area = 0.5 * np.abs((px[:, :-1] * py[:, 1:] - px[:, 1:] * py[:, :-1]).sum(axis=1))
    # PCA of the boundary points (used end points and the origin)
    w = use.astype(np.float64)
    m = w.sum(axis=1) + 1.0
    cx, cy = (x * w).sum(axis=1) / m, (y * w).sum(axis=1) / m
    dx, dy = (x - cx[:, None]) * w, (y - cy[:, None]) * w
    a = (dx * dx).sum(axis=1) + cx * cx
    b = (dx * dy).sum(axis=1) + cx * cy
    c = (dy * dy).sum(axis=1) + cy * cy
    phi = 0.5 * np.arctan2(2 * b, a - c)
    ux, uy = np.cos(phi)[:, None], np.sin(phi)[:, None]
    pu = x * ux + y * uy  # origin projects to 0 on both axes
    pv = -x * uy + y * ux
    big = np.inf
    d1 = np.maximum(np.where(use, pu, -big).max(axis=1), 0) - np.minimum(np.where(use, pu, big).min(axis=1), 0)
    d2 = np.maximum(np.where(use, pv, -big).max(axis=1), 0) - np.minimum(np.where(use, pv, big).min(axis=1), 0)
    d1, d2 = np.nan_to_num(d1, posinf=0, neginf=0), np.nan_to_num(d2, posinf=0, neginf=0)
    return np.stack([area, np.maximum(d1, d2), np.minimum(d1, d2)], axis=1)


# ---------------------------------------------------------------------------------------------
# Section III-C: Hu moments


def hu_invariants(x, y, w, piece):
    """The 7 log-scaled Hu invariants of weighted point sets.

    ``x, y, w`` are 1-D arrays of points and their weights, ``piece`` a non-decreasing 0-based
    piece id per point.  Returns (n_pieces, 7) float64: ``-sign(h) log10 |h|`` of Hu's
    h1..h7 computed from ``eta_pq = mu_pq / mu_00^(1 + (p+q)/2)``.
    """
    npc = int(piece[-1]) + 1 if len(piece) else 0
    if npc == 0:
        return np.zeros((0, 7))

    def bc(v):
        return np.bincount(piece, weights=v, minlength=npc)

    m00 = bc(w)
    with np.errstate(invalid="ignore", divide="ignore"):
        cx, cy = bc(w * x) / m00, bc(w * y) / m00
    dx, dy = x - cx[piece], y - cy[piece]
    wx, wy = w * dx, w * dy

    def eta(v, order):
        with np.errstate(invalid="ignore", divide="ignore"):
            return bc(v) / m00 ** (1 + order / 2)

    n20, n02, n11 = eta(wx * dx, 2), eta(wy * dy, 2), eta(wx * dy, 2)
    n30, n03 = eta(wx * dx * dx, 3), eta(wy * dy * dy, 3)
    n21, n12 = eta(wx * dx * dy, 3), eta(wx * dy * dy, 3)
    a, b = n30 + n12, n21 + n03
    h = np.empty((npc, 7))
    h[:, 0] = n20 + n02
    h[:, 1] = (n20 - n02) ** 2 + 4 * n11**2
    h[:, 2] = (n30 - 3 * n12) ** 2 + (3 * n21 - n03) ** 2
    h[:, 3] = a**2 + b**2
    h[:, 4] = (n30 - 3 * n12) * a * (a**2 - 3 * b**2) + (3 * n21 - n03) * b * (3 * a**2 - b**2)
    h[:, 5] = (n20 - n02) * (a**2 - b**2) + 4 * n11 * a * b
    h[:, 6] = (3 * n21 - n03) * a * (a**2 - 3 * b**2) - (n30 - 3 * n12) * b * (3 * a**2 - b**2)
    return -np.sign(h) * np.log10(np.maximum(np.abs(h), _HU_FLOOR))


def _hu_block(x, y, ret, r, cfg):
    """Hu vectors of the contour pieces of a block of scans: (scan index per piece, (P, 7))."""
    jump = cfg["hu_jump"]
    min_pts = cfg["hu_min_points"]
    S, n = x.shape
    brk = np.ones((S, n), bool)  # a piece starts at beam i
    brk[:, 1:] = ~(ret[:, 1:] & ret[:, :-1] & (np.abs(np.diff(r, axis=1)) <= jump))
    flat_ret = ret.ravel()
    start = (brk.ravel() & flat_ret)[flat_ret]
    pid = np.cumsum(start) - 1  # piece id of each return, in scan order
    if len(pid) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 7))
    px, py = x.ravel()[flat_ret], y.ravel()[flat_ret]
    scan_of = np.repeat(np.arange(S), n)[flat_ret]
    counts = np.bincount(pid)
    keep_piece = counts >= min_pts
    keep = keep_piece[pid]
    px, py, pid, scan_of = px[keep], py[keep], pid[keep], scan_of[keep]
    if len(pid) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 7))
    pid = np.cumsum(np.r_[True, pid[1:] != pid[:-1]]) - 1
    # curve weights: half of each adjacent edge inside the piece
    seg = np.hypot(np.diff(px), np.diff(py))
    seg[pid[1:] != pid[:-1]] = 0.0
    w = np.zeros(len(px))
    w[:-1] += 0.5 * seg
    w[1:] += 0.5 * seg
    piece_scan = scan_of[np.r_[True, pid[1:] != pid[:-1]]]
    m00 = np.bincount(pid, weights=w)
    hu = hu_invariants(px, py, w, pid)
    good = m00 > 1e-9  # a piece of coincident points has no shape
    return piece_scan[good], hu[good]


# ---------------------------------------------------------------------------------------------
# beyond the paper: range histogram and polar grid


def _hist_block(r, ret, cfg):
    """(hard, soft) range histograms of a block of scans, as shares of the valid returns.

    hard: each return counts in the bin holding it.  soft: each return's unit weight is split
    linearly between the two bins whose centres enclose it (a triangular kernel one bin wide),
    so a wall moving a few cm across a bin edge moves a few % of its weight, not all of it.
    Weight falling outside the outer bin centres' reach (below 0 or from ``hist_max_range``
    on) is lost, as returns beyond the range are in the hard histogram.
    """
    bins = cfg["hist_bins"]
    top = cfg["hist_max_range"]
    S, n = r.shape
    width = top / bins
    tot = np.maximum(ret.sum(axis=1, keepdims=True), 1)
    rows = np.arange(S)[:, None] * bins
    b = np.floor(r / width).astype(np.int64)
    inb = ret & (b < bins)
    h = np.bincount((rows + np.minimum(b, bins - 1))[inb], minlength=S * bins).reshape(S, bins)
    u = r / width - 0.5  # position in units of bins, 0 = first bin centre
    lo = np.floor(u).astype(np.int64)
    frac = u - lo
    soft = np.zeros(S * bins)
    for idx, wgt in ((lo, 1.0 - frac), (lo + 1, frac)):
        ok = ret & (idx >= 0) & (idx < bins)
        soft += np.bincount((rows + np.clip(idx, 0, bins - 1))[ok], weights=wgt[ok], minlength=S * bins)
    return h / tot, soft.reshape(S, bins) / tot


def _polar_block(r, angles, ret, no_ret, cfg):
    edges = np.asarray(cfg["polar_ring_edges"], np.float64)
    if edges.ndim != 1 or len(edges) < 1 or np.any(np.diff(edges) <= 0):
        raise ConfigError(
            f"extract.laser.polar_ring_edges must be increasing numbers, not {edges.tolist()}",
            hint="e.g. [0.0, 1.0, 2.0, 4.0, 8.0, 16.0]",
        )
    n_sec = cfg["polar_sectors"]
    n_ring = len(edges)
    S, n = r.shape
    step = (angles[-1] - angles[0]) / max(n - 1, 1)
    span = angles[-1] - angles[0] + step
    sec = np.minimum(((angles - angles[0]) / span * n_sec).astype(np.int64), n_sec - 1)
    ring = np.searchsorted(edges, r, side="right") - 1  # last ring is open-ended
    ring = np.where(no_ret, n_ring - 1, np.clip(ring, 0, n_ring - 1))
    use = (ret & (r >= edges[0])) | no_ret
    cell = (np.arange(S)[:, None] * n_sec + sec[None, :]) * n_ring + ring
    g = np.bincount(cell[use], minlength=S * n_sec * n_ring).reshape(S, n_sec, n_ring)
    beams = np.bincount(sec, minlength=n_sec).astype(np.float64)
    return (g / beams[None, :, None]).reshape(S, n_sec * n_ring)


def _tangent_angles(px, py, gap: float) -> np.ndarray:
    """Undirected tangent direction (radians in [0, pi)) at each end point, NaN where unknown.

    From the end point before to the one after it, in beam order; unknown at the first and the
    last and where either step is longer than ``gap`` (a depth jump: the two neighbours lie on
    different surfaces).
    """
    t = np.full(len(px), np.nan)
    if len(px) < 3:
        return t
    step = np.hypot(np.diff(px), np.diff(py))
    ok = (step[:-1] <= gap) & (step[1:] <= gap)
    t[1:-1] = np.where(ok, np.arctan2(py[2:] - py[:-2], px[2:] - px[:-2]) % np.pi, np.nan)
    return t


@functools.lru_cache(maxsize=32)
def _pair_indices(m: int):
    """``np.triu_indices(m, 1)`` as int32 (pdist's pair order), kept for the last 32 sizes: a
    scan's neighbours in the log have about as many end points (at most 16 MiB for 361 beams)."""
    i, j = np.triu_indices(m, 1)
    return i.astype(np.int32), j.astype(np.int32)


def _soft_index(u: np.ndarray, bins: int):
    """Linear split of positions ``u`` (in bins, centre-relative) between two neighbouring bins.

    Returns ``(lo, hi, w_lo, w_hi)`` as indices into ``bins + 2`` slots, slot 0 and ``bins + 1``
    collecting what falls off either end (pairs up to 2 x d2_max_range apart).
    """
    lo = np.floor(u).astype(np.int64)
    frac = u - lo
    return np.minimum(lo + 1, bins + 1), np.minimum(lo + 2, bins + 1), 1.0 - frac, frac


def _contour_samples(px, py, gap: float, step: float):
    """Points every ``step`` m along the polyline pieces of one scan's returns ``px, py`` (in beam
    order; a piece breaks where consecutive returns lie more than ``gap`` apart).
    Returns (points (m, 2), piece id (m,))."""
    empty = np.zeros((0, 2)), np.zeros(0, np.int64)
    if len(px) < 2:
        return empty
    d = np.hypot(np.diff(px), np.diff(py))
    brk = d > gap
    piece = np.concatenate([[0], np.cumsum(brk)])
    # Arc length along the pieces; each piece is moved this far from the last along the axis so
    # that one interpolation over the whole scan never crosses a break.
    s = np.concatenate([[0.0], np.cumsum(np.where(brk, 0.0, d))]) + piece * _PIECE_APART
    first = np.flatnonzero(np.r_[True, brk])
    last = np.r_[first[1:] - 1, len(px) - 1]
    length = s[last] - s[first]
    n = np.where(length >= step, np.floor(length / step + 1e-9).astype(np.int64) + 1, 0)
    if n.sum() == 0:
        return empty
    pid = np.repeat(np.arange(len(n)), n)
    k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
    t = s[first][pid] + step * k
    return np.stack([np.interp(t, s, px), np.interp(t, s, py)], axis=1), pid


def shape_contexts(px, py, cfg) -> np.ndarray:
    """The local shape contexts (``laser/shape``) of one scan's returns ``px, py`` (metres, the
    scanner at the origin, in beam order): (k, rings × sectors) float64, ring-major."""
    px, py = np.asarray(px, np.float64), np.asarray(py, np.float64)
    step = float(cfg["shape_step"])
    radii = np.asarray(cfg["shape_radii"], np.float64)
    sectors = int(cfg["shape_sectors"])
    dim = len(radii) * sectors
    P, pid = _contour_samples(px, py, cfg["shape_gap"], step)
    if len(P) == 0:
        return np.zeros((0, dim))
    every = max(1, int(round(cfg["shape_spacing"] / step)))
    half = max(1, int(round(cfg["shape_normal_radius"] / step)))
    first = np.flatnonzero(np.r_[True, pid[1:] != pid[:-1]])
    size = np.diff(np.r_[first, len(pid)])
    start, end = np.repeat(first, size), np.repeat(first + size - 1, size)
    idx = np.arange(len(P))
    keys = idx[(idx - start) % every == 0]
    # The wall's direction at a key point: the chord between the samples `half` either side,
    # within its piece (shorter at a piece's ends; a piece of one sample gives none and is left out).
    chord = P[np.minimum(keys + half, end[keys])] - P[np.maximum(keys - half, start[keys])]
    norm = np.hypot(chord[:, 0], chord[:, 1])
    ok = norm >= 0.5 * step
    keys, chord, norm = keys[ok], chord[ok], norm[ok]
    if len(keys) == 0:
        return np.zeros((0, dim))
    nx, ny = -chord[:, 1] / norm, chord[:, 0] / norm
    away = nx * P[keys, 0] + ny * P[keys, 1] > 0  # the normal points away from the scanner: turn it
    nx, ny = np.where(away, -nx, nx), np.where(away, -ny, ny)
    from scipy.spatial import cKDTree

    pairs = cKDTree(P[keys]).sparse_distance_matrix(cKDTree(P), radii[-1], output_type="ndarray")
    of, nb, rr = pairs["i"].astype(np.int64), pairs["j"].astype(np.int64), pairs["v"]
    vx, vy = P[nb, 0] - P[keys[of], 0], P[nb, 1] - P[keys[of], 1]
    # Angle from the normal, counter-clockwise (tangent axis = the normal turned clockwise).
    ang = np.arctan2(vx * ny[of] - vy * nx[of], vx * nx[of] + vy * ny[of])
    # Soft in both coordinates (bilinear): a sample's length is split between the two sectors
    # whose centres it lies between (sector k centred k * 360/sectors deg from the normal) and
    # between the two rings whose mid-radii it lies between (all of it to the first or last ring
    # inside their mid-radii), so a wall at a cell's edge does not flip from scan to scan; the
    # wall's own run, at +-90 deg, sits on a sector centre when ``sectors`` is a multiple of 4.
    u = (ang + np.pi) / (2 * np.pi) * sectors
    lo = np.floor(u)
    frac = u - lo
    lo = lo.astype(np.int64) % sectors
    inside = (rr > 1e-9) & (rr < radii[-1])
    mids = 0.5 * (radii + np.r_[0.0, radii[:-1]])
    v = np.interp(rr, mids, np.arange(len(radii), dtype=np.float64))
    r0 = np.minimum(np.floor(v).astype(np.int64), len(radii) - 1)
    rf = v - r0
    r1 = np.minimum(r0 + 1, len(radii) - 1)
    of, lo, frac, r0, r1, rf = of[inside], lo[inside], frac[inside], r0[inside], r1[inside], rf[inside]
    hi = (lo + 1) % sectors
    c0, c1 = of * dim + r0 * sectors, of * dim + r1 * sectors
    H = np.bincount(
        np.concatenate([c0 + lo, c0 + hi, c1 + lo, c1 + hi]),
        weights=np.concatenate([(1.0 - rf) * (1.0 - frac), (1.0 - rf) * frac, rf * (1.0 - frac), rf * frac]),
        minlength=len(keys) * dim,
    )
    return np.sqrt(H.reshape(len(keys), dim) * step)


def _shape_block(x, y, ret, r, cfg):
    """Shape contexts of a block of scans: (scan index per descriptor, (P, rings × sectors))."""
    radii = np.asarray(cfg["shape_radii"], np.float64)
    if radii.ndim != 1 or len(radii) < 1 or radii[0] <= 0 or np.any(np.diff(radii) <= 0):
        raise ConfigError(
            f"extract.laser.shape_radii must be increasing positive numbers, not {radii.tolist()}",
            hint="e.g. [0.25, 0.55, 1.05, 1.65, 2.45]",
        )
    use = ret & (r < cfg["shape_max_range"])
    # Scan by scan: a scan's descriptors then come out bit for bit the same whichever block of
    # scans it is extracted in (workers, checkpoint chunks), as every other laser feature does;
    # one search over a whole block (each scan moved far along x) was 20 % faster but rounds
    # the far-moved coordinates differently per block.
    scans, rows = [], []
    for i in range(x.shape[0]):
        m = use[i]
        D = shape_contexts(x[i, m], y[i, m], cfg)
        scans.append(np.full(len(D), i, np.int64))
        rows.append(D)
    if not rows:
        return np.zeros(0, np.int64), np.zeros((0, len(radii) * int(cfg["shape_sectors"])))
    return np.concatenate(scans), np.concatenate(rows)


def _d2_block(x, y, ret, r, cfg):
    """D2 shape distribution and pair-angle histogram of a block of scans, soft-binned, as shares.

    D2 (Osada et al. 2002): the distances between every pair of the scan's end points (every
    ``d2_step``-th valid return within ``d2_max_range``) are histogrammed in ``d2_bins`` bins
    over [0, ``d2_max_range``).  A pair distance depends only on where the walls are, not on
    where the robot stands or which way it faces, so a room revisited from the other direction
    gives the same histogram (the range histogram and the polar grid change with the robot's
    position and heading).  Each distance is split linearly between its two nearest bin centres,
    as the soft range histogram.

    Pairs (with ``pair_angle_bins`` > 0): the same distances, each counted at both ends of the
    pair in the bin of the angle between the pair's line and the wall's tangent there (0-90°
    in ``pair_angle_bins`` equal bins) — the 2-D form of the surflet-pair relation histograms
    of Wahl et al. (2003).  Both the distance and the angle are unchanged by the robot's
    position and heading, and the angle tells apart what D2 mixes: pairs across a corridor
    (perpendicular to both walls) from pairs along one wall (parallel to it).  An end point
    whose tangent is unknown (at a depth jump) leaves its end of the pair out.
    """
    bins, top, step = cfg["d2_bins"], cfg["d2_max_range"], cfg["d2_step"]
    n_ang, gap = cfg["pair_angle_bins"], cfg["pair_tangent_gap"]
    S = r.shape[0]
    width = top / bins
    out = np.zeros((S, bins))
    pairs = np.zeros((S, n_ang * bins))
    # cos of the angle-bin edges 90°·k/n_ang, k = n_ang - 1 … 1, ascending: an angle of
    # cosine c lies in bin n_ang - 1 - (the edges below c).
    edges_cos = np.cos(np.pi / 2 * np.arange(n_ang - 1, 0, -1) / max(n_ang, 1))
    for s in range(S):
        keep = np.flatnonzero(ret[s] & (r[s] < top))[::step]
        if len(keep) < 2:
            continue
        px, py = x[s, keep], y[s, keep]
        # pdist: every pair once, in C (with every return a 361-beam scan has 65,000 pairs),
        # in the order of np.triu_indices(len(keep), 1).
        dist = pdist(np.column_stack([px, py]))
        lo, hi, w_lo, w_hi = _soft_index(dist / width - 0.5, bins)
        h = np.bincount(lo, weights=w_lo, minlength=bins + 2)
        h += np.bincount(hi, weights=w_hi, minlength=bins + 2)
        out[s] = h[1 : bins + 1] / len(dist)
        if n_ang == 0:
            continue
        t = _tangent_angles(px, py, gap)
        i, j = _pair_indices(len(keep))
        dx, dy = px[j] - px[i], py[j] - py[i]
        # |cos| of the angle between the pair's line and each end's tangent, binned by the
        # cosines of the bin edges (no arctan per pair); an unknown tangent (NaN) or a
        # repeated point (distance 0) goes to the extra bin n_ang, which is dropped.
        with np.errstate(invalid="ignore", divide="ignore"):
            ct, st = np.cos(t), np.sin(t)
            cos_i = np.abs(ct[i] * dx + st[i] * dy) / dist
            cos_j = np.abs(ct[j] * dx + st[j] * dy) / dist
        cells = []
        for c in (cos_i, cos_j):
            a = (n_ang - 1) - np.searchsorted(edges_cos, c, side="left")
            a[~np.isfinite(c)] = n_ang
            cells.append(a * (bins + 2))
        a = np.concatenate(cells)
        hp = np.bincount(
            np.concatenate([a + np.tile(lo, 2), a + np.tile(hi, 2)]),
            weights=np.concatenate([np.tile(w_lo, 2), np.tile(w_hi, 2)]),
            minlength=(n_ang + 1) * (bins + 2),
        )
        ends = int(np.count_nonzero(a < n_ang * (bins + 2)))
        if ends:
            pairs[s] = hp[: n_ang * (bins + 2)].reshape(n_ang, bins + 2)[:, 1 : bins + 1].ravel() / ends
    return out, pairs


# ---------------------------------------------------------------------------------------------
# public API


def extract_laser_features(ranges, angles, max_range, cfg: dict, *, progress=False) -> dict[str, np.ndarray]:
    """Compute the laser features of every scan.

    Args:
        ranges: (n_scans, n_beams) ranges in metres, as read (invalid and no-return included).
        angles: (n_beams,) beam bearings relative to the robot heading, radians, increasing.
        max_range: (n_scans,) or a scalar; a reading at or beyond it is a no-return.
        cfg: the ``extract.laser`` config section.
        progress: show a tqdm bar over blocks of scans.

    Returns flat arrays (ready for HDF5):
        ``line_distance`` (L,), ``line_length`` (L,), ``line_angle`` (L,) normal bearing of each
        long line, ``line_offsets`` (n+1,) int64 — scan i owns lines ``[off[i], off[i+1])``;
        ``boundary`` (n, 3) area m², MaxDim m, MinDim m;
        ``hu`` (H, 7) float32 and ``hu_offsets`` (n+1,) int64, the same CSR layout;
        ``shape`` (K, rings × sectors) float32 and ``shape_offsets`` (n+1,) int64, the shape
        contexts of ``laser/shape`` in the same layout;
        ``range_hist`` (n, hist_bins) share of valid returns per range bin;
        ``range_hist_soft`` (n, hist_bins) the same with each return split linearly between the
        two nearest bin centres;
        ``polar`` (n, polar_sectors * rings) share of each sector's beams per ring, sector-major;
        ``d2`` (n, d2_bins) the soft D2 shape distribution, share of end-point pairs per distance bin;
        ``pairs`` (n, pair_angle_bins * d2_bins) the pair-angle histogram, angle-major: share of
        the pairs' ends per (angle to the tangent, distance) bin;
        ``range_hist_edges`` (hist_bins+1,), ``d2_edges`` (d2_bins+1,) and ``polar_ring_edges``
        (rings,), the bin edges in
        metres, so that :func:`laser_bits` can name the bits.
    """
    R = np.asarray(ranges, dtype=np.float64)
    if R.ndim != 2:
        raise ConfigError(f"ranges must be a 2-D array (scans × beams), not shape {R.shape}")
    A = np.asarray(angles, dtype=np.float64)
    if A.shape != (R.shape[1],):
        raise ConfigError(f"angles has shape {A.shape}, expected ({R.shape[1]},) — one per beam")
    S = R.shape[0]
    MR = np.broadcast_to(np.asarray(max_range, dtype=np.float64), (S,))
    cosA, sinA = np.cos(A), np.sin(A)
    parts = {k: [] for k in ("ls", "ld", "ll", "la", "bd", "hs", "hu", "rh", "rs", "po", "d2", "pa", "ss", "sh")}
    for lo in tqdm(range(0, max(S, 1), _CHUNK), disable=not progress, desc="laser", unit="block"):
        hi = min(lo + _CHUNK, S)
        if hi <= lo:
            break
        ret, no_ret, r = _valid_masks(R[lo:hi], MR[lo:hi])
        x, y = r * cosA, r * sinA
        ls, ld, ll, la = _lines_block(x, y, ret, cfg)
        parts["ls"].append(ls + lo)
        parts["ld"].append(ld)
        parts["ll"].append(ll)
        parts["la"].append(la)
        parts["bd"].append(_boundary_block(r, A, ret, no_ret, cfg))
        hs, hu = _hu_block(x, y, ret, r, cfg)
        parts["hs"].append(hs + lo)
        parts["hu"].append(hu)
        hard, soft = _hist_block(r, ret, cfg)
        parts["rh"].append(hard)
        parts["rs"].append(soft)
        parts["po"].append(_polar_block(r, A, ret, no_ret, cfg))
        d2, pa = _d2_block(x, y, ret, r, cfg)
        parts["d2"].append(d2)
        parts["pa"].append(pa)
        ss, sh = _shape_block(x, y, ret, r, cfg)
        parts["ss"].append(ss + lo)
        parts["sh"].append(sh)

    def cat(key, shape):
        return np.concatenate(parts[key]) if parts[key] else np.zeros(shape)

    def offsets(scan_idx):
        return np.concatenate([[0], np.cumsum(np.bincount(scan_idx, minlength=S))]).astype(np.int64)

    ls = cat("ls", 0).astype(np.int64)
    hs = cat("hs", 0).astype(np.int64)
    ss = cat("ss", 0).astype(np.int64)
    out = {
        "line_distance": cat("ld", 0).astype(np.float64),
        "line_length": cat("ll", 0).astype(np.float64),
        "line_angle": cat("la", 0).astype(np.float64),
        "line_offsets": offsets(ls),
        "boundary": cat("bd", (0, 3)).astype(np.float64),
        "hu": cat("hu", (0, 7)).astype(np.float32),
        "hu_offsets": offsets(hs),
        "shape": cat("sh", (0, len(cfg["shape_radii"]) * cfg["shape_sectors"])).astype(np.float32),
        "shape_offsets": offsets(ss),
        "range_hist": cat("rh", (0, cfg["hist_bins"])).astype(np.float32),
        "range_hist_soft": cat("rs", (0, cfg["hist_bins"])).astype(np.float32),
        "polar": cat("po", (0, 0)).astype(np.float32),
        "d2": cat("d2", (0, cfg["d2_bins"])).astype(np.float32),
        "pairs": cat("pa", (0, cfg["pair_angle_bins"] * cfg["d2_bins"])).astype(np.float32),
        "range_hist_edges": np.linspace(0.0, cfg["hist_max_range"], cfg["hist_bins"] + 1),
        "d2_edges": np.linspace(0.0, cfg["d2_max_range"], cfg["d2_bins"] + 1),
        "polar_ring_edges": np.asarray(cfg["polar_ring_edges"], np.float64),
    }
    log.debug("laser features: %d scans, %d long lines, %d Hu pieces", S, len(ls), len(hs))
    return out


def shape_vectors(features) -> list[np.ndarray]:
    """Per scan, its (k_i, d) float32 shape contexts, split from ``shape`` / ``shape_offsets``."""
    off = np.asarray(features["shape_offsets"], dtype=np.int64)
    sh = np.asarray(features["shape"], dtype=np.float32)
    return [sh[off[i] : off[i + 1]] for i in range(len(off) - 1)]


def hu_vectors(features) -> list[np.ndarray]:
    """Per scan, its (k_i, 7) float32 Hu vectors, split from ``hu`` / ``hu_offsets``."""
    hu = np.asarray(features["hu"], dtype=np.float32).reshape(-1, 7)
    off = np.asarray(features["hu_offsets"], dtype=np.int64)
    return [hu[off[i] : off[i + 1]] for i in range(len(off) - 1)]


def _thresholds(cfg: dict, section: str, key: str) -> list[float]:
    """``cfg[section][key]`` (a list, typed by the config schema) as floats."""
    return [float(v) for v in cfg[section][key]]


def _fmt(v: float) -> str:
    return f"{v:g}"


def laser_bits(features: dict[str, np.ndarray], cfg: dict) -> dict[str, tuple[np.ndarray, list[str]]]:
    """Binary blocks from :func:`extract_laser_features` output (all but ``laser/hu``).

    Args:
        features: the arrays returned by :func:`extract_laser_features`.
        cfg: the ``binarise.laser`` section.

    Returns ``{block: (bool (n_scans, n_bits), bit names)}`` for each block whose
    ``binarise.laser.<block>.enabled`` is true: ``laser/lines`` (Table I), ``laser/boundary``
    (Table II), ``laser/ranges``, ``laser/d2``, ``laser/pairs`` and ``laser/polar`` (off by default).

    Raises ``DataError`` when ``laser/pairs`` is enabled but the features carry no pair
    histogram (extracted with ``pair_angle_bins: 0``, or by an older bmmplace).
    """
    off = np.asarray(features["line_offsets"], np.int64)
    n = len(off) - 1
    out = {}
    if cfg["lines"]["enabled"]:
        out["laser/lines"] = _lines_bits(features, cfg, off, n)
    if cfg["boundary"]["enabled"]:
        out["laser/boundary"] = _boundary_bits(features, cfg, n)
    if cfg["ranges"]["enabled"]:
        out["laser/ranges"] = _ranges_bits(features, cfg, n)
    if cfg["d2"]["enabled"] and "d2" in features:
        out["laser/d2"] = _d2_bits(features, cfg, n)
    if cfg["pairs"]["enabled"]:
        if "pairs" not in features or np.shape(features["pairs"])[-1] == 0:
            raise DataError(
                "binarise.laser.pairs is enabled but the laser features have no pair histogram",
                hint=f"{setting('extract.laser.pair_angle_bins', 6)} and {rerun('extract')}, "
                f"or {setting('binarise.laser.pairs.enabled', 'false')}",
            )
        out["laser/pairs"] = _pairs_bits(features, cfg, n)
    if cfg["polar"]["enabled"]:
        out["laser/polar"] = _polar_bits(features, cfg, n)
    return out


def _lines_bits(features, cfg: dict, off: np.ndarray, n: int):
    # Table I: counts of long lines per distance class
    bounds = _thresholds(cfg, "lines", "distance_bounds")
    if len(bounds) != 2 or not bounds[0] < bounds[1]:
        raise ConfigError(
            f"binarise.laser.lines.distance_bounds must be two increasing distances, not {bounds}",
            hint="e.g. [2.0, 4.0]",
        )
    lo_b, hi_b = bounds
    counts = [int(c) for c in _thresholds(cfg, "lines", "counts")]
    d = np.asarray(features["line_distance"], np.float64)
    scan = np.repeat(np.arange(n), np.diff(off))
    classes = [
        (d >= hi_b, f"{_fmt(hi_b)}+ m"),
        ((d >= lo_b) & (d < hi_b), f"{_fmt(lo_b)}+ & {_fmt(hi_b)}- m"),
        (d < lo_b, f"{_fmt(lo_b)}- m"),
    ]
    bits, names = [], []
    for mask, label in classes:
        per = np.bincount(scan[mask], minlength=n)
        for c in counts:
            bits.append(per >= c)
            names.append(f">={c} lines at {label}")
    return np.stack(bits, axis=1).reshape(n, -1), names


def _boundary_bits(features, cfg: dict, n: int):
    # Table II: area, MaxDim, MaxDim/MinDim
    bd = np.asarray(features["boundary"], np.float64).reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(
            bd[:, 2] > 0, bd[:, 1] / np.where(bd[:, 2] > 0, bd[:, 2], 1), np.where(bd[:, 1] > 0, np.inf, 1.0)
        )
    bits, names = [], []
    for values, key, label in (
        (bd[:, 0], "area", "area >= {} m2"),
        (bd[:, 1], "max_dim", "MaxDim >= {} m"),
        (ratio, "ratio", "MaxDim/MinDim >= {}"),
    ):
        for t in _thresholds(cfg, "boundary", key):
            bits.append(values >= t)
            names.append(label.format(_fmt(t)))
    return np.stack(bits, axis=1).reshape(n, -1), names


def _ranges_bits(features, cfg: dict, n: int):
    # range histogram: thermometer bits per bin, on the soft histogram unless told otherwise
    key = "range_hist_soft" if cfg["ranges"]["soft"] else "range_hist"
    if key not in features:
        raise DataError(
            "the laser features have no soft range histogram (range_hist_soft): "
            "they were extracted by an older version",
            hint=f"{rerun('extract')}, or {setting('binarise.laser.ranges.soft', 'false')}",
        )
    rh = np.asarray(features[key], np.float64).reshape(n, -1)
    shares = _thresholds(cfg, "ranges", "shares")
    scales = [int(v) for v in _thresholds(cfg, "ranges", "scales")]
    if not scales or min(scales) < 1:
        raise ConfigError(
            f"binarise.laser.ranges.scales must be bin counts >= 1, not {scales}", hint="e.g. scales: [1, 4]"
        )
    edges = np.asarray(features.get("range_hist_edges", np.arange(rh.shape[1] + 1)), np.float64)
    return _ladder_bits(rh, edges, shares, scales, "ranges")


def uniform_ladder(levels: int, top: float) -> list[float]:
    """``levels`` equal steps up to ``top``: the thresholds of a uniform thermometer code.

    Why uniform: the Hamming distance between two thermometer codes counts the thresholds lying
    between the two values, i.e. it is their L1 distance in steps of ``top / levels``.  With one
    mixture component per reference view and a channel as likely to flip a bit one way as the
    other (``model.base.estimate_noise``), the log-likelihood of eq. 1 falls linearly with that
    Hamming distance, so the mixture ranks places as an L1 nearest neighbour on the histogram
    would (findings §5: L1 on the D2 histogram is the strong laser peer) and fuses that ranking
    with the other blocks.
    """
    return [top * (i + 1) / levels for i in range(levels)]


def _ladder_bits(hist: np.ndarray, edges: np.ndarray, shares, scales, label: str):
    """Thermometer bits of a histogram of shares: bin b at scale k holds at least k·share."""
    n = hist.shape[0]
    bits, names = [], []
    for k in scales:
        # Coarser scales: k adjacent bins merged, each share threshold k times as large, so a
        # pose change that moves a wall across several fine bins still leaves a bit unchanged.
        nb = hist.shape[1] // k
        h = hist[:, : nb * k].reshape(n, nb, k).sum(axis=2)
        bits.append((h[:, :, None] >= k * np.asarray(shares)[None, None, :]).reshape(n, -1))
        names += [
            f"{label} {_fmt(edges[b * k])}-{_fmt(edges[(b + 1) * k])} m >= {_fmt(100 * k * t)} %"
            for b in range(nb)
            for t in shares
        ]
    return np.concatenate(bits, axis=1), names


def _d2_bits(features, cfg: dict, n: int):
    # D2 shape distribution: a uniform thermometer code per bin (Hamming = L1), heading-invariant
    d2 = np.asarray(features["d2"], np.float64).reshape(n, -1)
    edges = np.asarray(features.get("d2_edges", np.arange(d2.shape[1] + 1)), np.float64)
    dcfg = cfg["d2"]
    return _ladder_bits(d2, edges, uniform_ladder(dcfg["levels"], dcfg["top"]), dcfg["scales"], "d2")


def _pairs_bits(features, cfg: dict, n: int):
    # pair-angle histogram: a uniform thermometer code per (angle, distance) cell, as D2's
    edges = np.asarray(features["d2_edges"], np.float64)
    pairs = np.asarray(features["pairs"], np.float64).reshape(n, -1)
    n_ang = pairs.shape[1] // (len(edges) - 1)
    pcfg = cfg["pairs"]
    shares = uniform_ladder(pcfg["levels"], pcfg["top"])
    bits = (pairs[:, :, None] >= np.asarray(shares)[None, None, :]).reshape(n, -1)
    width = 90.0 / n_ang
    names = [
        f"pairs {_fmt(a * width)}-{_fmt((a + 1) * width)} deg "
        f"{_fmt(edges[b])}-{_fmt(edges[b + 1])} m >= {_fmt(100 * t)} %"
        for a in range(n_ang)
        for b in range(len(edges) - 1)
        for t in shares
    ]
    return bits, names


def _polar_bits(features, cfg: dict, n: int):
    # polar grid: share >= each min_share in the cell or its angular neighbours
    min_share = _thresholds(cfg, "polar", "min_share")
    dil = cfg["polar"]["dilate"]
    if len(min_share) < 1 or dil < 0:
        raise ConfigError(
            "binarise.laser.polar.min_share must be one or more shares and .dilate a number >= 0",
            hint="e.g. min_share: [0.05, 0.1, 0.2, 0.4], dilate: 1",
        )
    po = np.asarray(features["polar"], np.float64).reshape(n, -1)
    redges = np.asarray(features["polar_ring_edges"], np.float64)
    n_ring = len(redges)
    n_sec = po.shape[1] // max(n_ring, 1)
    occ = (po[:, :, None] >= np.asarray(min_share)[None, None, :]).reshape(n, n_sec, n_ring, len(min_share))
    dz = occ.copy()
    for k in range(1, dil + 1):  # no wrap-around: the field of view is not a circle
        dz[:, k:] |= occ[:, :-k]
        dz[:, :-k] |= occ[:, k:]
    ring_names = [f"{_fmt(redges[g])}-{_fmt(redges[g + 1])} m" for g in range(n_ring - 1)] + [f"{_fmt(redges[-1])}+ m"]
    names = [
        f"polar sector {q} at {ring_names[g]} >= {_fmt(100 * t)} %"
        for q in range(n_sec)
        for g in range(n_ring)
        for t in min_share
    ]
    return dz.reshape(n, -1), names
