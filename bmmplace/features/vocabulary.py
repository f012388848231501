"""Visual-word style vocabularies of descriptor vectors, and the bits they give each view.

This module owns k-means (``kmeans``: k-means++ seeding, Lloyd's iterations) and the binary
form of a *bag of words*: descriptors quantised to their nearest word, one bit per word a view
uses (Sivic & Zisserman 2003).  It serves the ``laser/shape`` block (``binarise.laser.shape``),
whose local shape contexts are continuous vectors with no natural cluster radius: Algorithm 1's
fixed ``match_distance`` (``featuredb``) makes a new entry of nearly every descriptor at a small
radius and merges unlike ones at a large one, while the nearest of a fixed set of words always
answers.  A single vocabulary's cell borders cut through clusters of one wall's descriptors
arbitrarily, so ``vocabularies`` independent ones (each its own k-means++ seeding) are fitted
and a view sets one bit per vocabulary and word: two scans of one place then share most of
their words even where one vocabulary splits them.  The evaluation's SIFT bag-of-words peer
(``evaluation.peers``) uses the same ``kmeans``.

The stored form (``binary.h5``: ``databases/<block>/``) is ``centres`` (all words, the
vocabularies one after another, float32) and ``sizes`` (words per vocabulary); a working view,
or a view added to a map, is coded by the same words (``vocabulary_bits``).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from bmmplace.errors import ConfigError, DataError

log = logging.getLogger(__name__)

__all__ = ["kmeans", "nearest", "fit_vocabularies", "vocabulary_bits", "KMEANS_ITERATIONS"]

KMEANS_ITERATIONS = 25
_BLOCK = 8192  # descriptors whose distances to the words are held at a time


def _sq_dist(X: np.ndarray, C: np.ndarray, cn: np.ndarray | None = None) -> np.ndarray:
    cn = (C * C).sum(axis=1) if cn is None else cn
    return np.maximum((X * X).sum(axis=1)[:, None] - 2.0 * (X @ C.T) + cn[None, :], 0.0)


def nearest(X: np.ndarray, C: np.ndarray, block: int = _BLOCK) -> np.ndarray:
    """Index of the nearest row of ``C`` (L2) for every row of ``X``."""
    cn = (C * C).sum(axis=1)
    out = np.empty(len(X), dtype=np.int64)
    for s in range(0, len(X), block):
        out[s : s + block] = np.argmin(_sq_dist(X[s : s + block], C, cn), axis=1)
    return out


def kmeans(X, k: int, *, seed: int = 0, n_iter: int = KMEANS_ITERATIONS) -> np.ndarray:
    """k centres of the rows of ``X``: k-means++ seeding (``seed``), then Lloyd's iterations.

    Stops when no assignment changes or after ``n_iter`` iterations; an emptied cluster keeps
    its centre.  ``k`` is capped by the number of distinct rows' count ``len(X)``.
    """
    X = np.asarray(X, dtype=np.float64)
    n = len(X)
    k = int(min(k, n))
    if k <= 0:
        return np.zeros((0, X.shape[1] if X.ndim == 2 else 0))
    rng = np.random.default_rng(seed)
    centres = np.empty((k, X.shape[1]))
    centres[0] = X[rng.integers(n)]
    d2 = _sq_dist(X, centres[:1]).ravel()
    for i in range(1, k):
        total = d2.sum()
        # All points on chosen centres already (duplicates): any point will do.
        j = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[i] = X[j]
        d2 = np.minimum(d2, _sq_dist(X, centres[i : i + 1]).ravel())
    labels = None
    for _ in range(max(1, n_iter)):
        new = nearest(X, centres)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        counts = np.bincount(labels, minlength=k)
        sums = np.zeros_like(centres)
        np.add.at(sums, labels, X)
        filled = counts > 0
        centres[filled] = sums[filled] / counts[filled, None]
    return centres


def _check(cfg: dict) -> tuple[int, int, int]:
    words, n_voc, sample = cfg["words"], cfg["vocabularies"], cfg["fit_max_descriptors"]
    for key, v in (("words", words), ("vocabularies", n_voc), ("fit_max_descriptors", sample)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ConfigError(f"{key} must be an integer >= 1, not {v!r}", hint=f"e.g. {key}: 1000")
    return int(words), int(n_voc), int(sample)


def fit_vocabularies(ref_batches, cfg: dict, *, seed: int = 0) -> dict[str, np.ndarray]:
    """``vocabularies`` k-means vocabularies of ``words`` words each over the reference
    descriptors (at most ``fit_max_descriptors`` of them, drawn with ``seed``), as stored."""
    words, n_voc, sample = _check(cfg)
    t0 = time.perf_counter()
    rows = [np.asarray(b, np.float64) for b in ref_batches if len(b)]
    if not rows:
        raise DataError(
            "no reference descriptors to fit a vocabulary on",
            hint="the reference scans have no contour; disable the block (binarise.laser.shape.enabled: false)",
        )
    X = np.concatenate(rows)
    rng = np.random.default_rng(seed)
    if len(X) > sample:
        X = X[np.sort(rng.choice(len(X), sample, replace=False))]
    # Each vocabulary its own seeding: the cell borders fall elsewhere (module docstring).
    centres = [kmeans(X, words, seed=seed + v) for v in range(n_voc)]
    log.info(
        "vocabulary: %d x %d words over %d descriptors in %.1f s",
        n_voc,
        len(centres[0]),
        len(X),
        time.perf_counter() - t0,
    )
    return {
        "centres": np.concatenate(centres).astype(np.float32),
        "sizes": np.array([len(c) for c in centres], np.int64),
    }


def vocabulary_bits(database: dict, batches) -> sp.csr_matrix:
    """(views × words) bool: a view's bit of each word one of its descriptors is nearest to,
    in every vocabulary of ``database`` (``fit_vocabularies``)."""
    centres = np.asarray(database["centres"], np.float64)
    sizes = np.asarray(database["sizes"], np.int64)
    if centres.ndim != 2 or sizes.sum() != len(centres):
        raise DataError("stored vocabulary is malformed (centres do not add up to sizes)", hint="re-run binarise")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    lens = [len(b) for b in batches]
    if not lens or sum(lens) == 0:
        return sp.csr_matrix((len(lens), len(centres)), dtype=bool)
    X = np.concatenate([np.asarray(b, np.float64).reshape(-1, centres.shape[1]) for b in batches])
    view = np.repeat(np.arange(len(lens)), lens)
    cols = [starts[v] + nearest(X, centres[starts[v] : starts[v + 1]]) for v in range(len(sizes))]
    rows = np.tile(view, len(sizes))
    M = sp.csr_matrix(
        (np.ones(len(rows), bool), (rows, np.concatenate(cols))), shape=(len(lens), len(centres)), dtype=bool
    )
    M.sum_duplicates()
    M.data[:] = True
    return M
