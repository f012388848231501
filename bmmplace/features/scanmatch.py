"""Geometric verification of laser matches: local submaps aligned by ICP (``match.verify``).

The binary laser bits (Tables I–II, D2, pairs, Hu) say which reference places *look* like a
working scan; in a corridor building several do.  The true one is the place where the two
scans' geometry lines up.  For each working view's best candidates by eq. 4 this module

- builds a local *submap* of each side: the scans within ``half`` views of it along its own
  sequence, placed in its frame by the log's poses (only the relative motion over a few metres
  is used, which odometry gives as well), thinned to a grid — so a 180° scanner that passes a
  place the other way still shares walls with it;
- aligns the working submap to the candidate's by point-to-point ICP (Besl & McKay 1992) from
  several initial headings (a revisit can come from any direction), and
- scores the pair by the *overlap*: the share of the working submap's points that end within
  ``inlier_m`` of a reference point.

``rescore`` adds to eq. 4's log-likelihood of each candidate its overlap above the view's
worst candidate's, in units of the view's spread of scores over the places; the other places
keep theirs, so an unverified place never rises above a verified one.

Whether a single working scan is verified at all is the match stage's test on the reference's
own pseudo-queries (``stages.match``): it helps on some buildings and not in others.
"""

from __future__ import annotations

import numpy as np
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


def align(
    src: np.ndarray,
    tree: cKDTree,
    dst: np.ndarray,
    *,
    headings: int = 8,
    coarse_iterations: int = 3,
    iterations: int = 15,
    keep: int = 2,
    max_pair_m: float = 1.0,
    inlier_m: float = 0.2,
) -> tuple[float, np.ndarray]:
    """The best share of ``src`` points within ``inlier_m`` of ``dst`` after ICP, and ``src``
    so aligned.

    ICP converges only from a heading near the true one, so it starts from ``headings`` evenly
    spaced ones; each runs ``coarse_iterations`` steps and the ``keep`` best continue to
    ``iterations`` (the same optimum as running all to the end, at a fraction of the cost)."""
    if len(src) < 3 or len(dst) < 3:
        return 0.0, src
    n = max(1, int(headings))
    starts = []
    for h in range(n):
        Rm, t = icp(src, tree, dst, _rotation(2 * np.pi * h / n), (0.0, 0.0), coarse_iterations, max_pair_m)
        starts.append((_inliers(src, tree, Rm, t, inlier_m), Rm, t))
    starts.sort(key=lambda x: -x[0])
    best = (starts[0][0], starts[0][1], starts[0][2])
    for _, Rm, t in starts[: max(1, int(keep))]:
        Rm, t = icp(src, tree, dst, Rm, t, max(0, iterations - coarse_iterations), max_pair_m)
        score = _inliers(src, tree, Rm, t, inlier_m)
        if score > best[0]:
            best = (score, Rm, t)
    return float(best[0]), src @ best[1].T + best[2]


def overlap(src: np.ndarray, tree: cKDTree, dst: np.ndarray, **kw) -> float:
    """``align``'s overlap alone."""
    return align(src, tree, dst, **kw)[0]


def _inliers(src, tree, Rm, t, inlier_m: float) -> float:
    d, _ = tree.query(src @ Rm.T + t, distance_upper_bound=inlier_m)
    return float(np.isfinite(d).mean())


class Submaps:
    """Local submaps of one sequence: view i's scan and those within ``half`` views of it,
    in view i's frame by the sequence's poses, thinned to ``grid_m`` (built once, on demand).

    ``segments`` (n,) ints: views of different segments never share a submap — a map grown by
    ``map extend`` joins nights end to end, each night's poses in its own frame."""

    def __init__(self, ranges, angles, max_range, poses, *, half: int, grid_m: float, segments=None):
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
        self._cache: dict[int, tuple[np.ndarray, cKDTree]] = {}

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
        if i not in self._cache:
            parts = [self.points[i]] + [
                relative(self.points[j], self.poses[j], self.poses[i]) for j in self._neighbours(i) if j != i
            ]
            pts = thin(np.vstack(parts), self.grid_m)
            self._cache[i] = (pts, cKDTree(pts) if len(pts) else None)
        return self._cache[i]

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
) -> np.ndarray:
    """(n_q × k) overlap of each working view's submap with each of its candidate places',
    less ``violation`` × the share of its aligned points in the candidate's free space."""
    from tqdm import tqdm

    cand = np.asarray(candidates, dtype=np.int64)
    out = np.zeros(cand.shape, dtype=np.float64)
    for q in tqdm(range(cand.shape[0]), desc="verify", unit="view", disable=not progress):
        src, _ = working.get(q)
        for k, i in enumerate(cand[q]):
            dst, tree = reference.get(int(i))
            if tree is None:
                continue
            score, aligned = align(src, tree, dst, **kw)
            if violation > 0:
                score -= violation * reference.free_space(aligned, int(i), margin_m).mean()
            out[q, k] = score
    return out


def rescore(S: np.ndarray, candidates: np.ndarray, ov: np.ndarray, weight: float) -> np.ndarray:
    """Eq. 4's log-likelihoods with the verification added: each candidate gains ``weight`` ×
    its overlap above the worst candidate's × the view's standard deviation of scores over the
    places (so the weight means the same on a log whose scores spread over hundreds of nats as
    on one over a few); the other places gain nothing."""
    S = np.asarray(S, dtype=np.float64)
    if S.size == 0 or candidates.shape[1] == 0:
        return S.copy()
    finite = np.isfinite(S)
    # Places ruled out (-inf, a pseudo-query's own neighbours) take no part in the spread.
    kept = S if finite.all() else np.where(finite, S, np.nan)
    spread = np.nanstd(kept, axis=1, keepdims=True)
    spread[~np.isfinite(spread) | (spread <= 0)] = 1.0
    gain = float(weight) * spread * (ov - ov.min(axis=1, keepdims=True))
    out = S.copy()
    rows = np.arange(len(S))[:, None]
    out[rows, candidates] = S[rows, candidates] + gain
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
    """The overlaps of working views ``bounds[0]:bounds[1]`` (a task of ``verify_scores``)."""
    reference, working, cand, kw = shared
    lo, hi = bounds
    return overlaps(reference, working.view(lo, hi), cand[lo:hi], **kw)


def verify_scores(
    S: np.ndarray,
    reference: Submaps,
    working: Submaps,
    *,
    candidates: int,
    weight: float,
    progress: bool = False,
    engine=None,
    **kw,
):
    """``rescore`` of eq. 4's scores ``S`` (working views × places, in the submaps' order) by the
    overlap of each view's ``candidates`` best places; returns the new scores and
    ``{"verify_candidates", "verify_overlap"}`` (n_q × k each) for ``matches.h5``.
    ``engine`` (``bmmplace.parallel.Engine``): pieces of the working views on its workers."""
    cand = top_candidates(S, candidates)
    from bmmplace.parallel import split_even

    # Pieces for the workers only where a log is long enough to repay starting them.
    parts = split_even(len(cand), 4 * engine.workers) if engine is not None and len(cand) >= 64 else []
    if parts and not engine.runs_here(len(parts)):
        shared = (reference, working, cand, kw)
        ov = np.vstack(list(engine.imap(_overlap_task, parts, shared=shared, desc="verify", progress=progress)))
    else:
        ov = overlaps(reference, working, cand, progress=progress, **kw)
    return rescore(S, cand, ov, weight), {"verify_candidates": cand, "verify_overlap": ov}
