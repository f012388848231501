"""Raw-data peers: the place recognisers a user would pick instead of bmmplace, on the same views.

This module owns the peers' score matrices and the choice of which peers a run gets.  Unlike
the FIM baselines (``baselines``: nearest neighbour on the very bits the mixture sees), a peer
works on the raw data: the images, the SIFT descriptors, the laser scans.  Every peer is a pure
function ``(reference data, working data) -> scores`` (n_queries × n_places, higher = more
similar; distances are negated), ready for ``metrics.evaluate_scores``.

Image peers (need a camera):

* ``sad`` — Milford 2013 ("Vision-based place recognition: how low can you go?") and the
  single-image front end of SeqSLAM: the grey image resized to 32×24, each 4×4 patch normalised
  to zero mean and unit variance, the sum of absolute differences (mean over pixels) to every
  reference thumbnail, nearest neighbour.
* ``bow`` — Sivic & Zisserman 2003 (Video Google) / DBoW: a vocabulary of 500 visual words
  (at most one word per reference descriptor) by seeded k-means++ / Lloyd on the reference SIFT
  descriptors, each view a histogram of its descriptors' nearest words, weighted by
  tf-idf (tf = n_wd / n_d, idf = log(N / N_w) over the N reference views), cosine similarity.

Laser peers (need a laser):

* ``scancontext`` — Kim & Kim 2018, in 2D: a polar grid of 20 rings (1 m, out to 20 m) ×
  60 sectors over the scan's field of view, each cell holding the largest range of the returns
  in it (0 when empty); the distance of two contexts is the mean over the sectors occupied in
  both of 1 − cosine of their ring columns, minimised over the circular sector shifts of the
  reference context.  (A 180° scan's sectors cover its 180°; shifts are still searched, as the
  method does.)
* ``range-hist`` — L1 nearest neighbour on the range histogram the extract stage stores
  (``laser/features/range_hist``: shares of the valid returns per bin).
* ``d2`` — Osada et al. 2002, the D2 shape distribution: the histogram of the distances between
  all pairs of the scan's end points (every 2nd valid return within 20 m), 40 bins of 0.5 m,
  normalised to sum 1; L1 nearest neighbour.  Invariant to the robot's heading.

Sequence peer (time-ordered data):

* ``seqslam`` — Milford & Wyeth 2012: the difference matrix of the best single-view peer
  (``best_peer``; distance = −score) searched along straight lines through the last ds = 10
  working views, velocities 0.8–1.2 places per view in steps of 0.1, without the local
  contrast enhancement (it lowered every development set tried, findings §3).  A line ends at
  the candidate place at the current view; its score is the mean difference along it, over the
  views and places it has (the first views of the sequence use the views there are, a line
  running off the start of the reference uses its part inside).

Ties, empty views: a view without a descriptor, a scan without returns, or an unreadable
frame has an all-zero descriptor and scores equally against every place with one; ties rank
by place index, as everywhere in ``metrics``.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
from scipy.spatial.distance import cdist
from tqdm import tqdm

from bmmplace.errors import ConfigError, DataError, rerun, setting
from bmmplace.features.vocabulary import kmeans
from bmmplace.features.vocabulary import nearest as _nearest

log = logging.getLogger(__name__)

__all__ = [
    "IMAGE_PEERS",
    "LASER_PEERS",
    "PEERS",
    "sad_thumbnail",
    "sad_scores",
    "kmeans",
    "bow_scores",
    "scan_context",
    "scancontext_scores",
    "range_hist_scores",
    "d2_histogram",
    "d2_scores",
    "seqslam_scores",
    "applicable_peers",
    "check_peers",
    "load_peer_data",
    "compute_peers",
]

IMAGE_PEERS = ("sad", "bow")
LASER_PEERS = ("scancontext", "range-hist", "d2")
SEQUENCE_PEERS = ("seqslam",)
PEERS = IMAGE_PEERS + LASER_PEERS + SEQUENCE_PEERS

# Milford 2013 / SeqSLAM: thumbnail and patch size.
SAD_SIZE = (32, 24)  # width, height
SAD_PATCH = 4
# BoW vocabulary.
BOW_WORDS = 500
# Kim & Kim 2018: 20 rings × 60 sectors (their 3D setting); 2D scans indoors: out to 20 m.
SC_RINGS = 20
SC_SECTORS = 60
SC_MAX_RADIUS = 20.0
# Osada et al. 2002, as measured in findings §5.
D2_BINS = 40
D2_MAX = 20.0
D2_EVERY = 2
# Milford & Wyeth 2012.
SEQ_LENGTH = 10
SEQ_VELOCITIES = (0.8, 0.9, 1.0, 1.1, 1.2)


# --------------------------------------------------------------------------- SAD


def sad_thumbnail(image: np.ndarray, size=SAD_SIZE, patch: int = SAD_PATCH) -> np.ndarray:
    """The patch-normalised thumbnail of a grey image, flattened (height·width floats).

    The image is shrunk by area averaging to ``size`` (width, height); each ``patch``×``patch``
    block is then shifted to zero mean and scaled to unit standard deviation (a flat block
    becomes zeros), which removes the local brightness and contrast the lighting sets.
    """
    import cv2

    w, h = size
    if h % patch or w % patch:
        raise ValueError(f"thumbnail size {size} is not a multiple of the patch size {patch}")
    img = np.asarray(image, dtype=np.float32)
    if img.ndim == 3:
        img = img.mean(axis=2)
    if img.shape != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    blocks = img.reshape(h // patch, patch, w // patch, patch).astype(np.float64)
    mean = blocks.mean(axis=(1, 3), keepdims=True)
    std = blocks.std(axis=(1, 3), keepdims=True)
    norm = np.where(std > 1e-9, (blocks - mean) / np.where(std > 1e-9, std, 1.0), 0.0)
    return norm.reshape(h, w).ravel()


def sad_scores(ref_thumbs, work_thumbs) -> np.ndarray:
    """−(mean absolute difference) between working and reference thumbnails (n_q × n_p)."""
    R = np.asarray(ref_thumbs, dtype=np.float64)
    Q = np.asarray(work_thumbs, dtype=np.float64)
    if R.ndim != 2 or Q.ndim != 2 or R.shape[1] != Q.shape[1]:
        raise DataError(
            f"thumbnails of shapes {R.shape} and {Q.shape} cannot be compared",
            hint="make both with sad_thumbnail and the same size",
        )
    if len(R) == 0 or len(Q) == 0:
        return np.zeros((len(Q), len(R)))
    return -cdist(Q, R, "cityblock") / R.shape[1]


# --------------------------------------------------------------------------- BoW


def _word_histograms(descriptors, vocabulary: np.ndarray) -> np.ndarray:
    k = len(vocabulary)
    H = np.zeros((len(descriptors), k))
    for i, d in enumerate(descriptors):
        d = np.asarray(d, dtype=np.float64).reshape(-1, vocabulary.shape[1] if k else 0)
        if len(d) and k:
            H[i] = np.bincount(_nearest(d, vocabulary), minlength=k)
    return H


def bow_scores(
    ref_descriptors, work_descriptors, *, n_words: int = BOW_WORDS, seed: int = 0, vocabulary: np.ndarray | None = None
) -> np.ndarray:
    """tf-idf cosine of bag-of-visual-words histograms (n_q × n_p).

    ``ref_descriptors`` / ``work_descriptors``: one (n_i × dim) array per view.  The vocabulary
    (``n_words`` k-means centres of all reference descriptors, capped by their number) is built
    here unless given.  tf = n_wd / n_d, idf_w = log(N / N_w) with N the reference views and N_w
    those holding word w (at least 1); a view without words scores 0.
    """
    if vocabulary is None:
        parts = [np.asarray(d, dtype=np.float64) for d in ref_descriptors if len(d)]
        allref = np.concatenate(parts) if parts else np.zeros((0, 128))
        vocabulary = kmeans(allref, n_words, seed=seed)
    Hr = _word_histograms(ref_descriptors, vocabulary)
    Hq = _word_histograms(work_descriptors, vocabulary)
    N = max(len(Hr), 1)
    idf = np.log(N / np.maximum((Hr > 0).sum(axis=0), 1.0))

    def weigh(H):
        n = H.sum(axis=1, keepdims=True)
        V = np.where(n > 0, H / np.where(n > 0, n, 1.0), 0.0) * idf[None, :]
        norm = np.linalg.norm(V, axis=1, keepdims=True)
        return np.where(norm > 0, V / np.where(norm > 0, norm, 1.0), 0.0)

    return weigh(Hq) @ weigh(Hr).T


# --------------------------------------------------------------------------- laser helpers


def _valid_returns(ranges, max_range) -> np.ndarray:
    """Mask of the returns: finite, > 0 and below the scan's maximum range (no-returns are not)."""
    R = np.asarray(ranges, dtype=np.float64)
    mr = (
        np.broadcast_to(np.asarray(max_range, dtype=np.float64).reshape(-1, 1), R.shape)
        if R.ndim == 2
        else np.asarray(max_range, dtype=np.float64)
    )
    finite = np.isfinite(R)
    Rf = np.where(finite, R, 0.0)
    return finite & (Rf > 0) & (Rf < mr)


# --------------------------------------------------------------------------- Scan Context


def scan_context(
    ranges,
    angles,
    max_range,
    *,
    n_rings: int = SC_RINGS,
    n_sectors: int = SC_SECTORS,
    max_radius: float = SC_MAX_RADIUS,
) -> np.ndarray:
    """Scan Contexts of a block of scans, (n_scans, n_rings, n_sectors).

    Ring ``i`` holds ranges in [i, i+1)·max_radius/n_rings; sector ``j`` the bearings in the
    j-th of ``n_sectors`` equal slices of the field of view (from the first beam's bearing,
    the slice width being the field of view, one beam spacing included, over ``n_sectors``).
    A cell is the largest range of the returns in it, 0 when empty (Kim & Kim 2018, eq. 1, with
    the range in place of the height a 2D scan does not have).
    """
    R = np.atleast_2d(np.asarray(ranges, dtype=np.float64))
    a = np.asarray(angles, dtype=np.float64).ravel()
    if R.shape[1] != a.size:
        raise DataError(f"scans have {R.shape[1]} beams but {a.size} bearings", hint="give one bearing per beam")
    valid = _valid_returns(R, np.broadcast_to(np.asarray(max_range, np.float64).reshape(-1), (len(R),)))
    valid &= np.where(np.isfinite(R), R, np.inf) < max_radius
    step = float(np.median(np.abs(np.diff(a)))) if a.size > 1 else 2 * np.pi
    fov = min(float(a.max() - a.min()) + step, 2 * np.pi)
    # (+1e-9: a beam on a sector boundary belongs to the sector it starts, despite rounding.)
    sector = np.clip(np.floor((a - a.min()) / fov * n_sectors + 1e-9).astype(np.int64), 0, n_sectors - 1)
    out = np.zeros((len(R), n_rings, n_sectors))
    rows, beams = np.nonzero(valid)
    r = R[rows, beams]
    ring = np.clip((r / max_radius * n_rings).astype(np.int64), 0, n_rings - 1)
    np.maximum.at(out, (rows, ring, sector[beams]), r)
    return out


def scancontext_scores(ref_contexts, work_contexts, *, block: int = 512) -> np.ndarray:
    """−(Scan Context distance) of every working context to every reference one (n_q × n_p).

    d(q, c) = min over shifts s of mean over sectors j occupied in both q and shift(c, s) of
    1 − cos(q_j, shift(c, s)_j) (Kim & Kim 2018, eqs. 5–6; a pair without a common occupied
    sector has distance 1).  All shifts of ``n_sectors`` are searched, as one matrix product
    per shift over the unit column vectors.
    """
    C = np.asarray(ref_contexts, dtype=np.float64)
    Q = np.asarray(work_contexts, dtype=np.float64)
    if C.ndim != 3 or Q.ndim != 3 or C.shape[1:] != Q.shape[1:]:
        raise DataError(
            f"scan contexts of shapes {C.shape} and {Q.shape} cannot be compared",
            hint="make both with scan_context and the same grid",
        )
    n_s = C.shape[2]

    def unit(X):
        norm = np.linalg.norm(X, axis=1, keepdims=True)  # per sector (column)
        return np.where(norm > 0, X / np.where(norm > 0, norm, 1.0), 0.0), (norm[:, 0, :] > 0)

    Cu, Cv = unit(C)
    Qu, Qv = unit(Q)
    Qf = Qu.reshape(len(Q), -1).astype(np.float32)
    Qvf = Qv.astype(np.float32)
    best = np.full((len(Q), len(C)), np.inf)
    for s in range(n_s):
        Cs = np.roll(Cu, -s, axis=2).reshape(len(C), -1).astype(np.float32)
        Cvs = np.roll(Cv, -s, axis=1).astype(np.float32)
        for a in range(0, len(Q), block):
            sim = Qf[a : a + block] @ Cs.T
            cnt = Qvf[a : a + block] @ Cvs.T
            d = np.where(cnt > 0, 1.0 - sim / np.maximum(cnt, 1.0), 1.0)
            np.minimum(best[a : a + block], d, out=best[a : a + block])
    return -best


# --------------------------------------------------------------------------- histograms


def _l1_scores(ref_hist, work_hist) -> np.ndarray:
    R = np.asarray(ref_hist, dtype=np.float64)
    Q = np.asarray(work_hist, dtype=np.float64)
    if R.ndim != 2 or Q.ndim != 2 or R.shape[1] != Q.shape[1]:
        raise DataError(
            f"histograms of shapes {R.shape} and {Q.shape} cannot be compared", hint="make both with the same bins"
        )
    if len(R) == 0 or len(Q) == 0:
        return np.zeros((len(Q), len(R)))
    return -cdist(Q, R, "cityblock")


def range_hist_scores(ref_hist, work_hist) -> np.ndarray:
    """−L1 distance between range histograms (n_q × n_p)."""
    return _l1_scores(ref_hist, work_hist)


def d2_histogram(
    ranges, angles, max_range, *, every: int = D2_EVERY, bins: int = D2_BINS, max_distance: float = D2_MAX
) -> np.ndarray:
    """D2 shape distributions of a block of scans, (n_scans, bins), each row summing to 1.

    End points: every ``every``-th valid return (in beam order) closer than ``max_distance``;
    histogram of the distances of all pairs of them in ``bins`` equal bins over
    [0, ``max_distance``), normalised to a distribution over those bins (pairs farther apart
    are left out; findings §5 measured this form).  A scan without two end points closer than
    ``max_distance`` is 0.
    """
    R = np.atleast_2d(np.asarray(ranges, dtype=np.float64))
    a = np.asarray(angles, dtype=np.float64).ravel()
    valid = _valid_returns(R, np.broadcast_to(np.asarray(max_range, np.float64).reshape(-1), (len(R),)))
    valid &= np.where(np.isfinite(R), R, np.inf) < max_distance
    out = np.zeros((len(R), bins))
    for i in range(len(R)):
        idx = np.flatnonzero(valid[i])[::every]
        if len(idx) < 2:
            continue
        pts = np.stack([R[i, idx] * np.cos(a[idx]), R[i, idx] * np.sin(a[idx])], axis=1)
        iu = np.triu_indices(len(pts), k=1)
        dist = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2))[iu]
        h, _ = np.histogram(dist, bins=bins, range=(0.0, max_distance))
        if h.sum():
            out[i] = h / h.sum()
    return out


def d2_scores(ref_d2, work_d2) -> np.ndarray:
    """−L1 distance between D2 shape distributions (n_q × n_p)."""
    return _l1_scores(ref_d2, work_d2)


# --------------------------------------------------------------------------- SeqSLAM


def seqslam_scores(difference, *, length: int = SEQ_LENGTH, velocities=SEQ_VELOCITIES, order=None) -> np.ndarray:
    """SeqSLAM's sequence search over a difference matrix (n_q × n_p, lower = more alike).

    For working view T (in ``order``, default the given order) and candidate place j, a line
    of velocity v visits place round(j − v·k) at view T − k, k = 0 … length−1; its score is the
    mean difference over the (view, place) cells it has inside the matrix, and the place's
    score is −(the lowest line score over ``velocities``).  Returns scores, higher = better.
    """
    D = np.asarray(difference, dtype=np.float64)
    if D.ndim != 2:
        raise DataError(f"the difference matrix must be 2-D, not shape {D.shape}", hint="queries × places")
    n_q, n_p = D.shape
    order = np.arange(n_q) if order is None else np.asarray(order, dtype=np.int64)
    out = np.zeros((n_q, n_p))
    if n_p == 0:
        return out
    v = np.asarray(velocities, dtype=np.float64)
    j = np.arange(n_p)
    for pos, T in enumerate(order):
        m = min(int(length), pos + 1)
        views = order[pos - np.arange(m)]  # T, T-1, ...
        places = j[None, :, None] - np.rint(v[:, None, None] * np.arange(m)[None, None, :]).astype(np.int64)
        inside = places >= 0  # (n_v, n_p, m)
        vals = D[views[None, None, :], np.where(inside, places, 0)]
        mean = np.where(inside, vals, 0.0).sum(axis=2) / np.maximum(inside.sum(axis=2), 1)
        out[T] = -mean.min(axis=0)
    return out


# --------------------------------------------------------------------------- which peers


def applicable_peers(has_camera: bool, has_descriptors: bool, has_laser: bool, ordered: bool) -> list[str]:
    """Every peer the run's data allows: image peers with a camera, laser peers with a laser,
    SeqSLAM on time-ordered data with at least one single-view peer."""
    out = []
    if has_camera:
        out.append("sad")
        if has_descriptors:
            out.append("bow")
    if has_laser:
        out += list(LASER_PEERS)
    if ordered and out:
        out.append("seqslam")
    return out


def check_peers(names, available: list[str]) -> list[str]:
    """``evaluate.peers`` checked against the peers this run's data allows (null = all of them)."""
    if names is None:
        return list(available)
    if isinstance(names, str) or not isinstance(names, (list, tuple)):
        raise ConfigError(
            f"evaluate.peers must be null or a list, not {names!r}",
            path="config",
            hint=f"e.g. {setting('evaluate.peers', '[' + ', '.join(available or PEERS) + ']')}",
        )
    out = []
    for n in names:
        if n not in PEERS:
            raise ConfigError(
                f"evaluate.peers names {n!r}, which is not a peer",
                path="config",
                hint=f"choose from {', '.join(PEERS)}",
            )
        if n not in available:
            raise ConfigError(
                f"evaluate.peers names {n!r}, which this run's data does not allow",
                path="config",
                hint=f"this run allows: {', '.join(available) or 'none'}",
            )
        if n not in out:
            out.append(n)
    if "seqslam" in out and len(out) == 1:
        out = [p for p in available if p != "seqslam"] + out  # SeqSLAM searches a single-view peer's matrix
    return out


# --------------------------------------------------------------------------- data


def load_peer_data(features_path, *, progress: bool = False, dataset_cfg: dict | None = None) -> dict:
    """What the peers read, per role: ``{"reference": {...}, "working": {...}}``.

    From ``features.h5``: the camera frames' files (``stages.extract`` records them), whether
    each was read, the SIFT descriptors, the laser ranges, bearings, maximum ranges and the
    stored range histogram.  The frames themselves are read from disk here (grey, as the
    extract stage reads them) and reduced to SAD thumbnails.  Frames that are no files (images
    inside a ROS bag) are read again through the dataset (``dataset_cfg``: the run's config).
    """
    from bmmplace import schema
    from bmmplace.features.vision import read_gray

    out = {}
    sources = {}  # per role, the config that read its frames (a map's own, for a linked reference)
    with schema.open_artifact(Path(features_path), "features") as f:
        for role in ("reference", "working"):
            g = f[role]
            if g.file.filename != f.filename and dataset_cfg is not None:
                import json

                rec = json.loads(g.file.attrs.get("config_json", "{}"))
                dataset = {**dataset_cfg["dataset"], **rec.get("dataset", {})}
                sources[role] = {"dataset": dataset, "extract": rec.get("extract", dataset_cfg["extract"])}
            d = {"n": len(schema.read_strings(g, "ids")), "cameras": {}, "laser": None}
            d["rendered_from"] = g["rendered_from"][()] if "rendered_from" in g else None
            if "camera" in g:
                for name in sorted(g["camera"]):
                    c = g["camera"][name]
                    d["cameras"][name] = {
                        "files": schema.read_strings(c, "files"),
                        "ok": c["ok"][()],
                        "descriptors": schema.read_ragged(c, "descriptors"),
                    }
            if "laser" in g:
                lg = g["laser"]
                d["laser"] = {
                    "ranges": lg["ranges"][()],
                    "angles": lg["angles"][()],
                    "max_range": lg["max_range"][()],
                    "range_hist": lg["features"]["range_hist"][()] if "range_hist" in lg["features"] else None,
                }
            out[role] = d
    frames = None
    if dataset_cfg is not None and any(
        not Path(p).is_file()
        for d in out.values()
        for c in d["cameras"].values()
        for p, ok in zip(c["files"], c["ok"])
        if ok
    ):
        from bmmplace.errors import DataError
        from bmmplace.io.datasets import load_dataset

        frames = {}
        whole = load_dataset(dataset_cfg) if not sources else None  # one read of both roles
        for role, d in out.items():
            data = whole if whole is not None else load_dataset(sources.get(role, dataset_cfg), roles=(role,))
            cameras = getattr(data, role).cameras
            if any(len(cameras.get(n, ())) != len(c["files"]) for n, c in d["cameras"].items()):
                raise DataError(
                    f"the {role} frames inside a bag are no longer where the run read them (a grown map)",
                    path=features_path,
                    hint=f"leave the image peers out, e.g. {setting('evaluate.peers', '[scancontext, d2]')}",
                )
            frames[role] = cameras
    for role, d in out.items():
        for name, cam in d["cameras"].items():
            if frames is not None:
                cam["files"] = frames[role][name]
            thumbs = np.zeros((len(cam["files"]), SAD_SIZE[0] * SAD_SIZE[1]))
            cache: dict[str, np.ndarray] = {}
            for i, p in enumerate(tqdm(cam["files"], disable=not progress, desc=f"peers: {role} {name}", unit="frame")):
                if not bool(cam["ok"][i]):
                    continue  # an unreadable frame (on_bad_input: skip): no thumbnail
                k = getattr(p, "name", p)
                if k not in cache:
                    cache[k] = sad_thumbnail(read_gray(p)[0])
                thumbs[i] = cache[k]
            cam["thumbnails"] = thumbs
    return out


def _peer(name: str, ref: dict, work: dict, seed: int) -> np.ndarray:
    """Scores of one single-view peer; several cameras are averaged."""
    if name in IMAGE_PEERS:
        per_cam = []
        for cam in ref["cameras"]:
            r, w = ref["cameras"][cam], work["cameras"][cam]
            if name == "sad":
                per_cam.append(sad_scores(r["thumbnails"], w["thumbnails"]))
            else:
                per_cam.append(bow_scores(r["descriptors"], w["descriptors"], seed=seed))
        return np.mean(per_cam, axis=0)
    rl, wl = ref["laser"], work["laser"]
    if name == "range-hist":
        if rl["range_hist"] is None:
            raise DataError(
                "features.h5 has no range histogram (laser/features/range_hist)",
                hint=rerun("extract"),
            )
        return range_hist_scores(rl["range_hist"], wl["range_hist"])
    if name == "d2":
        return d2_scores(
            d2_histogram(rl["ranges"], rl["angles"], rl["max_range"]),
            d2_histogram(wl["ranges"], wl["angles"], wl["max_range"]),
        )
    if name == "scancontext":
        return scancontext_scores(
            scan_context(rl["ranges"], rl["angles"], rl["max_range"]),
            scan_context(wl["ranges"], wl["angles"], wl["max_range"]),
        )
    raise ValueError(f"not a single-view peer: {name!r}")


def scanned_views(ref: dict) -> tuple[dict, np.ndarray | None]:
    """The reference as it was scanned, and the column of its scores each place takes.

    A peer works on the raw data, so it never sees the reference views bmmplace renders
    (``features.render``): it scores the scanned views, and each rendered place takes its source
    view's score (a tie that ranks the source first).  ``(ref, None)`` when nothing was rendered.
    """
    rf = ref.get("rendered_from")
    if rf is None or not (np.asarray(rf) >= 0).any():
        return ref, None
    rf = np.asarray(rf, dtype=np.int64)
    scanned = np.flatnonzero(rf < 0)
    column = np.full(len(rf), -1, np.int64)
    column[scanned] = np.arange(len(scanned))
    columns = np.where(rf < 0, column, column[np.maximum(rf, 0)])
    # Views with a camera are never rendered (``stages.extract.with_rendered``): only the laser.
    out = {**ref, "n": len(scanned), "rendered_from": None}
    if ref["laser"] is not None:
        las = dict(ref["laser"])
        for key in ("ranges", "max_range", "range_hist"):
            if las.get(key) is not None:
                las[key] = np.asarray(las[key])[scanned]
        out["laser"] = las
    return out, columns


def best_peer(results: dict) -> str | None:
    """The single-view peer of highest recall@1 (then AUC-PR) among ``{name: metrics}``.

    SeqSLAM searches this peer's matrix: the strongest front end the data allows, chosen on
    the run's own ground truth — the most demanding peer to compare bmmplace's sequence
    prior against.
    """
    single = [(n, m) for n, m in results.items() if n not in SEQUENCE_PEERS and m.get("recall_at_1") is not None]
    if not single:
        return None
    return max(single, key=lambda nm: (nm[1]["recall_at_1"], nm[1].get("auc_pr") or 0.0))[0]


def compute_peers(
    data: dict, names: list[str], truth, *, radius_m=None, ks=(1, 5, 10), seed: int = 0, progress: bool = False
) -> dict:
    """``{name: {"metrics", "curve", "scores", "seconds"}}`` for every peer in ``names``.

    ``data``: ``load_peer_data``'s dict; ``truth``: the run's (n_q × n_p) ground truth.
    ``seqslam`` (if named) runs last, on the best single-view peer's scores (``best_peer``);
    its metrics carry ``front_end``.
    """
    import time

    from bmmplace.evaluation.metrics import evaluate_scores

    ref, work = data["reference"], data["working"]
    ref, columns = scanned_views(ref)
    out: dict = {}
    scanned: dict = {}  # each peer's scores over the scanned reference views
    for name in tqdm([n for n in names if n not in SEQUENCE_PEERS], disable=not progress, desc="peers", unit="peer"):
        t0 = time.perf_counter()
        scanned[name] = _peer(name, ref, work, seed)
        s = scanned[name] if columns is None else scanned[name][:, columns]
        m, c = evaluate_scores(s, truth, radius_m=radius_m, ks=ks, return_curve=True)
        out[name] = {"metrics": m, "curve": c, "scores": s, "seconds": time.perf_counter() - t0}
        log.info("peer %-11s recall@1 %s (%.1f s)", name, _fmt(m.get("recall_at_1")), out[name]["seconds"])
    if "seqslam" in names:
        front = best_peer({n: r["metrics"] for n, r in out.items()})
        if front is not None:
            t0 = time.perf_counter()
            # SeqSLAM's lines run along the scanned reference (velocities in scanned views per view).
            s = seqslam_scores(-scanned[front])
            s = s if columns is None else s[:, columns]
            m, c = evaluate_scores(s, truth, radius_m=radius_m, ks=ks, return_curve=True)
            m["front_end"] = front
            out["seqslam"] = {"metrics": m, "curve": c, "scores": s, "seconds": time.perf_counter() - t0}
            log.info(
                "peer seqslam     recall@1 %s on %s (%.1f s)",
                _fmt(m.get("recall_at_1")),
                front,
                out["seqslam"]["seconds"],
            )
    return out


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


# --------------------------------------------------------------------------- the evaluate stage's peers

PEERS_FILE = "peers.h5"
# Part of peers.h5's cache key: raise it when a peer's scores change, so old caches are redone.
PEERS_VERSION = 3


def summary(metrics: dict) -> dict:
    """The figures ``metrics.json`` keeps per peer under ``baselines``."""
    out = {k: metrics.get(k) for k in ("recall_at_1", "recall_at_5", "auc_pr", "recall_at_100_precision")}
    if "front_end" in metrics:
        out["front_end"] = metrics["front_end"]
    return out


def run_peers(
    run_dir, features_path, cfg: dict, truth, *, ordered: bool, radius_m=None, ks=(1, 5, 10), progress: bool = False
) -> dict:
    """The peers of ``evaluate.peers`` on a run, cached in ``RUN_DIR/peers.h5``.

    Returns ``{name: {"metrics", "curve", "best_place", "confidence", "seconds"}}``.  The cache
    is keyed by the features artifact's key, the peers, the ground truth and the scoring
    settings, so a run that only changes the model or the prior does not recompute them.
    """
    import hashlib
    import json

    from bmmplace import schema
    from bmmplace.config import canonical_json, sha256_text

    run_dir, features_path = Path(run_dir), Path(features_path)
    with schema.open_artifact(features_path, "features") as f:
        roles = [f[r] for r in ("reference", "working")]
        has_cam = all("camera" in g and len(g["camera"]) for g in roles)
        # BoW needs reference descriptors to build its vocabulary.
        has_desc = (
            has_cam and sum(int(roles[0]["camera"][c]["descriptors"]["data"].shape[0]) for c in roles[0]["camera"]) > 0
        )
        has_laser = all("laser" in g for g in roles)
        feat_key = str(f.attrs.get("cache_key", ""))
    names = check_peers(cfg["evaluate"]["peers"], applicable_peers(has_cam, has_desc, has_laser, ordered))
    if not names:
        return {}
    t = np.ascontiguousarray(np.asarray(truth, dtype=bool))
    key = sha256_text(
        canonical_json(
            {
                "features": feat_key,
                "peers": names,
                "seed": cfg["seed"],
                "truth": hashlib.sha256(np.packbits(t).tobytes()).hexdigest() + str(t.shape),
                "radius_m": radius_m,
                "ks": list(ks),
                "peers_version": PEERS_VERSION,
                "version": __import__("bmmplace").__version__,
            }
        )
    )
    cached = schema.read_checkpoint(run_dir / PEERS_FILE)
    if cached is not None and len(cached.get("cache_key", [])) and str(cached["cache_key"][0]) == key:
        log.info("peers: %s from %s", ", ".join(names), run_dir / PEERS_FILE)
        out = {}
        for i, name in enumerate(str(n) for n in cached["names"]):
            out[name] = {
                "metrics": json.loads(str(cached["metrics_json"][i])),
                "curve": {"recall": cached[f"pr_{i:03d}_recall"], "precision": cached[f"pr_{i:03d}_precision"]},
                "best_place": cached["best_place"][i],
                "confidence": cached["confidence"][i],
                "seconds": float(cached["seconds"][i]),
            }
        return out
    data = load_peer_data(features_path, progress=progress, dataset_cfg=cfg)
    res = compute_peers(data, names, t, radius_m=radius_m, ks=ks, seed=int(cfg["seed"]), progress=progress)
    out = {}
    for name, r in res.items():
        s = r["scores"]
        best = np.argmax(np.where(np.isnan(s), -np.inf, s), axis=1) if s.shape[1] else np.full(len(s), -1)
        conf = s.max(axis=1) if s.shape[1] else np.zeros(len(s))
        out[name] = {
            "metrics": r["metrics"],
            "curve": r["curve"],
            "best_place": best.astype(np.int64),
            "confidence": conf.astype(np.float64),
            "seconds": r["seconds"],
        }
    arrays = {
        "cache_key": np.asarray([key], dtype=object),
        "names": np.asarray(list(out), dtype=object),
        "metrics_json": np.asarray([json.dumps(r["metrics"]) for r in out.values()], dtype=object),
        "best_place": np.asarray([r["best_place"] for r in out.values()], dtype=np.int64).reshape(len(out), -1),
        "confidence": np.asarray([r["confidence"] for r in out.values()], dtype=np.float64).reshape(len(out), -1),
        "seconds": np.asarray([r["seconds"] for r in out.values()], dtype=np.float64),
    }
    for i, r in enumerate(out.values()):
        arrays[f"pr_{i:03d}_recall"] = np.asarray(r["curve"]["recall"], dtype=np.float64)
        arrays[f"pr_{i:03d}_precision"] = np.asarray(r["curve"]["precision"], dtype=np.float64)
    schema.write_checkpoint(run_dir / PEERS_FILE, arrays)
    return out


def read_peers(run_dir) -> dict | None:
    """``peers.h5`` of a run: ``{"names", "curves": [{"recall", "precision"}], ...}``, or None."""
    from bmmplace import schema

    arrays = schema.read_checkpoint(Path(run_dir) / PEERS_FILE)
    if arrays is None or "names" not in arrays:
        return None
    arrays["curves"] = [
        {"recall": arrays[f"pr_{i:03d}_recall"], "precision": arrays[f"pr_{i:03d}_precision"]}
        for i in range(len(arrays["names"]))
    ]
    return arrays
