"""Geometric verification of laser matches: local submaps aligned by ICP (``match.verify``).

The binary laser bits (Tables I–II, D2, pairs, Hu) say which reference places *look* like a
working scan; in a corridor building several do.  The true one is the place where the two
scans' geometry lines up.  For each working view's best candidates by eq. 4 this module

- builds a local *submap* of each side: the scans within ``half`` views of it along its own
  sequence, placed in its frame by the log's poses (only the relative motion over a few metres
  is used, which odometry gives as well), thinned to a grid — so a 180° scanner that passes a
  place the other way still shares walls with it;
- aligns the working submap to the candidate's: a correlative search over headings (a revisit
  can come from any direction) and shifts of a few metres (Olson 2009), then point-to-point ICP
  (Besl & McKay 1992) from its best poses;
- scores the pair by the *overlap*: the share of the working submap's points that end within
  ``inlier_m`` of a reference point, less those in the reference's free space, and
- notes where the alignment stands the working view: the view of the candidate's submap
  nearest it, which takes the verified score (``rescore``'s ``places``).

``rescore`` adds to eq. 4's log-likelihood of each candidate its overlap above the view's
worst candidate's, in units of the view's spread of scores over the places; the other places
keep theirs, so an unverified place never rises above a verified one.

Under ``match.verify.enabled: auto`` a single working scan is verified only where that lifts
the reference's own pseudo-queries (``stages.match``).
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree


def scan_points(ranges, angles, max_range: float) -> np.ndarray:
    """(n, 2) end points of one scan's valid returns in the sensor frame (x ahead)."""
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0) & (r < float(max_range))
    return np.column_stack((r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])))


def relative(points: np.ndarray, pose_from, pose_to) -> np.ndarray:
    """Points given in the frame of ``pose_from`` (x, y, θ) expressed in the frame of ``pose_to``."""
    x, y, t = (float(v) for v in pose_from)
    c, s = np.cos(t), np.sin(t)
    world = points @ np.array([[c, s], [-s, c]]) + (x, y)
    x2, y2, t2 = (float(v) for v in pose_to)
    c2, s2 = np.cos(t2), np.sin(t2)
    return (world - (x2, y2)) @ np.array([[c2, -s2], [s2, c2]])


def thin(points: np.ndarray, grid_m: float) -> np.ndarray:
    """One point per occupied ``grid_m`` cell (the cell's centre), so a wall seen by many scans
    of a submap counts as much as one seen once."""
    if len(points) == 0:
        return points.reshape(0, 2)
    cells = np.unique(np.floor(points / grid_m).astype(np.int64), axis=0)
    return (cells + 0.5) * grid_m


def _rotation(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def icp(src: np.ndarray, tree: cKDTree, dst: np.ndarray, rotation, translation, iterations: int, max_pair_m: float):
    """Point-to-point ICP: the rotation and translation that take ``src`` onto ``dst`` (its
    ``tree``), from the given start, pairing each point with its nearest neighbour within
    ``max_pair_m`` and solving each step in closed form (Arun et al. 1987, via the SVD)."""
    Rm, t = np.array(rotation, dtype=np.float64), np.array(translation, dtype=np.float64)
    for _ in range(iterations):
        p = src @ Rm.T + t
        d, j = tree.query(p, distance_upper_bound=max_pair_m)
        ok = np.isfinite(d)
        if ok.sum() < 3:
            break
        A, B = p[ok], dst[j[ok]]
        ma, mb = A.mean(axis=0), B.mean(axis=0)
        U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
        step = Vt.T @ U.T
        if np.linalg.det(step) < 0:  # a reflection: flip the weakest axis
            Vt[1] *= -1
            step = Vt.T @ U.T
        Rm, t = step @ Rm, step @ t + (mb - step @ ma)
    return Rm, t


SEARCH_POINTS = 400  # at most this many points of the working side score the coarse search
SEARCH_M, SEARCH_CELL_M = 2.8, 0.4  # the search's reach and grid (match.verify.search_m, search_cell_m)
# Submaps built and kept at once, per side: a submap is a few thousand points with their KD-tree
# and a search grid of about 65 KB (acapulco: 28 MB of grids for 430 places), so a day of
# logging with 100,000 places would hold gigabytes.  The candidates of consecutive working
# views are mostly the same places, so the most recently used ones are what is asked again.
CACHE_SUBMAPS = 2048


class _Recent(OrderedDict):
    """A dict that keeps at most ``size`` entries, dropping the least recently used."""

    def __init__(self, size: int):
        super().__init__()
        self.size = int(size)

    def __reduce__(self):
        # A worker starts empty: what one process built is not worth pickling to another.
        return (type(self), (self.size,))

    def fetch(self, key, build):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = build()
        if len(self) > self.size:
            self.popitem(last=False)
        return value


def search_grid(dst: np.ndarray, cell_m: float, reach_m: float) -> tuple:
    """The coarse grid of ``align``'s correlative search over ``dst``: which ``cell_m`` cells lie
    next to a ``dst`` point (the point's cell or one sharing an edge with it), flattened, with a
    border of empty cells wide enough that every shift within ``reach_m`` of a point clipped into
    it stays empty."""
    r = int(np.ceil(float(reach_m) / float(cell_m)))
    pad = 2 * r + 2
    lo = dst.min(axis=0) - pad * cell_m
    ij = np.floor((dst - lo) / cell_m).astype(np.int64)
    shape = ij.max(axis=0) + 1 + pad
    occupied = np.zeros(shape, dtype=bool)
    occupied[ij[:, 0], ij[:, 1]] = True
    near = binary_dilation(occupied)  # the cell and its four edge neighbours
    a = np.arange(-r, r + 1)
    offsets = (a[:, None] * shape[1] + a[None, :]).ravel()
    shifts = np.stack(np.meshgrid(a, a, indexing="ij"), axis=-1).reshape(-1, 2) * float(cell_m)
    return near.ravel(), lo, shape, r, offsets, shifts, float(cell_m)


def align(
    src: np.ndarray,
    tree: cKDTree,
    dst: np.ndarray,
    *,
    headings: int = 36,
    search_m: float = SEARCH_M,
    search_cell_m: float = SEARCH_CELL_M,
    keep: int = 3,
    iterations: int = 12,
    max_pair_m: float = 0.6,
    inlier_m: float = 0.2,
    grid: tuple | None = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """The best share of ``src`` points within ``inlier_m`` of ``dst``, ``src`` so aligned, and the
    pose (x, y, θ) of ``src``'s origin in ``dst``'s frame.

    ICP alone converges only from near the true pose, and a working scan a few metres from its
    candidate's centre never gets there from zero shift.  So first a correlative search (Olson
    2009): every one of ``headings`` evenly spaced headings × every shift on a ``search_cell_m``
    grid within ``search_m`` of the origin, scored at once by the share of ``src`` points that fall
    next to a ``dst`` point on that grid (``search_grid``); the ``keep`` best distinct poses are
    refined by ICP (``iterations`` steps) and scored at ``inlier_m``.  Against ICP from 8 headings
    and zero shift, single view at weight 1.5: orebro 0.500 -> 0.575, belgioioso 0.510 -> 0.633,
    intel 0.417 -> 0.470, at some 1.5× the cost (``scripts/bench_verify.py``)."""
    if len(src) < 3 or len(dst) < 3:
        return 0.0, src, np.zeros(3)
    near, lo, shape, r, offsets, shifts, cell = grid if grid is not None else search_grid(dst, search_cell_m, search_m)
    theta = 2 * np.pi * np.arange(max(1, int(headings))) / max(1, int(headings))
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    # The search only picks ICP's starts: a submap's thousand points say no more than every
    # third of them (a single scan keeps all of its few hundred).
    coarse = src[:: -(-len(src) // SEARCH_POINTS)]
    px = c * coarse[None, :, 0] - s * coarse[None, :, 1]
    py = s * coarse[None, :, 0] + c * coarse[None, :, 1]
    # A point off the grid is clipped into its empty border, where every shift stays empty.
    ix = np.clip(np.floor((px - lo[0]) / cell).astype(np.int64), r, shape[0] - 1 - r)
    iy = np.clip(np.floor((py - lo[1]) / cell).astype(np.int64), r, shape[1] - 1 - r)
    hits = near[(ix * shape[1] + iy)[:, None, :] + offsets[None, :, None]].sum(axis=2)  # headings × shifts
    best = (-1.0, np.eye(2), np.zeros(2))
    tried: list[tuple[int, int]] = []
    for flat in np.argsort(-hits.ravel(), kind="stable"):
        h, k = divmod(int(flat), hits.shape[1])
        # Neighbours of a pose already refined lead ICP to the same optimum.
        if any(
            abs((h - h2 + len(theta) // 2) % len(theta) - len(theta) // 2) <= 1
            and np.abs(shifts[k] - shifts[k2]).max() <= cell
            for h2, k2 in tried
        ):
            continue
        tried.append((h, k))
        Rm, t = icp(src, tree, dst, _rotation(theta[h]), shifts[k], int(iterations), max_pair_m)
        score = _inliers(src, tree, Rm, t, inlier_m)
        if score > best[0]:
            best = (score, Rm, t)
        if len(tried) >= max(1, int(keep)):
            break
    score, Rm, t = best
    return float(score), src @ Rm.T + t, np.array([t[0], t[1], np.arctan2(Rm[1, 0], Rm[0, 0])])


def overlap(src: np.ndarray, tree: cKDTree, dst: np.ndarray, **kw) -> float:
    """``align``'s overlap alone."""
    return align(src, tree, dst, **kw)[0]


def _inliers(src, tree, Rm, t, inlier_m: float) -> float:
    d, _ = tree.query(src @ Rm.T + t, distance_upper_bound=inlier_m)
    return float(np.isfinite(d).mean())


class Submaps:
    """Local submaps of one sequence: view i's scan and those within ``half`` views of it,
    in view i's frame by the sequence's poses, thinned to ``grid_m`` (built on demand; the
    ``cache`` most recently used are kept).

    ``segments`` (n,) ints: views of different segments never share a submap — a map grown by
    ``map extend`` joins nights end to end, each night's poses in its own frame."""

    def __init__(
        self, ranges, angles, max_range, poses, *, half: int, grid_m: float, segments=None, cache: int = CACHE_SUBMAPS
    ):
        R = np.asarray(ranges, dtype=np.float64)
        A = np.asarray(angles, dtype=np.float64)
        M = np.broadcast_to(np.asarray(max_range, dtype=np.float64).reshape(-1), (len(R),))
        self.ranges, self.angles, self.max_range = R, A, M
        self.points = [scan_points(R[i], A[i] if A.ndim == 2 else A, M[i]) for i in range(len(R))]
        self.poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        known = np.isfinite(self.poses).all(axis=1)
        self.half = int(half) if known.all() else 0  # without poses a submap is the scan alone
        self.grid_m = float(grid_m)
        self.segments = None if segments is None else np.asarray(segments).reshape(-1)
        # At most ``cache`` submaps (points and KD-tree) and as many search grids are kept.
        self._cache = _Recent(cache)
        self._grids = _Recent(cache)

    def _neighbours(self, i: int) -> list[int]:
        """View i's submap: the views within ``half`` of it in its own segment."""
        lo, hi = max(0, i - self.half), min(len(self.points), i + self.half + 1)
        if self.segments is None:
            return list(range(lo, hi))
        return [j for j in range(lo, hi) if self.segments[j] == self.segments[i]]

    def __len__(self) -> int:
        return len(self.points)

    def view(self, lo: int, hi: int) -> Submaps:
        """The submaps of views ``lo:hi`` (numbered from 0), each still built from the whole
        sequence's scans."""
        return _Window(self, lo, hi)

    def get(self, i: int) -> tuple[np.ndarray, cKDTree]:
        """View i's submap: its points (thinned) and their KD-tree (None without points)."""
        return self._cache.fetch(int(i), lambda: self._build(int(i)))

    def _build(self, i: int) -> tuple[np.ndarray, cKDTree]:
        parts = [self.points[i]] + [
            relative(self.points[j], self.poses[j], self.poses[i]) for j in self._neighbours(i) if j != i
        ]
        pts = thin(np.vstack(parts), self.grid_m)
        return pts, cKDTree(pts) if len(pts) else None

    def grid(self, i: int, cell_m: float, reach_m: float) -> tuple:
        """``search_grid`` of view i's submap (kept while among the ``cache`` most recent)."""
        key = (int(i), float(cell_m), float(reach_m))
        return self._grids.fetch(key, lambda: search_grid(self.get(i)[0], cell_m, reach_m))

    def nearest(self, i: int, xy) -> int:
        """The view of i's submap whose pose is nearest the point ``xy`` of view i's frame — where
        an aligned working view stands, which may be a neighbour of the candidate rather than it."""
        members = self._neighbours(i)
        if len(members) == 1:
            return int(i)
        there = relative(np.asarray(xy, dtype=np.float64).reshape(1, 2), self.poses[i], (0.0, 0.0, 0.0))[0]
        d = np.hypot(*(self.poses[members, :2] - there).T)
        return int(members[int(np.argmin(d))])

    def free_space(self, points: np.ndarray, i: int, margin_m: float) -> np.ndarray:
        """Which ``points`` (in view i's frame) lie where a scan of i's submap saw through: short
        of that scan's return on the beam towards them by more than ``margin_m`` — a wall the
        working side sees where the reference saw open space."""
        bad = np.zeros(len(points), dtype=bool)
        for j in self._neighbours(i):
            p = points if j == i else relative(points, self.poses[i], self.poses[j])
            a = self.angles[j] if self.angles.ndim == 2 else self.angles
            if len(a) < 2:
                continue
            step = (a[-1] - a[0]) / (len(a) - 1)
            beam = np.round((np.arctan2(p[:, 1], p[:, 0]) - a[0]) / step).astype(np.int64)
            inside = (beam >= 0) & (beam < len(a))
            r = np.full(len(p), np.nan)
            r[inside] = self.ranges[j][beam[inside]]
            seen = inside & np.isfinite(r) & (r > 0) & (r < self.max_range[j])
            bad |= seen & (np.hypot(p[:, 0], p[:, 1]) < r - margin_m)
        return bad


class _Window:
    """Views ``lo:hi`` of a ``Submaps``, numbered from 0 (a worker's piece of the working side)."""

    def __init__(self, base: Submaps, lo: int, hi: int):
        self.base, self.lo, self.hi = base, int(lo), int(hi)

    def __len__(self) -> int:
        return self.hi - self.lo

    def get(self, i: int):
        return self.base.get(self.lo + int(i))


def overlaps(
    reference: Submaps,
    working: Submaps,
    candidates: np.ndarray,
    *,
    violation: float = 0.0,
    margin_m: float = 0.3,
    progress: bool = False,
    **kw,
) -> tuple[np.ndarray, np.ndarray]:
    """(n_q × k) overlap of each working view's submap with each of its candidate places',
    less ``violation`` × the share of its aligned points in the candidate's free space; and
    (n_q × k) the place each alignment puts the working view at (``Submaps.nearest``)."""
    from tqdm import tqdm

    cand = np.asarray(candidates, dtype=np.int64)
    out = np.zeros(cand.shape, dtype=np.float64)
    place = cand.copy()
    cell, reach = kw.get("search_cell_m", SEARCH_CELL_M), kw.get("search_m", SEARCH_M)
    for q in tqdm(range(cand.shape[0]), desc="verify", unit="view", disable=not progress):
        src, _ = working.get(q)
        for k, i in enumerate(cand[q]):
            dst, tree = reference.get(int(i))
            if tree is None:
                continue
            score, aligned, pose = align(src, tree, dst, grid=reference.grid(int(i), cell, reach), **kw)
            if violation > 0:
                score -= violation * reference.free_space(aligned, int(i), margin_m).mean()
            out[q, k] = score
            place[q, k] = reference.nearest(int(i), pose[:2])
    return out, place


def rescore(
    S: np.ndarray, candidates: np.ndarray, ov: np.ndarray, weight: float, places: np.ndarray | None = None
) -> np.ndarray:
    """Eq. 4's log-likelihoods with the verification added: each candidate gains ``weight`` ×
    its overlap above the worst candidate's × the view's standard deviation of scores over the
    places (so the weight means the same on a log whose scores spread over hundreds of nats as
    on one over a few); the other places gain nothing.

    ``places`` (n_q × k, from ``overlaps``): where each alignment put the working view.  A
    candidate whose alignment stands the view at a neighbour of its submap hands its verified
    score to that place (the best such score, where several do) and keeps eq. 4's own; a place
    ruled out (-inf) takes none."""
    S = np.asarray(S, dtype=np.float64)
    if S.size == 0 or candidates.shape[1] == 0:
        return S.copy()
    finite = np.isfinite(S)
    # Places ruled out (-inf, a pseudo-query's own neighbours) take no part in the spread.
    kept = S if finite.all() else np.where(finite, S, np.nan)
    spread = np.nanstd(kept, axis=1, keepdims=True)
    spread[~np.isfinite(spread) | (spread <= 0)] = 1.0
    gain = float(weight) * spread * (ov - ov.min(axis=1, keepdims=True))
    rows = np.broadcast_to(np.arange(len(S))[:, None], candidates.shape)
    verified = S[rows, candidates] + gain
    out = S.copy()
    if places is None:
        out[rows, candidates] = verified
        return out
    places = np.asarray(places, dtype=np.int64)
    places = np.where(np.isfinite(S[rows, places]), places, candidates)
    stays = places == candidates
    out[rows[stays], candidates[stays]] = verified[stays]
    np.maximum.at(out, (rows[~stays], places[~stays]), verified[~stays])
    return out


def top_candidates(S: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` best places of each row of ``S`` (best first)."""
    k = min(int(k), S.shape[1])
    if k <= 0:
        return np.zeros((len(S), 0), dtype=np.int64)
    idx = np.argpartition(-S, k - 1, axis=1)[:, :k]
    order = np.argsort(-np.take_along_axis(S, idx, axis=1), axis=1, kind="stable")
    return np.take_along_axis(idx, order, axis=1)


def _overlap_task(bounds, shared) -> np.ndarray:
    """The overlaps and places of working views ``bounds[0]:bounds[1]``, stacked (a task of
    ``verify_scores``)."""
    reference, working, cand, kw = shared
    lo, hi = bounds
    return np.stack(overlaps(reference, working.view(lo, hi), cand[lo:hi], **kw))


def verify_scores(
    S: np.ndarray,
    reference: Submaps,
    working: Submaps,
    *,
    candidates: int,
    weight: float,
    relocate: bool = True,
    progress: bool = False,
    engine=None,
    **kw,
):
    """``rescore`` of eq. 4's scores ``S`` (working views × places, in the submaps' order) by the
    overlap of each view's ``candidates`` best places; returns the new scores and
    ``{"verify_candidates", "verify_overlap", "verify_place"}`` (n_q × k each) for ``matches.h5``.
    ``relocate``: a verified score goes to the place the alignment stands the view at.
    ``engine`` (``bmmplace.parallel.Engine``): pieces of the working views on its workers."""
    cand = top_candidates(S, candidates)
    from bmmplace.parallel import split_even

    # Pieces for the workers only where a log is long enough to repay starting them.
    parts = split_even(len(cand), 4 * engine.workers) if engine is not None and len(cand) >= 64 else []
    if parts and not engine.runs_here(len(parts)):
        shared = (reference, working, cand, kw)
        pieces = list(engine.imap(_overlap_task, parts, shared=shared, desc="verify", progress=progress))
        ov, place = (np.concatenate([p[j] for p in pieces]) for j in (0, 1))
        place = place.astype(np.int64)
    else:
        ov, place = overlaps(reference, working, cand, progress=progress, **kw)
    out = rescore(S, cand, ov, weight, place if relocate else None)
    return out, {"verify_candidates": cand, "verify_overlap": ov, "verify_place": place}
