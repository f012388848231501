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
descriptors.  A block's descriptors are queried together against all entries created before the
block with one dense matrix product per chunk (BLAS), and against each other with one more;
then the block's frames are resolved in order, each seeing the frozen entries plus the entries
created by earlier frames of the same block.  The result is the literal algorithm's, exactly up
to ties and float rounding (scores are float32 on centred data; the two chosen distances are
recomputed in float64 before the decision).  The work is still O(N · E · d) multiply-adds, but
in large matrix products instead of per-frame tree rebuilds and per-point tree walks; see
``scripts/bench_vision.py`` for the measured ratio.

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

from .errors import ConfigError, DataError

log = logging.getLogger(__name__)

# Elements of one dense score matrix (block rows x entry columns): 2^23 float32 = 32 MiB.
_CHUNK_ELEMENTS = 1 << 23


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


class FeatureDatabase:
    """Algorithm 1's database of descriptor entries (see the module docstring for the rule).

    ``match_distance``: a descriptor matches its nearest entry only within this L2 distance.
    ``ratio``: Lowe's ratio test, nearest / second-nearest distance must be below this
    (1.0 turns it off).  Options: ``block_size`` (descriptors resolved per block; speed only),
    ``noise`` (relative size of Algorithm 1's perturbation of indexed entries; 0 = none).

    Fitted attributes: ``entries_`` (E, d), ``alias_counts_`` (E,), ``center_`` (d,).
    """

    def __init__(self, match_distance: float, ratio: float = 0.8, *, seed: int = 0,
                 block_size: int = 4096, noise: float = 0.0):
        if isinstance(match_distance, bool) or not isinstance(match_distance, (int, float)) \
                or not np.isfinite(match_distance) or match_distance <= 0:
            raise ConfigError(f"match_distance must be a positive number, not {match_distance!r}",
                              hint="e.g. match_distance: 250.0 for SIFT")
        if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0 < ratio <= 1:
            raise ConfigError(f"ratio must be in (0, 1], not {ratio!r}",
                              hint="e.g. ratio: 0.8 (1.0 disables Lowe's ratio test)")
        if isinstance(block_size, bool) or not isinstance(block_size, int) or block_size < 1:
            raise ConfigError(f"block_size must be a positive integer, not {block_size!r}",
                              hint="e.g. block_size: 4096")
        if isinstance(noise, bool) or not isinstance(noise, (int, float)) or not 0 <= noise < 0.05:
            raise ConfigError(f"noise must be in [0, 0.05), not {noise!r}",
                              hint="Algorithm 1 uses less than 0.005; 0 turns it off")
        self.match_distance = float(match_distance)
        self.ratio = float(ratio)
        self.seed = int(seed)
        self.block_size = int(block_size)
        self.noise = float(noise)
        self.entries_: np.ndarray | None = None
        self.alias_counts_: np.ndarray | None = None
        self.center_: np.ndarray | None = None

    # -- the decision rule ---------------------------------------------------------------
    def _decide(self, d1sq: np.ndarray, d2sq: np.ndarray) -> np.ndarray:
        """Which queries match their nearest entry: d1 < match_distance and d1 < ratio * d2."""
        return (d1sq < self.match_distance ** 2) & (d1sq < (self.ratio ** 2) * d2sq)

    @staticmethod
    def _stack(batches) -> tuple[np.ndarray, np.ndarray, np.dtype]:
        arrays = [np.asarray(b) for b in batches]
        dims = {a.shape[1] for a in arrays if a.ndim == 2 and a.shape[0] > 0}
        for i, a in enumerate(arrays):
            if a.ndim != 2 and a.size > 0:
                raise DataError(f"frame {i}: descriptors must be a 2-d array, not shape {a.shape}")
        if len(dims) > 1:
            raise DataError(f"frames have descriptors of different dimensions {sorted(dims)}",
                            hint="extract every frame of a stream with the same settings")
        d = dims.pop() if dims else max((a.shape[1] for a in arrays if a.ndim == 2), default=0)
        dtype = np.result_type(*[a.dtype for a in arrays if a.size], np.float32) \
            if any(a.size for a in arrays) else np.dtype(np.float32)
        if not np.issubdtype(dtype, np.floating):
            dtype = np.dtype(np.float32)
        sizes = np.array([a.shape[0] if a.size else 0 for a in arrays], np.int64)
        parts = [a.reshape(-1, d).astype(np.float64) for a in arrays if a.size]
        x = np.concatenate(parts) if parts else np.zeros((0, d))
        if not np.all(np.isfinite(x)):
            raise DataError("descriptors contain NaN or infinite values",
                            hint="check the feature extraction")
        return x, np.concatenate([[0], np.cumsum(sizes)]), dtype

    # -- Algorithm 1 -----------------------------------------------------------------------
    def build(self, batches: list[np.ndarray], *, progress: bool = False) -> list[np.ndarray]:
        """Run Algorithm 1 over ``batches`` (one (k, d) array per reference frame, in order).

        Returns, per frame, the entry id of each of its descriptors (the entry it created or
        aliased).  Sets ``entries_``, ``alias_counts_`` and ``center_``.
        """
        x, offsets, dtype = self._stack(batches)
        n, d = x.shape
        self.center_ = x.mean(axis=0) if n else np.zeros(d)
        xc = x - self.center_              # centring keeps float32 scores accurate
        q32 = xc.astype(np.float32)
        if self.noise > 0 and n:
            rng = np.random.default_rng(self.seed)
            scale = self.noise * float(np.sqrt((x ** 2).sum(axis=1).mean() / max(d, 1)))
            idx_pts = xc + rng.normal(0.0, scale, size=xc.shape)
        else:
            idx_pts = xc
        p32 = idx_pts.astype(np.float32)

        entry_of = np.full(n, -1, np.int64)
        creator: list[np.ndarray] = []       # descriptor index of each entry, in id order
        frozen = np.zeros((0, d), np.float32)  # indexed points of entries before the block
        frozen_half = np.zeros(0, np.float32)
        frozen_rows = np.zeros(0, np.int64)    # descriptor index behind each frozen entry
        n_entries = 0
        n_frames = len(offsets) - 1
        bar = tqdm(total=n_frames, desc="feature db", unit="frame", disable=not progress)
        f0 = 0
        while f0 < n_frames:
            f1 = f0 + 1
            while f1 < n_frames and offsets[f1 + 1] - offsets[f0] <= self.block_size:
                f1 += 1
            r0, r1 = offsets[f0], offsets[f1]
            qb, pb = q32[r0:r1], p32[r0:r1]
            # Against every entry made before this block, all at once.
            fi1, _, fi2, _ = _top2(qb, frozen, frozen_half)
            # Entries made by earlier frames of this block, filled in as frames are resolved.
            half_b = 0.5 * np.einsum("ij,ij->i", pb, pb)
            buf = np.empty_like(pb)
            buf_half = np.empty_like(half_b)
            new_local: list[int] = []            # block-local rows that became entries
            for f in range(f0, f1):
                a, b = offsets[f] - r0, offsets[f + 1] - r0
                if a == b:
                    continue
                k = b - a
                qrows = np.arange(offsets[f], offsets[f + 1])
                # Candidates as descriptor rows: the two best frozen entries, then the two
                # best entries made by earlier frames of this block.
                c_rows = np.stack([np.where(fi1[a:b] >= 0, frozen_rows[np.maximum(fi1[a:b], 0)], -1)
                                   if len(frozen_rows) else np.full(k, -1),
                                   np.where(fi2[a:b] >= 0, frozen_rows[np.maximum(fi2[a:b], 0)], -1)
                                   if len(frozen_rows) else np.full(k, -1)], axis=1)
                if new_local:
                    cols = np.asarray(new_local)
                    m = len(cols)
                    li1, li2 = _top2_dense(buf_half[:m] - qb[a:b] @ buf[:m].T)
                    l_rows = np.stack([np.where(li1 >= 0, cols[np.maximum(li1, 0)] + r0, -1),
                                       np.where(li2 >= 0, cols[np.maximum(li2, 0)] + r0, -1)], axis=1)
                    c_rows = np.concatenate([c_rows, l_rows], axis=1)
                # Exact float64 distances of the candidates decide (scores were float32).
                c_d = np.full(c_rows.shape, np.inf)
                okc = c_rows >= 0
                if okc.any():
                    diff = xc[np.broadcast_to(qrows[:, None], c_rows.shape)[okc]] - idx_pts[c_rows[okc]]
                    c_d[okc] = np.einsum("ij,ij->i", diff, diff)
                order = np.argsort(c_d, axis=1, kind="stable")[:, :2]
                rr = np.arange(k)
                d1, d2 = c_d[rr, order[:, 0]], c_d[rr, order[:, 1]]
                best_row = c_rows[rr, order[:, 0]]
                hit = self._decide(d1, d2) & (best_row >= 0)
                rows = qrows
                entry_of[rows[hit]] = entry_of[best_row[hit]]
                fresh = rows[~hit]
                entry_of[fresh] = n_entries + np.arange(len(fresh))
                n_entries += len(fresh)
                creator.append(fresh)
                m = len(new_local)
                buf[m:m + len(fresh)] = pb[fresh - r0]
                buf_half[m:m + len(fresh)] = half_b[fresh - r0]
                new_local.extend((fresh - r0).tolist())
            bar.update(f1 - f0)
            if new_local:
                cols = np.asarray(new_local) + r0
                frozen = np.concatenate([frozen, p32[cols]])
                frozen_half = np.concatenate([frozen_half, 0.5 * np.einsum("ij,ij->i", p32[cols], p32[cols])])
                frozen_rows = np.concatenate([frozen_rows, cols])
            f0 = f1
        bar.close()
        creators = np.concatenate(creator) if creator else np.zeros(0, np.int64)
        self.entries_ = x[creators].astype(dtype)
        counts = np.bincount(entry_of, minlength=n_entries) if n else np.zeros(0, np.int64)
        self.alias_counts_ = (counts - 1).astype(np.int64)
        log.info("feature database: %d descriptors in %d frames -> %d entries",
                 n, n_frames, n_entries)
        return [entry_of[offsets[i]:offsets[i + 1]] for i in range(n_frames)]

    def match(self, descriptors: np.ndarray) -> np.ndarray:
        """Entry id matched by each descriptor under the same rule, -1 where none matches."""
        if self.entries_ is None:
            raise DataError("the feature database has not been built",
                            hint="call build() or load it with from_arrays()")
        q = np.asarray(descriptors, np.float64)
        if q.size == 0:
            return np.zeros(0 if q.ndim < 2 else q.shape[0], np.int64)
        if q.ndim != 2 or q.shape[1] != self.entries_.shape[1]:
            raise DataError(f"descriptors of shape {q.shape} do not fit a database of "
                            f"{self.entries_.shape[1]}-d entries", hint="use the same extraction settings")
        e = self.entries_.astype(np.float64) - self.center_
        qc = q - self.center_
        e32, q32 = e.astype(np.float32), qc.astype(np.float32)
        half = 0.5 * np.einsum("ij,ij->i", e32, e32)
        out = np.full(len(q), -1, np.int64)
        step = max(1, _CHUNK_ELEMENTS // max(len(e), 1))
        for r0 in range(0, len(q), max(step, 256)):
            r1 = min(len(q), r0 + max(step, 256))
            i1, _, i2, _ = _top2(q32[r0:r1], e32, half)
            d1 = _exact_sq(qc[r0:r1], e, i1)
            d2 = _exact_sq(qc[r0:r1], e, i2)
            lo = np.minimum(d1, d2)
            hi = np.maximum(d1, d2)
            first = np.where(d1 <= d2, i1, i2)
            hit = self._decide(lo, hi) & (first >= 0)
            out[r0:r1][hit] = first[hit]
        return out

    # -- storage ------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The database as plain arrays (entries, alias counts, centre, build parameters)."""
        if self.entries_ is None:
            raise DataError("the feature database has not been built", hint="call build() first")
        return {"entries": self.entries_, "alias_counts": self.alias_counts_,
                "center": self.center_,
                "match_distance": np.float64(self.match_distance),
                "ratio": np.float64(self.ratio), "seed": np.int64(self.seed),
                "block_size": np.int64(self.block_size), "noise": np.float64(self.noise)}

    @classmethod
    def from_arrays(cls, arrays) -> "FeatureDatabase":
        """Rebuild a database stored with ``to_arrays``."""
        try:
            db = cls(float(arrays["match_distance"]), float(arrays["ratio"]),
                     seed=int(arrays["seed"]), block_size=int(arrays["block_size"]),
                     noise=float(arrays["noise"]))
            db.entries_ = np.asarray(arrays["entries"])
            db.alias_counts_ = np.asarray(arrays["alias_counts"], np.int64)
            db.center_ = np.asarray(arrays["center"], np.float64)
        except KeyError as err:
            raise DataError(f"stored feature database lacks {err.args[0]!r}",
                            hint="re-run the binarise stage") from err
        return db


def _top2_dense(s: np.ndarray):
    """Column indices of the two smallest entries per row of a score matrix (-1 if absent)."""
    n, m = s.shape
    rows = np.arange(n)
    i1 = s.argmin(axis=1)
    if m < 2:
        return i1, np.full(n, -1, np.int64)
    s[rows, i1] = np.inf                # s is a scratch matrix of the caller
    return i1, s.argmin(axis=1)


@dataclass
class DescriptorBits:
    """Presence bits of the reference and working views over the kept database entries."""

    reference: sp.csr_matrix            # (n_ref_views, n_kept_entries) bool
    working: sp.csr_matrix              # (n_work_views, n_kept_entries) bool
    database: dict[str, np.ndarray] = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def _bits(ids_per_view: list[np.ndarray], n_cols: int) -> sp.csr_matrix:
    indptr, indices = [0], []
    for ids in ids_per_view:
        u = np.unique(ids[ids >= 0])
        indices.append(u)
        indptr.append(indptr[-1] + len(u))
    ind = np.concatenate(indices) if indices else np.zeros(0, np.int64)
    return sp.csr_matrix((np.ones(len(ind), bool), ind, np.asarray(indptr)),
                         shape=(len(ids_per_view), n_cols))


def _check_cfg(cfg: dict) -> dict:
    out = {"match_distance": cfg.get("match_distance", 250.0), "ratio": cfg.get("ratio", 0.8),
           "min_views": cfg.get("min_views", 1), "max_view_fraction": cfg.get("max_view_fraction", 1.0),
           "pca_dim": cfg.get("pca_dim"), "block_size": cfg.get("block_size", 4096),
           "noise": cfg.get("noise", 0.0)}
    mv = out["min_views"]
    if isinstance(mv, bool) or not isinstance(mv, int) or mv < 1:
        raise ConfigError(f"min_views must be an integer >= 1, not {mv!r}", hint="e.g. min_views: 1")
    f = out["max_view_fraction"]
    if isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f <= 1:
        raise ConfigError(f"max_view_fraction must be in (0, 1], not {f!r}",
                          hint="e.g. max_view_fraction: 1.0 (no stop words)")
    return out


def binarise_descriptors(ref_batches, work_batches, cfg: dict, *, seed: int = 0,
                         progress: bool = False) -> DescriptorBits:
    """Presence bits of each view over the entries of the reference database (Algorithm 1).

    ``cfg`` is the ``binarise.vision`` section (or ``binarise.laser.hu`` for Hu vectors):
    ``match_distance``, ``ratio``, ``min_views``, ``max_view_fraction``, ``pca_dim`` and the
    optional ``block_size``, ``noise``.  With ``pca_dim`` set, every descriptor is first
    projected on the PCA axes fitted on the reference descriptors; ``match_distance`` is then
    a distance in the projected space, where distances are at most the original ones (an
    orthogonal projection) and nearly equal when most variance is kept.
    """
    from .vision import PCA

    c = _check_cfg(cfg)
    t0 = time.perf_counter()
    ref = [np.asarray(b) for b in ref_batches]
    work = [np.asarray(b) for b in work_batches]
    pca = None
    if c["pca_dim"] is not None:
        stacked = [b for b in ref if b.size]
        if not stacked:
            raise DataError("no reference descriptors to fit PCA on",
                            hint="set pca_dim: null or check the reference sequence")
        pca = PCA.fit(np.concatenate(stacked), c["pca_dim"], seed=seed)
        ref = [pca.transform(b) if b.size else np.zeros((0, c["pca_dim"])) for b in ref]
        work = [pca.transform(b) if b.size else np.zeros((0, c["pca_dim"])) for b in work]
    db = FeatureDatabase(c["match_distance"], c["ratio"], seed=seed,
                         block_size=c["block_size"], noise=c["noise"])
    ref_ids = db.build(ref, progress=progress)
    t_build = time.perf_counter() - t0
    n_entries = len(db.entries_)
    ref_bits = _bits(ref_ids, n_entries)
    view_counts = np.asarray(ref_bits.sum(axis=0)).ravel().astype(np.int64)
    n_ref = len(ref)
    keep = (view_counts >= c["min_views"]) & (view_counts <= c["max_view_fraction"] * n_ref)
    kept = np.flatnonzero(keep)

    sizes = [len(b) if b.size else 0 for b in work]
    flat = [b for b in work if b.size]
    all_ids = db.match(np.concatenate(flat)) if flat else np.zeros(0, np.int64)
    bounds = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    work_ids = [all_ids[bounds[i]:bounds[i + 1]] for i in range(len(work))]
    work_bits = _bits(work_ids, n_entries)

    ref_bits, work_bits = ref_bits[:, kept].tocsr(), work_bits[:, kept].tocsr()
    arrays = db.to_arrays()
    database = {"entries": arrays["entries"], "alias_counts": arrays["alias_counts"],
                "view_counts": view_counts, "kept": kept.astype(np.int64), "center": arrays["center"],
                "match_distance": arrays["match_distance"], "ratio": arrays["ratio"],
                "min_views": np.int64(c["min_views"]),
                "max_view_fraction": np.float64(c["max_view_fraction"]),
                "pca_dim": np.int64(-1 if pca is None else c["pca_dim"]),
                "block_size": arrays["block_size"], "noise": arrays["noise"], "seed": arrays["seed"]}
    if pca is not None:
        database["pca_mean"] = pca.mean
        database["pca_components"] = pca.components
    info = {"n_entries": n_entries, "n_kept": int(len(kept)), "n_pruned": int(n_entries - len(kept)),
            "n_reference_descriptors": int(sum(len(b) for b in ref)),
            "mean_bits_reference": float(ref_bits.sum(axis=1).mean()) if n_ref else 0.0,
            "mean_bits_working": float(work_bits.sum(axis=1).mean()) if work else 0.0,
            "build_seconds": round(t_build, 3),
            "pca_variance_kept": None if pca is None else round(pca.variance_kept, 4)}
    log.info("binarised: %(n_entries)d entries, %(n_pruned)d pruned, %(mean_bits_reference).1f bits "
             "per reference view, %(mean_bits_working).1f per working view", info)
    return DescriptorBits(reference=ref_bits, working=work_bits, database=database, info=info)
