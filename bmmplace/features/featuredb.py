"""The incremental feature database of Algorithm 1, and the presence bits it gives each view.

This module owns the conversion of descriptor vectors (SIFT, Section II; the 7-d Hu-moment
vectors of the laser, Section III-C) into binary features: entries of a database built over the
reference sequence, and for every view one bit per entry (a row block of the FIM, Fig. 1).

Algorithm 1, as implemented here (the definition the fast build reproduces):

* Frames are processed in order.  Each descriptor of frame t is queried against the database
  *as it stood after frame t-1*: its nearest entry at distance d1 and second-nearest at d2
  (L2; d2 = inf when there is no second entry).  It **matches** when
  ``d1 < match_distance`` and ``d1 < ratio * d2`` (Lowe's ratio test); it then becomes an
  alias of its nearest entry.  Otherwise it becomes a new entry.
* Descriptors of the same frame never match each other: the paper queries the tree for all F
  points of a frame at once and only then rebuilds it, so two near-identical keypoints of one
  image (repeated texture) become two entries.
* An entry is the descriptor that created it (the first one), never a running mean: the paper
  keeps "points still in tree" and adds later points as their aliases.  It also keeps entries
  fixed, which is what lets them be indexed once instead of after every frame.
* ``alias_counts_[e]`` counts the descriptors that matched entry e, not counting its creator.
* The paper adds "a tiny amount (< 0.5 %) of random noise" to the points inserted, only so its
  KD-tree could be built over duplicate points; the final tree is built without noise.  Exact
  search here has no trouble with duplicates, so ``noise`` defaults to 0 (departure: no noise).
  With ``noise > 0`` the entries are perturbed (seeded) while the build queries them, as in the
  paper, and stored without noise.

Speed.  Rebuilding a tree after every frame costs O(N) per frame, and a KD-tree gives no
pruning for 128-d SIFT (its exact queries visit almost every leaf), so the literal algorithm is
quadratic with a large constant.  Here frames are grouped into blocks of about ``block_size``
descriptors.  A block's descriptors are first searched together among the entries created
before the block; then the block's frames are resolved in order, each also seeing (by one
small dense product) the entries created by earlier frames of the same block.  Every
decision uses the two candidates' distances recomputed in float64 from the stored
descriptors.  How the entries before the block are searched is ``index``:

* ``exact``: by dense float32 matrix products over all of them (BLAS, scores on centred data,
  in chunks of 8 MiB), so the database is the literal algorithm's up to ties: O(N · E · d)
  multiply-adds, quadratic but fast up to a few hundred thousand descriptors.  For vectors of
  at most 16 dimensions (the 7-d Hu moments) the same exact search runs on the index levels
  below with scipy cKDTrees, which are exact and prune well in low dimension.
* ``flann``: a logarithmic family of static indexes (Bentley-Saxe): the newest entries sit in
  a buffer of at most ``index_buffer`` searched by brute force; a full buffer becomes a level,
  an OpenCV FLANN forest of ``flann_trees`` randomized KD-trees built once, and levels of
  similar size merge into one rebuilt level, so there are O(log E) levels and each entry is
  indexed O(log E) times.  A query asks every level for its two nearest (``flann_checks``
  leaves each) and the buffer exactly, and keeps the best two by exact distance: O(N log E)
  queries instead of O(N · E).  Departure: the search is approximate, so a descriptor can
  miss its true nearest or second-nearest entry; the benchmark measures the database against
  the literal algorithm's (entries within 1 %, the share of descriptors whose entry differs).
  FLANN's forest is seeded from ``seed`` (OpenCV's RNG), so the result is reproducible.
* ``auto`` (default): ``flann`` from ``auto_threshold`` descriptors of more than 16
  dimensions, ``exact`` otherwise; below the threshold exact is about as fast (measured in
  ``scripts/bench_vision.py``) and gives the literal database, and Hu vectors always stay
  exact.

Memory: descriptors are kept once, in their own float dtype (float32 for SIFT, no float64
copy); entries are written into a reserved store that grows with the entries (each in its own
dtype and as its centred float32 point).  Descriptors still in the file (an h5py dataset, as
binarise passes them) are read whole once for their mean and then a block at a time, so the
build holds its entries, not every descriptor; the working descriptors are read and matched a
piece at a time (``MATCH_PIECE_ROWS``) beside the final entries and their centred copy.

Binarisation (``binarise_descriptors``): a reference view's bit for an entry is 1 when one of
its descriptors created or matched that entry during the build; a working view's bit is 1 when
one of its descriptors matches that entry of the final database under the same rule.  Working
views never add entries.  Entries seen in fewer than ``min_views`` reference views, or in more
than ``max_view_fraction`` of them (stop words, as in text retrieval), can be pruned.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from tqdm import tqdm

from bmmplace.config import Config, choices
from bmmplace.errors import ConfigError, DataError
from bmmplace.parallel import trim_heap

log = logging.getLogger(__name__)

_VISION = Config().binarise.vision  # the database's defaults are the config schema's

# Elements of one dense score matrix (block rows x entry columns): 2^21 float32 = 8 MiB.
_CHUNK_ELEMENTS = 1 << 21


def _top2(q: np.ndarray, points: np.ndarray, half_sq: np.ndarray):
    """Indices of the nearest and second-nearest rows of ``points`` for each row of ``q``.

    Minimises ``|p|^2 / 2 - q.p``, which orders points as |q - p|^2 does.  Returns
    (i1, s1, i2, s2) with s the minimised score; i2 = -1 and s2 = inf with a single point.
    """
    n, m = q.shape[0], points.shape[0]
    i1 = np.zeros(n, np.int64)
    s1 = np.full(n, np.inf)
    i2 = np.full(n, -1, np.int64)
    s2 = np.full(n, np.inf)
    if m == 0 or n == 0:
        return i1 - 1, s1, i2, s2
    step = max(1, _CHUNK_ELEMENTS // max(n, 1))
    rows = np.arange(n)
    for c0 in range(0, m, step):
        c1 = min(m, c0 + step)
        g = q @ points[c0:c1].T
        np.subtract(half_sq[c0:c1], g, out=g)
        a = g.argmin(axis=1)
        sa = g[rows, a].astype(np.float64)
        if c1 - c0 > 1:
            g[rows, a] = np.inf
            b = g.argmin(axis=1)
            sb = g[rows, b].astype(np.float64)
        else:
            b = np.full(n, -1, np.int64)
            sb = np.full(n, np.inf)
        a = a + c0
        b = np.where(b >= 0, b + c0, -1)
        # Merge this chunk's two best with the running two best.
        cand_i = np.stack([i1, i2, a, b], axis=1)
        cand_s = np.stack([s1, s2, sa, sb], axis=1)
        cand_s[cand_i < 0] = np.inf
        order = np.argsort(cand_s, axis=1, kind="stable")[:, :2]
        i1, i2 = cand_i[rows, order[:, 0]], cand_i[rows, order[:, 1]]
        s1, s2 = cand_s[rows, order[:, 0]], cand_s[rows, order[:, 1]]
    i1 = np.where(np.isfinite(s1), i1, -1)
    i2 = np.where(np.isfinite(s2), i2, -1)
    return i1, s1, i2, s2


def _exact_sq(q: np.ndarray, points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Squared L2 distance (float64) from each row of ``q`` to ``points[idx]``; inf where idx < 0."""
    out = np.full(len(idx), np.inf)
    ok = idx >= 0
    if ok.any():
        diff = q[ok].astype(np.float64) - points[idx[ok]].astype(np.float64)
        out[ok] = np.einsum("ij,ij->i", diff, diff)
    return out


# Descriptor dimension up to which ``exact`` indexes frozen entries in exact KD-trees (scipy
# cKDTree; prunes well in 7-d Hu space) instead of scanning them all.  SIFT (128-d) is far
# above it: there a KD-tree visits almost every leaf.
_KDTREE_MAX_DIM = 16
INDEXES = choices("binarise.vision.index")


def _is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


class _Level:
    """One static index over the contiguous entry positions [lo, hi) (Bentley-Saxe level).

    ``kind`` "kdtree" is an exact scipy cKDTree over the float64 points; "flann" is OpenCV's
    randomized KD-forest (FLANN) over the float32 points, an approximate search.  ``query``
    returns the two nearest entry positions of each query row (-1 where there is none).
    """

    def __init__(self, kind: str, lo: int, hi: int, pts32: np.ndarray, pts64, *, trees: int, checks: int, seed: int):
        self.kind, self.lo, self.hi, self.checks = kind, lo, hi, checks
        if kind == "kdtree":
            from scipy.spatial import cKDTree

            self.index = cKDTree(pts64)
        else:
            import cv2

            # FLANN draws its split dimensions from OpenCV's RNG: seed it for each build so
            # the same seed and data give the same forest (and the same database).
            cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
            self.pts = np.ascontiguousarray(pts32, np.float32)  # the index refers to it
            self.index = cv2.flann_Index(self.pts, {"algorithm": 1, "trees": int(trees)})

    @property
    def size(self) -> int:
        return self.hi - self.lo

    def query(self, q32: np.ndarray, q64) -> np.ndarray:
        k = min(2, self.size)
        if self.kind == "kdtree":
            _, idx = self.index.query(q64, k=k)
            idx = np.asarray(idx, np.int64).reshape(len(q64), k)
            idx[idx >= self.size] = -1
        else:
            idx, _ = self.index.knnSearch(np.ascontiguousarray(q32, np.float32), k, params={"checks": int(self.checks)})
            idx = np.asarray(idx, np.int64).reshape(len(q32), k)
            idx[(idx < 0) | (idx >= self.size)] = -1
        out = np.where(idx >= 0, idx + self.lo, -1)
        if k < 2:
            out = np.concatenate([out, np.full((len(out), 1), -1, np.int64)], axis=1)
        return out


class FeatureDatabase:
    """Algorithm 1's database of descriptor entries (see the module docstring for the rule).

    ``match_distance``: a descriptor matches its nearest entry only within this L2 distance.
    ``ratio``: Lowe's ratio test, nearest / second-nearest distance must be below this
    (1.0 turns it off).  Options: ``block_size`` (descriptors resolved per block; speed only),
    ``noise`` (relative size of Algorithm 1's perturbation of indexed entries; 0 = none),
    ``index`` (``exact``, ``flann`` or ``auto``: how entries made before a block are searched,
    see the module docstring), ``auto_threshold`` (``auto`` is ``flann`` from this many
    descriptors of dimension above 16, else ``exact``), ``flann_trees`` and ``flann_checks``
    (FLANN randomized KD-trees per index, and leaves visited per query and index),
    ``index_buffer`` (entries kept in the brute-force buffer before they become an index level).

    Fitted attributes: ``entries_`` (E, d), ``alias_counts_`` (E,), ``center_`` (d,),
    ``index_used_`` (``exact`` or ``flann``, what ``auto`` resolved to).
    """

    def __init__(
        self,
        match_distance: float = _VISION.match_distance,
        ratio: float = _VISION.ratio,
        *,
        ratio_distinct: bool = _VISION.ratio_distinct,
        seed: int = 0,
        block_size: int = _VISION.block_size,
        noise: float = _VISION.noise,
        index: str = _VISION.index,
        auto_threshold: int = _VISION.auto_threshold,
        flann_trees: int = _VISION.flann_trees,
        flann_checks: int = _VISION.flann_checks,
        index_buffer: int = _VISION.index_buffer,
    ):
        if (
            isinstance(match_distance, bool)
            or not isinstance(match_distance, (int, float))
            or not np.isfinite(match_distance)
            or match_distance <= 0
        ):
            raise ConfigError(
                f"match_distance must be a positive number, not {match_distance!r}",
                hint="e.g. match_distance: 250.0 for SIFT",
            )
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio <= 1:
            raise ConfigError(
                f"ratio must be in (0, 1], not {ratio!r}",
                hint=f"e.g. ratio: {_VISION.ratio} (1.0 disables Lowe's ratio test)",
            )
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not 0 <= noise < 0.05:
            raise ConfigError(
                f"noise must be in [0, 0.05), not {noise!r}", hint="Algorithm 1 uses less than 0.005; 0 turns it off"
            )
        if index not in INDEXES:
            raise ConfigError(f"index must be one of {', '.join(INDEXES)}, not {index!r}", hint="e.g. index: auto")
        for name, value, least, example in (
            ("block_size", block_size, 1, 4096),
            ("auto_threshold", auto_threshold, 0, 200000),
            ("flann_trees", flann_trees, 1, 4),
            ("flann_checks", flann_checks, 1, 64),
            ("index_buffer", index_buffer, 2, 16384),
        ):
            if not _is_int(value) or value < least:
                raise ConfigError(
                    f"{name} must be an integer >= {least}, not {value!r}", hint=f"e.g. {name}: {example}"
                )
        self.match_distance = float(match_distance)
        self.ratio = float(ratio)
        self.ratio_distinct = bool(ratio_distinct)
        self.seed = int(seed)
        self.block_size = int(block_size)
        self.noise = float(noise)
        self.index = index
        self.auto_threshold = int(auto_threshold)
        self.flann_trees = int(flann_trees)
        self.flann_checks = int(flann_checks)
        self.index_buffer = int(index_buffer)
        self.entries_: np.ndarray | None = None
        self.alias_counts_: np.ndarray | None = None
        self.center_: np.ndarray | None = None
        self.index_used_: str | None = None

    # -- the decision rule ---------------------------------------------------------------
    def _decide(self, d1sq: np.ndarray, d2sq: np.ndarray) -> np.ndarray:
        """Which queries match their nearest entry: d1 < match_distance and d1 < ratio * d2."""
        return (d1sq < self.match_distance**2) & (d1sq < (self.ratio**2) * d2sq)

    def resolve_index(self, n: int, d: int) -> str:
        """``exact`` or ``flann`` for ``n`` descriptors of dimension ``d`` (what ``auto`` means).

        ``auto`` stays exact below ``auto_threshold`` descriptors, where the blocked exact
        build is as fast as the FLANN levels (measured in scripts/bench_vision.py), and for
        low-dimensional vectors (Hu moments), which exact KD-trees search fast.
        """
        if self.index != "auto":
            return self.index
        return "flann" if n >= self.auto_threshold and d > _KDTREE_MAX_DIM else "exact"

    def _level_kind(self, index: str, d: int) -> str | None:
        if index == "flann":
            return "flann"
        return "kdtree" if d <= _KDTREE_MAX_DIM else None

    @staticmethod
    def _stack(batches) -> tuple[np.ndarray, np.ndarray, np.dtype]:
        """All descriptors in one array of the batches' floating dtype (no float64 copy of SIFT).

        Batches stored as one array (``schema.Ragged``: ``data`` and ``offsets``) are that array
        (an h5py dataset when still in the file): no stacked copy of a long sequence's
        descriptors.
        """
        stored = _stored_rows(batches)
        if stored is not None:
            # Rows still in the file (an h5py dataset) stay there: the build reads them a block
            # at a time (``build``).
            x, offsets = stored
            return x, offsets, x.dtype
        arrays = [np.asarray(b) for b in batches]
        dims = {a.shape[1] for a in arrays if a.ndim == 2 and a.shape[0] > 0}
        for i, a in enumerate(arrays):
            if a.ndim != 2 and a.size > 0:
                raise DataError(f"frame {i}: descriptors must be a 2-d array, not shape {a.shape}")
        if len(dims) > 1:
            raise DataError(
                f"frames have descriptors of different dimensions {sorted(dims)}",
                hint="extract every frame of a stream with the same settings",
            )
        d = dims.pop() if dims else max((a.shape[1] for a in arrays if a.ndim == 2), default=0)
        dtype = (
            np.result_type(*[a.dtype for a in arrays if a.size], np.float32)
            if any(a.size for a in arrays)
            else np.dtype(np.float32)
        )
        if not np.issubdtype(dtype, np.floating):
            dtype = np.dtype(np.float32)
        sizes = np.array([a.shape[0] if a.size else 0 for a in arrays], np.int64)
        parts = [a.reshape(-1, d) for a in arrays if a.size]
        x = np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros((0, d), dtype)
        return x, np.concatenate([[0], np.cumsum(sizes)]), dtype

    def _center_and_scale(self, x) -> tuple[np.ndarray, float]:
        """(mean descriptor in float64, the noise's standard deviation or 0) of all rows ``x``,
        which must be finite.

        Rows still in the file are read whole for this and let go: the build then reads them a
        block at a time, so they are not held beside the growing entry store.
        """
        n, d = x.shape
        if not isinstance(x, np.ndarray):
            x = np.asarray(x[()])
        if not np.all(np.isfinite(x)):
            raise DataError("descriptors contain NaN or infinite values", hint="check the feature extraction")
        center = x.mean(axis=0, dtype=np.float64) if n else np.zeros(d)
        scale = 0.0
        if self.noise > 0 and n:
            sq = sum(
                float(np.einsum("ij,ij->", x[i : i + 65536], x[i : i + 65536], dtype=np.float64))
                for i in range(0, n, 65536)
            )
            scale = self.noise * float(np.sqrt(sq / n / max(d, 1)))
        return center, scale

    # -- Algorithm 1 -----------------------------------------------------------------------
    def build(self, batches: list[np.ndarray], *, progress: bool = False) -> list[np.ndarray]:
        """Run Algorithm 1 over ``batches`` (one (k, d) array per reference frame, in order).

        Returns, per frame, the entry id of each of its descriptors (the entry it created or
        aliased).  Sets ``entries_``, ``alias_counts_``, ``center_`` and ``index_used_``.
        """
        x, offsets, dtype = self._stack(batches)
        n, d = x.shape
        center, scale = self._center_and_scale(x)
        index = self.resolve_index(n, d)
        kind = self._level_kind(index, d)
        self.index_used_ = index
        self.center_ = center
        c32 = center.astype(np.float32)
        rng = np.random.default_rng(self.seed)

        # Entry store, in id order.  np.empty only reserves address space: pages are touched
        # as entries are written, so memory grows with the entries, not with n.  The entries
        # are kept in their own dtype (``ent_x``, what ``entries_`` becomes) besides their
        # centred float32 points, so the descriptors themselves are needed only a block at a
        # time: rows still in the file are read as their block comes.
        ent_x = np.empty((n, d), dtype)  # the descriptor that created each entry
        ent32 = np.empty((n, d), np.float32)  # centred indexed point of each entry
        half = np.empty(n, np.float32)  # |p|^2 / 2 of each, for the score
        ent_noise = np.empty((n, d), np.float64) if scale > 0 else None
        levels: list[_Level] = []

        def exact_sq(q: np.ndarray, cand: np.ndarray) -> np.ndarray:
            """Float64 squared distance of descriptors ``q`` (k, d) to entries ``cand`` (k, c)."""
            out = np.full(cand.shape, np.inf)
            ok = cand >= 0
            if ok.any():
                qq = np.broadcast_to(np.arange(len(q))[:, None], cand.shape)[ok]
                e = cand[ok]
                diff = q[qq].astype(np.float64) - ent_x[e].astype(np.float64)
                if ent_noise is not None:
                    diff -= ent_noise[e]
                out[ok] = np.einsum("ij,ij->i", diff, diff)
            return out

        def points64(lo: int, hi: int) -> np.ndarray:
            p = ent_x[lo:hi].astype(np.float64) - center
            return p + ent_noise[lo:hi] if ent_noise is not None else p

        entry_of = np.full(n, -1, np.int64)
        n_ent = 0  # entries so far
        buf_lo = 0  # entries [buf_lo, frozen) are scanned by brute force
        n_frames = len(offsets) - 1
        bar = tqdm(total=n_frames, desc="feature db", unit="frame", disable=not progress)
        f0 = 0
        while f0 < n_frames:
            f1 = f0 + 1
            while f1 < n_frames and offsets[f1 + 1] - offsets[f0] <= self.block_size:
                f1 += 1
            r0, r1 = int(offsets[f0]), int(offsets[f1])
            frozen = n_ent
            xb = np.asarray(x[r0:r1])  # the block's descriptors (read now when still in the file)
            qb = xb.astype(np.float32) - c32  # centring keeps float32 scores accurate
            if scale > 0:
                nb = rng.normal(0.0, scale, size=qb.shape)
                pb = (qb + nb).astype(np.float32)
            else:
                nb, pb = None, qb
            # Candidates among the entries made before this block: the two best of the
            # brute-force buffer and of every index level (exact or approximate), then the
            # best two of those by exact float64 distance.
            cand = []
            if frozen > buf_lo:
                i1, _, i2, _ = _top2(qb, ent32[buf_lo:frozen], half[buf_lo:frozen])
                cand.append(np.stack([np.where(i1 >= 0, i1 + buf_lo, -1), np.where(i2 >= 0, i2 + buf_lo, -1)], axis=1))
            if levels:
                q64 = xb.astype(np.float64) - center if kind == "kdtree" else None
                cand.extend(lv.query(qb, q64) for lv in levels)
            if cand:
                fc = np.concatenate(cand, axis=1)
                fd = exact_sq(xb, fc)
                o = np.argsort(fd, axis=1, kind="stable")[:, :2]
                rr = np.arange(r1 - r0)[:, None]
                fc, fd = fc[rr, o], fd[rr, o]
                if fc.shape[1] < 2:
                    fc = np.concatenate([fc, np.full((len(fc), 1), -1, np.int64)], axis=1)
                    fd = np.concatenate([fd, np.full((len(fd), 1), np.inf)], axis=1)
            else:
                fc = np.full((r1 - r0, 2), -1, np.int64)
                fd = np.full((r1 - r0, 2), np.inf)
            for f in range(f0, f1):
                a, b = int(offsets[f]) - r0, int(offsets[f + 1]) - r0
                if a == b:
                    continue
                k = b - a
                qrows = np.arange(r0 + a, r0 + b)
                c_rows, c_d = fc[a:b], fd[a:b]
                m = n_ent - frozen  # entries made by earlier frames of this block
                if m:
                    s = half[frozen:n_ent] - qb[a:b] @ ent32[frozen:n_ent].T
                    li1, li2 = _top2_dense(s)
                    l_c = np.stack([li1 + frozen, np.where(li2 >= 0, li2 + frozen, -1)], axis=1)
                    c_rows = np.concatenate([c_rows, l_c], axis=1)
                    c_d = np.concatenate([c_d, exact_sq(xb[a:b], l_c)], axis=1)
                order = np.argsort(c_d, axis=1, kind="stable")[:, :2]
                rr = np.arange(k)
                d1, d2 = c_d[rr, order[:, 0]], c_d[rr, order[:, 1]]
                best = c_rows[rr, order[:, 0]]
                hit = self._decide(d1, d2) & (best >= 0)
                entry_of[qrows[hit]] = best[hit]
                fresh = qrows[~hit]
                nf = len(fresh)
                entry_of[fresh] = n_ent + np.arange(nf)
                p = pb[fresh - r0]
                ent32[n_ent : n_ent + nf] = p
                half[n_ent : n_ent + nf] = 0.5 * np.einsum("ij,ij->i", p, p)
                ent_x[n_ent : n_ent + nf] = xb[fresh - r0]
                if ent_noise is not None:
                    ent_noise[n_ent : n_ent + nf] = nb[fresh - r0]
                n_ent += nf
            bar.update(f1 - f0)
            # Bentley-Saxe: a full buffer becomes a static index level; levels of similar
            # size merge (one rebuild over both), so there are O(log E) levels and each entry
            # is re-indexed O(log E) times.
            if kind is not None and n_ent - buf_lo >= self.index_buffer:
                levels.append(self._level(kind, buf_lo, n_ent, ent32, points64))
                buf_lo = n_ent
                while len(levels) >= 2 and levels[-2].size <= 1.5 * levels[-1].size:
                    top = levels.pop()
                    low = levels.pop()
                    levels.append(self._level(kind, low.lo, top.hi, ent32, points64))
            f0 = f1
        bar.close()
        # The index and the centred points go before the entries are copied out of their
        # store: at most two copies of the entries are held at once.
        levels = ent32 = half = ent_noise = None
        self.entries_ = ent_x[:n_ent].copy()
        ent_x = None
        counts = np.bincount(entry_of, minlength=n_ent) if n else np.zeros(0, np.int64)
        self.alias_counts_ = (counts - 1).astype(np.int64)
        log.info("feature database (%s index): %d descriptors in %d frames -> %d entries", index, n, n_frames, n_ent)
        return [entry_of[offsets[i] : offsets[i + 1]] for i in range(n_frames)]

    def _level(self, kind, lo, hi, ent32, points64) -> _Level:
        return _Level(
            kind,
            lo,
            hi,
            ent32[lo:hi],
            points64(lo, hi) if kind == "kdtree" else None,
            trees=self.flann_trees,
            checks=self.flann_checks,
            seed=self.seed * 1_000_003 + lo,
        )

    def match(self, descriptors: np.ndarray) -> np.ndarray:
        """Entry id matched by each descriptor under the same rule, -1 where none matches.

        Searches the entries the way the build did (``index_used_``): brute force or an exact
        KD-tree for ``exact``; for ``flann``, one FLANN index over all entries when there are
        more than ``index_buffer`` (else brute force, as the build's buffer).  The two
        candidates' distances are recomputed exactly before the decision.
        """
        if self.entries_ is None:
            raise DataError(
                "the feature database has not been built", hint="call build() or load it with from_arrays()"
            )
        q = np.asarray(descriptors)
        if q.size == 0:
            return np.zeros(0 if q.ndim < 2 else q.shape[0], np.int64)
        if q.ndim != 2 or q.shape[1] != self.entries_.shape[1]:
            raise DataError(
                f"descriptors of shape {q.shape} do not fit a database of {self.entries_.shape[1]}-d entries",
                hint="use the same extraction settings",
            )
        ne, d = self.entries_.shape
        out = np.full(len(q), -1, np.int64)
        if ne == 0:
            return out
        index = self.index_used_ or self.resolve_index(ne, d)
        kind = self._level_kind(index, d)
        if kind == "flann" and ne <= self.index_buffer:
            kind = None  # as in the build, a buffer this small is scanned exactly
        c32 = self.center_.astype(np.float32)
        # One float32 copy of the entries, centred (float32 entries are not copied first).
        e32 = self.entries_.astype(np.float32, copy=False) - c32
        e64 = None
        if kind is not None:
            e64 = self.entries_.astype(np.float64) - self.center_ if kind == "kdtree" else None
            level = _Level(
                kind, 0, ne, e32, e64, trees=self.flann_trees, checks=self.flann_checks, seed=self.seed * 1_000_003 + 7
            )
        else:
            half = 0.5 * np.einsum("ij,ij->i", e32, e32)
        step = self.match_rows_per_block()
        ent = np.asarray(self.entries_)
        for r0 in range(0, len(q), step):
            r1 = min(len(q), r0 + step)
            qr = q[r0:r1]
            q32 = qr.astype(np.float32) - c32
            if kind is not None:
                q64 = qr.astype(np.float64) - self.center_ if kind == "kdtree" else None
                ii = level.query(q32, q64)
                i1, i2 = ii[:, 0], ii[:, 1]
            else:
                i1, _, i2, _ = _top2(q32, e32, half)
            d1 = _exact_sq(qr, ent, i1)
            d2 = _exact_sq(qr, ent, i2)
            lo = np.minimum(d1, d2)
            hi = np.maximum(d1, d2)
            first = np.where(d1 <= d2, i1, i2)
            hit = self._decide(lo, hi) & (first >= 0)
            if self.ratio_distinct and self.ratio < 1.0:
                # A working descriptor close to an entry is not silenced by a near-duplicate
                # of that entry (one feature recorded twice during the build): the ratio
                # test only rejects a second candidate that is another feature.
                second = np.where(d1 <= d2, i2, i1)
                near = ~hit & (first >= 0) & (second >= 0) & (lo < self.match_distance**2)
                if near.any():
                    rows = np.flatnonzero(near)
                    gap = _exact_sq(ent[first[rows]], ent, second[rows])
                    hit[rows[gap < self.match_distance**2]] = True
            out[r0:r1][hit] = first[hit]
        return out

    def match_rows_per_block(self) -> int:
        """Query rows ``match`` scores per block: a split of its queries at multiples of this
        (``match_parallel``) gives every block, hence every float32 product, as one call does."""
        return max(256, _CHUNK_ELEMENTS // max(len(self.entries_), 1))

    def match_parallel(self, descriptors: np.ndarray, engine=None) -> np.ndarray:
        """``match(descriptors)`` with the rows cut into one task per worker of ``engine``
        (``bmmplace.parallel.Engine``; None = in this process), equal to ``match`` value for value.

        The database is built in order (Algorithm 1 is sequential) but, once built, each query is
        matched on its own, so chunks of queries are independent tasks.
        """
        q = np.asarray(descriptors)
        if engine is None or engine.in_process or q.ndim != 2 or len(q) <= self.match_rows_per_block():
            return self.match(q)
        from bmmplace.parallel import split_even

        parts = split_even(len(q), engine.workers, self.match_rows_per_block())
        ids = engine.map(_match_task, [q[a:b] for a, b in parts], shared=self.to_arrays())
        return np.concatenate(ids) if ids else np.zeros(0, np.int64)

    # -- storage ------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The database as plain arrays (entries, alias counts, centre, build parameters)."""
        if self.entries_ is None:
            raise DataError("the feature database has not been built", hint="call build() first")
        return {
            "entries": self.entries_,
            "alias_counts": self.alias_counts_,
            "center": self.center_,
            "match_distance": np.float64(self.match_distance),
            "ratio": np.float64(self.ratio),
            "ratio_distinct": np.bool_(self.ratio_distinct),
            "seed": np.int64(self.seed),
            "block_size": np.int64(self.block_size),
            "noise": np.float64(self.noise),
            "index": np.bytes_(self.index_used_ or self.index),
            "flann_trees": np.int64(self.flann_trees),
            "flann_checks": np.int64(self.flann_checks),
            "index_buffer": np.int64(self.index_buffer),
        }

    @classmethod
    def from_arrays(cls, arrays) -> FeatureDatabase:
        """Rebuild a database stored with ``to_arrays`` (artifacts without ``index`` are exact)."""

        def opt(key, default):
            if key not in arrays:
                return default
            v = arrays[key]
            if hasattr(v, "shape") and not isinstance(v, (np.generic, np.ndarray)):
                v = v[()]  # an HDF5 dataset
            v = np.asarray(v).item()
            return v.decode() if isinstance(v, bytes) else v

        for key in ("entries", "alias_counts", "center", "match_distance", "ratio"):
            if key not in arrays:
                raise DataError(f"stored feature database lacks {key!r}", hint="re-run the binarise stage")
        try:
            index = str(opt("index", "exact"))
            db = cls(
                float(opt("match_distance", None)),
                float(opt("ratio", None)),
                ratio_distinct=bool(opt("ratio_distinct", False)),
                seed=int(opt("seed", 0)),
                block_size=int(opt("block_size", 4096)),
                noise=float(opt("noise", 0.0)),
                index=index,
                flann_trees=int(opt("flann_trees", 4)),
                flann_checks=int(opt("flann_checks", 64)),
                index_buffer=int(opt("index_buffer", 16384)),
            )
            db.entries_ = np.asarray(arrays["entries"])
            db.alias_counts_ = np.asarray(arrays["alias_counts"], np.int64)
            db.center_ = np.asarray(arrays["center"], np.float64)
            db.index_used_ = db.resolve_index(*db.entries_.shape)
        except KeyError as err:
            raise DataError(f"stored feature database lacks {err.args[0]!r}", hint="re-run the binarise stage") from err
        return db


def _match_task(rows: np.ndarray, arrays: dict) -> np.ndarray:
    """Worker task: the entries matched by ``rows`` in the database stored as ``arrays``."""
    return FeatureDatabase.from_arrays(arrays).match(rows)


def _top2_dense(s: np.ndarray):
    """Column indices of the two smallest entries per row of a score matrix (-1 if absent)."""
    n, m = s.shape
    rows = np.arange(n)
    i1 = s.argmin(axis=1)
    if m < 2:
        return i1, np.full(n, -1, np.int64)
    s[rows, i1] = np.inf  # s is a scratch matrix of the caller
    return i1, s.argmin(axis=1)


@dataclass
class DescriptorBits:
    """Presence bits of the reference and working views over the kept database entries."""

    reference: sp.csr_matrix  # (n_ref_views, n_kept_entries) bool
    working: sp.csr_matrix  # (n_work_views, n_kept_entries) bool
    database: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _bits(ids_per_view: list[np.ndarray], n_cols: int) -> sp.csr_matrix:
    indptr, indices = [0], []
    for ids in ids_per_view:
        u = np.unique(ids[ids >= 0])
        indices.append(u)
        indptr.append(indptr[-1] + len(u))
    ind = np.concatenate(indices) if indices else np.zeros(0, np.int64)
    return sp.csr_matrix((np.ones(len(ind), bool), ind, np.asarray(indptr)), shape=(len(ids_per_view), n_cols))


def _check_cfg(cfg: dict) -> dict:
    # The database options a section leaves out (``binarise.laser.hu`` has only the matching
    # ones) take the schema's defaults of ``binarise.vision``, the full set.
    from bmmplace.config import section_defaults

    out = section_defaults("binarise.vision", cfg)
    out.pop("enabled", None)
    mv = out["min_views"]
    if isinstance(mv, bool) or not isinstance(mv, int) or mv < 1:
        raise ConfigError(f"min_views must be an integer >= 1, not {mv!r}", hint="e.g. min_views: 1")
    f = out["max_view_fraction"]
    if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
        raise ConfigError(
            f"max_view_fraction must be in (0, 1], not {f!r}", hint="e.g. max_view_fraction: 1.0 (no stop words)"
        )
    return out


def binarise_descriptors(
    ref_batches, work_batches, cfg: dict, *, seed: int = 0, progress: bool = False, engine=None
) -> DescriptorBits:
    """Presence bits of each view over the entries of the reference database (Algorithm 1).

    ``cfg`` is the ``binarise.vision`` section (or ``binarise.laser.hu`` for Hu vectors):
    ``match_distance``, ``ratio``, ``min_views``, ``max_view_fraction``, ``pca_dim`` and the
    optional ``block_size``, ``noise``, ``index``, ``auto_threshold``, ``flann_trees``,
    ``flann_checks``, ``index_buffer`` (see ``FeatureDatabase``).  With ``pca_dim`` set, every descriptor is first
    projected on the PCA axes fitted on the reference descriptors; ``match_distance`` is then
    a distance in the projected space, where distances are at most the original ones (an
    orthogonal projection) and nearly equal when most variance is kept.  ``engine``
    (``bmmplace.parallel.Engine``) matches the working descriptors in its workers.
    """
    from bmmplace.features.vision import PCA

    c = _check_cfg(cfg)
    t0 = time.perf_counter()
    # Stored rows (schema.Ragged) stay as they are: the build and the match use their array.
    ref = ref_batches if _stored_rows(ref_batches) is not None else [np.asarray(b) for b in ref_batches]
    work = work_batches if _stored_rows(work_batches) is not None else [np.asarray(b) for b in work_batches]
    pca = None
    if c["pca_dim"] is not None:
        ref, work = [np.asarray(b) for b in ref], [np.asarray(b) for b in work]
        stacked = [b for b in ref if b.size]
        if not stacked:
            raise DataError(
                "no reference descriptors to fit PCA on", hint="set pca_dim: null or check the reference sequence"
            )
        pca = PCA.fit(np.concatenate(stacked), c["pca_dim"], seed=seed)
        ref = [pca.transform(b) if b.size else np.zeros((0, c["pca_dim"])) for b in ref]
        work = [pca.transform(b) if b.size else np.zeros((0, c["pca_dim"])) for b in work]
    db = FeatureDatabase(
        c["match_distance"],
        c["ratio"],
        ratio_distinct=c["ratio_distinct"],
        seed=seed,
        block_size=c["block_size"],
        noise=c["noise"],
        index=c["index"],
        auto_threshold=c["auto_threshold"],
        flann_trees=c["flann_trees"],
        flann_checks=c["flann_checks"],
        index_buffer=c["index_buffer"],
    )
    ref_ids = db.build(ref, progress=progress)
    # The build's freed block buffers sit in the heap (glibc keeps up to twice its mmap
    # threshold free at the top): given back, or the working views' match holds them too.
    trim_heap()
    t_build = time.perf_counter() - t0
    n_entries = len(db.entries_)
    ref_bits = _bits(ref_ids, n_entries)
    view_counts = np.asarray(ref_bits.sum(axis=0)).ravel().astype(np.int64)
    n_ref = len(ref)
    keep = (view_counts >= c["min_views"]) & (view_counts <= c["max_view_fraction"] * n_ref)
    kept = np.flatnonzero(keep)

    full_ref = ref_bits
    ref_bits = ref_bits[:, kept].tocsr()
    arrays = db.to_arrays()
    database = {
        "entries": arrays["entries"],
        "alias_counts": arrays["alias_counts"],
        "view_counts": view_counts,
        "kept": kept.astype(np.int64),
        "center": arrays["center"],
        "match_distance": arrays["match_distance"],
        "ratio": arrays["ratio"],
        "ratio_distinct": arrays["ratio_distinct"],
        "min_views": np.int64(c["min_views"]),
        "max_view_fraction": np.float64(c["max_view_fraction"]),
        "pca_dim": np.int64(-1 if pca is None else c["pca_dim"]),
        "block_size": arrays["block_size"],
        "noise": arrays["noise"],
        "seed": arrays["seed"],
        "index": arrays["index"],
        "flann_trees": arrays["flann_trees"],
        "flann_checks": arrays["flann_checks"],
        "index_buffer": arrays["index_buffer"],
    }
    if pca is not None:
        database["pca_mean"] = pca.mean
        database["pca_components"] = pca.components
    # Every reference view's entries before pruning: what continuing the database needs.
    database["reference_indptr"] = full_ref.indptr.astype(np.int64)
    database["reference_indices"] = full_ref.indices.astype(np.int64)
    work_bits = match_descriptors(database, work, db=db, projected=True, engine=engine)
    info = {
        "n_entries": n_entries,
        "n_kept": int(len(kept)),
        "n_pruned": int(n_entries - len(kept)),
        "n_reference_descriptors": int(ref.offsets[-1] if hasattr(ref, "offsets") else sum(len(b) for b in ref)),
        "mean_bits_reference": float(ref_bits.sum(axis=1).mean()) if n_ref else 0.0,
        "mean_bits_working": float(work_bits.sum(axis=1).mean()) if len(work) else 0.0,
        "build_seconds": round(t_build, 3),
        "index": db.index_used_,
        "pca_variance_kept": None if pca is None else round(pca.variance_kept, 4),
    }
    log.info(
        "binarised: %(n_entries)d entries, %(n_pruned)d pruned, %(mean_bits_reference).1f bits "
        "per reference view, %(mean_bits_working).1f per working view",
        info,
    )
    return DescriptorBits(reference=ref_bits, working=work_bits, database=database, info=info)


# Working descriptors matched at a time when they are stored as one array (a multiple of the
# match's own blocks): 8 MiB of SIFT, held beside the entries and their centred float32 copy.
MATCH_PIECE_ROWS = 1 << 14


def _stored_rows(batches):
    """(rows, offsets) of batches that are one stored float array (``schema.Ragged``), else None.

    Only when stacking the blocks would give that array itself: 2-d float rows (float32 and
    float64 stay what they are, as ``_stack`` keeps them) and offsets that start at 0 and cover
    every row.
    """
    data, offsets = getattr(batches, "data", None), getattr(batches, "offsets", None)
    # An array, or a dataset of an open file (h5py), read when used.
    if offsets is None or not hasattr(data, "dtype") or len(getattr(data, "shape", ())) != 2:
        return None
    offsets = np.asarray(offsets, np.int64)
    if data.dtype not in (np.float32, np.float64) or len(offsets) < 2 or offsets[0] != 0 or offsets[-1] != len(data):
        return None
    return data, offsets


def _project(database: dict, batches) -> list[np.ndarray]:
    """Descriptors in the database's space: projected on its PCA axes when it has them."""
    from bmmplace.features.vision import PCA

    out = [np.asarray(b) for b in batches]
    k = int(np.asarray(database["pca_dim"]))
    if k < 0:
        return out
    pca = PCA(
        mean=np.asarray(database["pca_mean"]), components=np.asarray(database["pca_components"]), variance_kept=1.0
    )
    return [pca.transform(b) if b.size else np.zeros((0, k)) for b in out]


def match_descriptors(
    database: dict, batches, *, db: FeatureDatabase | None = None, projected: bool = False, engine=None
):
    """Presence bits (views × kept entries) of views matched against a stored database.

    ``database`` is the ``database`` dict of ``binarise_descriptors`` (as binary.h5 stores it);
    the working views of a run and of a run against a map both get their bits here, so the two
    agree bit for bit.  ``projected``: the batches are already in the PCA space.  ``engine``
    (``bmmplace.parallel.Engine``) matches the descriptors in its workers.
    """
    stored = _stored_rows(batches) if projected or int(np.asarray(database["pca_dim"])) < 0 else None
    if db is None:
        db = FeatureDatabase.from_arrays(database)
    n_entries = len(np.asarray(database["entries"]))
    if stored is not None:
        # One stored array of every view's rows: matched as it is, without a stacked copy, in
        # pieces of whole match blocks (each piece's products are the ones of one call), read
        # a piece at a time when the rows are still in the file.
        flat, bounds = stored
        rows = db.match_rows_per_block()
        piece = rows * max(1, MATCH_PIECE_ROWS // rows)
        ids = []
        for a in range(0, len(flat), piece):
            ids.append(db.match_parallel(np.asarray(flat[a : a + piece]), engine))
            trim_heap()  # the piece's score blocks, freed, given back before the next is read
        all_ids = np.concatenate(ids) if ids else np.zeros(0, np.int64)
        work = range(len(bounds) - 1)
    else:
        work = [np.asarray(b) for b in batches] if projected else _project(database, batches)
        sizes = [len(b) if b.size else 0 for b in work]
        flat = [b for b in work if b.size]
        all_ids = db.match_parallel(np.concatenate(flat), engine) if flat else np.zeros(0, np.int64)
        bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    work_ids = [all_ids[bounds[i] : bounds[i + 1]] for i in range(len(work))]
    return _bits(work_ids, n_entries)[:, np.asarray(database["kept"], np.int64)].tocsr()


def continue_database(database: dict, batches, *, progress: bool = False) -> tuple[dict, sp.csr_matrix]:
    """Algorithm 1 continued: ``batches`` (new reference frames, in order) added to a stored database.

    The stored entries are put first as one pseudo-frame — descriptors of one frame never match
    each other, so each becomes its own entry again, in the same order — and the new frames then
    run through the same build, each seeing every entry made before it: the database a build over
    the old and the new frames together gives (up to ties of the float32 search and FLANN's
    approximation).  The PCA axes, when any, stay those of the first build.  Pruning
    (``min_views``, ``max_view_fraction``) is redone over all reference views.

    Returns (the grown database, every reference view's bits over its kept entries, old views
    first); an old view's entries are the ones its frame made or matched, as before.
    """
    db0 = FeatureDatabase.from_arrays(database)
    old = np.asarray(database["entries"])
    n_old_entries = len(old)
    new = _project(database, batches)
    new = [b.astype(old.dtype, copy=False) if b.size else np.zeros((0, old.shape[1]), old.dtype) for b in new]
    db = FeatureDatabase(
        db0.match_distance,
        db0.ratio,
        ratio_distinct=db0.ratio_distinct,
        seed=db0.seed,
        block_size=db0.block_size,
        noise=db0.noise,
        index=db0.index,
        flann_trees=db0.flann_trees,
        flann_checks=db0.flann_checks,
        index_buffer=db0.index_buffer,
    )
    ids = db.build([old, *new], progress=progress)
    if not np.array_equal(ids[0], np.arange(n_old_entries)):
        raise DataError("the stored database's entries did not come back in order", hint="rebuild the map")
    n_entries = len(db.entries_)
    old_bits = sp.csr_matrix(
        (
            np.ones(len(database["reference_indices"]), bool),
            np.asarray(database["reference_indices"], np.int64),
            np.asarray(database["reference_indptr"], np.int64),
        ),
        shape=(len(database["reference_indptr"]) - 1, n_entries),
    )
    full = sp.vstack([old_bits, _bits(ids[1:], n_entries)], format="csr")
    view_counts = np.asarray(full.sum(axis=0)).ravel().astype(np.int64)
    n_ref = full.shape[0]
    min_views = int(np.asarray(database["min_views"]))
    max_fraction = float(np.asarray(database["max_view_fraction"]))
    kept = np.flatnonzero((view_counts >= min_views) & (view_counts <= max_fraction * n_ref))
    alias = np.asarray(db.alias_counts_, np.int64).copy()
    alias[:n_old_entries] += np.asarray(database["alias_counts"], np.int64)
    grown = dict(database)
    grown.update(
        {
            "entries": db.entries_,
            "alias_counts": alias,
            "view_counts": view_counts,
            "kept": kept.astype(np.int64),
            "center": db.center_,
            "index": np.bytes_(db.index_used_),
            "reference_indptr": full.indptr.astype(np.int64),
            "reference_indices": full.indices.astype(np.int64),
        }
    )
    log.info(
        "feature database continued: %d -> %d entries, %d kept, over %d reference views",
        n_old_entries,
        n_entries,
        len(kept),
        n_ref,
    )
    return grown, full[:, kept].tocsr()
