"""Camera features: listing and reading image frames, SIFT extraction, and PCA of descriptors.

This module owns the camera side of the ``extract`` stage (Section II of the paper): each
camera is its own stream (a folder of frames, in file-name order) whose frames become SIFT
keypoints and descriptors.  The feature database that turns descriptors into presence bits
(Algorithm 1) lives in :mod:`bmmplace.features.featuredb`; the optional PCA projection (used before the
database when ``binarise.vision.pca_dim`` is set) lives here because it is a property of the
descriptors, not of the database.

Frames are image files, or :class:`EncodedFrame` objects holding the bytes of an encoded image
in memory (frames read from a ROS bag): both are decoded by the same ``read_gray``, so a frame
gives the same features whether it comes from a file or from memory.  ``None`` in a camera
stream stands for a view without a frame (no message within the sync tolerance): it gets no
features and ``ok`` False, and is not listed as skipped.

Bad input: an unreadable or truncated image is a ``DataError`` naming the file unless
``on_bad_input="skip"``; then the frame is logged, listed in ``SiftResult.skipped`` and kept
as an empty view (``ok`` False) so frame indices stay aligned with the folder listing.  An
image in which SIFT finds no keypoint is a valid frame with no features.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bmmplace.config import Config, choices
from bmmplace.errors import ConfigError, DataError, setting

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")

# Columns of SiftResult.keypoints.
KEYPOINT_COLUMNS = ("x", "y", "size", "angle", "response", "octave")
DESCRIPTOR_DIM = 128
_HOG_BINS = 9  # unsigned orientation bins of a HOG cell (Dalal & Triggs)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND"
_JPEG_SOI = b"\xff\xd8"
_JPEG_EOI = b"\xff\xd9"


@dataclass(frozen=True)
class EncodedFrame:
    """One frame held in memory as the bytes of an image file (JPEG, PNG, …).

    ``name`` says where it came from (e.g. ``run.bag:/camera1/image_raw@12.500000``) and is what
    messages and ``features.h5`` show in place of a file path; ``suffix`` is the file type the
    bytes would have on disk (``.jpg``, ``.png``), used like a file's for the truncation check.
    """

    name: str
    data: bytes
    suffix: str = ".png"

    def __str__(self) -> str:
        return self.name


def list_images(folder) -> list[Path]:
    """Image files directly inside ``folder`` (not in subfolders), sorted by file name.

    Only names ending in one of ``IMAGE_EXTENSIONS`` (any case) count; hidden files are
    ignored.  A missing folder, a file given instead of a folder, or a folder without any
    image is a ``DataError`` naming the folder.
    """
    folder = Path(folder)
    if not folder.exists():
        raise DataError("image folder does not exist", path=folder, hint="check dataset.reference / dataset.working")
    if not folder.is_dir():
        raise DataError(
            "expected a folder of images, found a file", path=folder, hint="give the folder that holds the frames"
        )
    paths = sorted(
        (
            p
            for p in folder.iterdir()
            if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS
        ),
        key=lambda p: p.name,
    )
    if not paths:
        raise DataError(
            "no images in folder", path=folder, hint=f"expected files ending in {', '.join(IMAGE_EXTENSIONS)}"
        )
    return paths


@dataclass
class SiftResult:
    """SIFT features of one camera stream, one entry per input path (in input order)."""

    keypoints: list[np.ndarray]  # per frame (k, 6) float32: x, y, size, angle, response, octave
    descriptors: list[np.ndarray]  # per frame (k, 128) float32 (uint8 values)
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (path, reason) skipped frames
    ok: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # False where skipped
    whole: np.ndarray | None = None  # (n_frames, d) float32 whole-image descriptors (zeros where skipped), or None

    @property
    def n_features(self) -> np.ndarray:
        """Number of keypoints per frame."""
        return np.array([len(d) for d in self.descriptors], dtype=np.int64)


def _truncation(data: bytes, suffix: str) -> str | None:
    """Why an encoded PNG/JPEG is visibly incomplete, or None.

    OpenCV decodes a truncated JPEG without an error (it pads the missing rows with grey and
    prints a warning) and some truncated PNGs likewise, so completeness is checked here on the
    bytes: a PNG must end with its IEND chunk and a JPEG with an EOI marker.
    """
    if data.startswith(_PNG_SIGNATURE):
        # IEND is the last chunk: 4 length bytes, "IEND", 4 CRC bytes.
        if _PNG_IEND not in data[-32:]:
            return "truncated PNG (no IEND chunk at the end)"
    elif data.startswith(_JPEG_SOI):
        # Some writers append padding after EOI; accept EOI within the last few bytes.
        if _JPEG_EOI not in data[-64:]:
            return "truncated JPEG (no end-of-image marker)"
    elif suffix in (".png", ".jpg", ".jpeg"):
        return f"not a {suffix[1:].upper()} file (wrong signature)"
    return None


def read_gray(path, resize_max_side: int | None = None) -> tuple[np.ndarray, float]:
    """Read one frame (a file path or an :class:`EncodedFrame`) as an 8-bit grayscale image;
    returns (image, scale applied).

    Raises ``DataError`` naming the file when it cannot be read or decoded, or is truncated.
    ``resize_max_side`` shrinks (never enlarges) the image so its longer side is at most that
    many pixels; the returned scale is new size / original size (1.0 when unchanged).
    """
    if isinstance(path, EncodedFrame):
        data = path.data
    else:
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as err:
            raise DataError(
                f"cannot read image: {err.strerror or err}", path=path, hint="check the file exists and is readable"
            ) from err
    if not data:
        raise DataError("empty image file", path=path, hint="remove it or re-export the frame")
    reason = _truncation(data, path.suffix.lower())
    if reason is not None:
        raise DataError(reason, path=path, hint="re-export the frame, or set dataset.on_bad_input: skip")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if image is None or image.size == 0:
        raise DataError("cannot decode image", path=path, hint="re-export the frame, or set dataset.on_bad_input: skip")
    scale = 1.0
    if resize_max_side:
        side = max(image.shape[:2])
        if side > resize_max_side:
            scale = resize_max_side / side
            size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return image, scale


def whole_image_descriptor(image: np.ndarray, width: int, height: int, cell: int) -> np.ndarray:
    """HOG of the whole frame shrunk to ``width`` × ``height`` (Dalal & Triggs 2005), float32.

    Why a whole-image descriptor at all: SIFT needs keypoints, and a 64×32 frame has almost
    none (findings §3: 0.7 bits per working view on ``nordland-a``), so the camera would say
    nothing there.  Gradient orientations pooled over a coarse grid are what a downsampled
    image still holds, and they survive the lighting and season changes that defeat raw
    intensities (the SAD peer).  Cells of ``cell`` pixels hold 9 unsigned orientation bins
    (magnitude-weighted, split linearly between the two nearest bins); every 2 × 2 cells form a
    block, L2-normalised, clipped at 0.2 and normalised again (L2-Hys), blocks overlapping by
    one cell.  The thumbnail is made with area averaging, so any frame size gives the same grid.
    """
    t = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA).astype(np.float32)
    gx = cv2.Sobel(t, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(t, cv2.CV_32F, 0, 1, ksize=1)
    cy, cx = height // cell, width // cell
    h, w = cy * cell, cx * cell
    mag = np.hypot(gx, gy)[:h, :w].ravel()
    ang = ((np.arctan2(gy, gx) % np.pi) / np.pi * _HOG_BINS)[:h, :w].ravel()
    b0 = np.floor(ang).astype(np.int64)
    frac = ang - b0
    b0 %= _HOG_BINS
    b1 = (b0 + 1) % _HOG_BINS
    yy, xx = np.mgrid[0:h, 0:w]
    cell_id = ((yy // cell) * cx + (xx // cell)).ravel() * _HOG_BINS
    hist = (
        np.bincount(cell_id + b0, weights=mag * (1 - frac), minlength=cy * cx * _HOG_BINS)
        + np.bincount(cell_id + b1, weights=mag * frac, minlength=cy * cx * _HOG_BINS)
    ).reshape(cy, cx, _HOG_BINS)
    blocks = np.concatenate([hist[:-1, :-1], hist[:-1, 1:], hist[1:, :-1], hist[1:, 1:]], axis=2)
    blocks = blocks.reshape(-1, 4 * _HOG_BINS)
    blocks /= np.sqrt((blocks**2).sum(axis=1, keepdims=True) + 1e-6)
    np.minimum(blocks, 0.2, out=blocks)
    blocks /= np.sqrt((blocks**2).sum(axis=1, keepdims=True) + 1e-6)
    return blocks.ravel().astype(np.float32)


def whole_image_dim(width: int, height: int, cell: int) -> int:
    """Length of :func:`whole_image_descriptor`'s vector for these settings."""
    return max(height // cell - 1, 0) * max(width // cell - 1, 0) * 4 * _HOG_BINS


def _whole_settings(cfg: dict) -> tuple[int, int, int] | None:
    w = cfg["whole_image"]
    if not w["enabled"]:
        return None
    width, height, cell = int(w["width"]), int(w["height"]), int(w["cell"])
    if cell < 2 or width < 2 * cell or height < 2 * cell:
        raise ConfigError(
            f"extract.vision.whole_image needs width and height of at least two cells, "
            f"not {width}x{height} with cell {cell}",
            hint="e.g. width 64, height 48, cell 8",
        )
    return width, height, cell


def make_sift(cfg: dict):
    """An OpenCV SIFT detector from the ``extract.vision`` section."""
    n = cfg["n_features"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(
            f"extract.vision.n_features must be a positive integer, not {n!r}",
            hint=f"e.g. {setting('extract.vision.n_features', 200)}",
        )
    side = cfg["resize_max_side"]
    if side is not None and (isinstance(side, bool) or not isinstance(side, int) or side < 16):
        raise ConfigError(
            f"extract.vision.resize_max_side must be null or an integer >= 16, not {side!r}",
            hint=f"e.g. {setting('extract.vision.resize_max_side', 640)}",
        )
    return cv2.SIFT_create(
        nfeatures=n,
        contrastThreshold=float(cfg["contrast_threshold"]),
        edgeThreshold=float(cfg["edge_threshold"]),
        sigma=float(cfg["sigma"]),
    )


def _keypoint_array(kps, scale: float) -> np.ndarray:
    out = np.empty((len(kps), 6), np.float32)
    for i, kp in enumerate(kps):
        out[i] = (kp.pt[0], kp.pt[1], kp.size, kp.angle, kp.response, kp.octave)
    if scale != 1.0 and len(out):
        # Back to the pixel coordinates of the original image.
        out[:, :3] /= scale
    return out


def extract_sift(
    paths, cfg: dict, *, on_bad_input: str = Config().dataset.on_bad_input, progress: bool = False
) -> SiftResult:
    """SIFT keypoints and descriptors of each frame in ``paths``, in order.

    ``cfg`` is the ``extract.vision`` section: ``n_features`` (keypoints kept per frame, the
    strongest by response), ``resize_max_side``, ``contrast_threshold``, ``edge_threshold``,
    ``sigma``.  Frames are read as grayscale.  Keypoint coordinates and sizes are in pixels of
    the original image even when it was resized; ``octave`` is OpenCV's packed
    ``KeyPoint.octave`` integer (octave | layer << 8 | sub-scale << 16; exact in float32).
    Descriptors are OpenCV's 128-d SIFT vectors (values 0–255) as float32.

    OpenCV may return a few more than ``nfeatures`` keypoints (ties in response, or one
    keypoint with two orientations); the strongest ``n_features`` are kept so every frame is
    bounded as configured.
    """
    if on_bad_input not in choices("dataset.on_bad_input"):
        raise ConfigError(
            f"on_bad_input must be fail or skip, not {on_bad_input!r}",
            hint=f"e.g. {setting('dataset.on_bad_input', 'skip')}",
        )
    paths = [p if p is None or isinstance(p, EncodedFrame) else Path(p) for p in paths]
    sift = make_sift(cfg)
    n_max = cfg["n_features"]
    side = cfg["resize_max_side"]
    up = cfg.get("upsample_below")
    keypoints, descriptors, skipped = [], [], []
    ok = np.ones(len(paths), bool)
    empty_k = np.zeros((0, 6), np.float32)
    empty_d = np.zeros((0, DESCRIPTOR_DIM), np.float32)
    whole_cfg = _whole_settings(cfg)
    whole = None if whole_cfg is None else np.zeros((len(paths), whole_image_dim(*whole_cfg)), np.float32)
    for i, path in enumerate(tqdm(paths, desc="sift", unit="img", disable=not progress)):
        if path is None:  # no frame for this view: no features, not a bad input
            ok[i] = False
            keypoints.append(empty_k)
            descriptors.append(empty_d)
            continue
        try:
            image, scale = read_gray(path, side)
        except DataError as err:
            if on_bad_input == "fail":
                raise
            log.warning("skipping frame %d: %s", i, err)
            skipped.append((str(path), err.message))
            ok[i] = False
            keypoints.append(empty_k)
            descriptors.append(empty_d)
            continue
        if whole is not None:
            whole[i] = whole_image_descriptor(image, *whole_cfg)
        if up is not None and max(image.shape[:2]) < up:
            # Small frames: SIFT on the doubled image (Lowe 2004, Sec. 3.3); keypoints are
            # reported in the original image's pixels.
            kps, desc = sift.detectAndCompute(cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR), None)
            kp_scale = 2.0 * scale
        else:
            kps, desc = sift.detectAndCompute(image, None)
            kp_scale = scale
        if desc is None or not kps:
            keypoints.append(empty_k)
            descriptors.append(empty_d)
            continue
        if len(kps) > n_max:
            keep = np.argsort([-kp.response for kp in kps], kind="stable")[:n_max]
            keep.sort()
            kps = [kps[j] for j in keep]
            desc = desc[keep]
        keypoints.append(_keypoint_array(kps, kp_scale))
        descriptors.append(np.ascontiguousarray(desc, dtype=np.float32))
    if skipped:
        log.warning("%d of %d frames skipped as unreadable", len(skipped), len(paths))
    return SiftResult(keypoints=keypoints, descriptors=descriptors, skipped=skipped, ok=ok, whole=whole)


@dataclass
class PCA:
    """A PCA projection fitted on reference descriptors: ``(x - mean) @ components.T``.

    The projection is orthogonal, so projected L2 distances never exceed the original ones
    and equal them up to the discarded variance; ``variance_kept`` says how much was kept.
    """

    mean: np.ndarray  # (d,)
    components: np.ndarray  # (k, d), rows orthonormal, by decreasing variance
    variance_kept: float  # share of the total variance the k components carry

    def transform(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        if x.shape[0] == 0:
            return np.zeros((0, self.components.shape[0]), np.float64)
        return (x - self.mean) @ self.components.T

    @classmethod
    def fit(cls, x: np.ndarray, n_components: int, *, seed: int = 0, max_samples: int = 200_000) -> PCA:
        """Fit on the rows of ``x``; more than ``max_samples`` rows are subsampled (seeded)."""
        x = np.asarray(x, np.float64)
        d = x.shape[1] if x.ndim == 2 else 0
        if isinstance(n_components, bool) or not isinstance(n_components, int) or not 1 <= n_components <= d:
            raise ConfigError(
                f"pca_dim must be an integer between 1 and the descriptor dimension {d}, not {n_components!r}",
                hint="e.g. pca_dim: 32, or null",
            )
        if x.shape[0] < 2:
            raise DataError(
                "too few reference descriptors to fit PCA", hint="set pca_dim: null or give a longer reference sequence"
            )
        if x.shape[0] > max_samples:
            rng = np.random.default_rng(seed)
            x = x[np.sort(rng.choice(x.shape[0], max_samples, replace=False))]
        mean = x.mean(axis=0)
        cov = np.cov(x - mean, rowvar=False)
        values, vectors = np.linalg.eigh(np.atleast_2d(cov))
        order = np.argsort(values)[::-1]
        values, vectors = values[order], vectors[:, order]
        # Fix the sign of each axis so the same data always give the same components.
        signs = np.sign(vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])])
        vectors = vectors * np.where(signs == 0, 1.0, signs)
        total = float(values.clip(min=0).sum())
        kept = float(values[:n_components].clip(min=0).sum() / total) if total > 0 else 1.0
        return cls(mean=mean, components=np.ascontiguousarray(vectors[:, :n_components].T), variance_kept=kept)


def whole_image_bits(
    ref: np.ndarray, work: np.ndarray, ref_ok: np.ndarray, work_ok: np.ndarray, cfg: dict
) -> tuple[np.ndarray, np.ndarray, list[str], dict]:
    """The ``<camera>/whole`` block: uniform thermometer bits of z-scored HOG values.

    Each descriptor dimension is z-scored with the mean and spread of the reference frames
    (stored as the block's database, so working frames are coded on the same scale), and gets
    one bit per threshold of ``levels`` equal steps over [−``z_max``, ``z_max``].  Uniform steps
    make the Hamming distance between two frames' bits their L1 distance in steps (as for the
    laser histograms, ``features.laser.uniform_ladder``), so the mixture's likelihood ranks
    places as a whole-image L1 match would.  Unreadable frames get no bits.
    """
    db, names = whole_image_scale(ref, ref_ok, cfg)
    return whole_image_code(ref, ref_ok, db), whole_image_code(work, work_ok, db), names, db


# HOG dimensions whose float64 mean and spread are taken at a time by ``whole_image_scale``.
SCALE_COLUMNS = 128


def whole_image_scale(ref, ref_ok: np.ndarray, cfg: dict) -> tuple[dict, list[str]]:
    """(the block's database: the reference's per-dimension mean and spread and the thresholds,
    its bit names) of ``whole_image_bits``; ``whole_image_code`` then codes any frames on it.

    ``ref``: an array, or a dataset of an open file (read here).  The float64 values are made
    ``SCALE_COLUMNS`` dimensions at a time, not for the whole reference at once: each
    dimension's mean and spread are its own column's reduction, the same numbers either way.
    """
    levels, z_max = cfg["levels"], cfg["z_max"]
    ref = np.asarray(ref)
    ok = np.asarray(ref_ok, bool)
    good = ref if ok.all() else ref[ok]
    n, d = len(good), ref.shape[1]
    mean, std = np.zeros(d), np.ones(d)
    if n:
        # No slice of a single column: numpy reduces an (n, 1) array along its rows pairwise,
        # but a column of a wider array in row order, which can differ in the last bit.
        step = max(2, SCALE_COLUMNS)
        bounds = [(a, min(d, a + step)) for a in range(0, d, step)]
        if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] == 1:
            bounds[-2:] = [(bounds[-2][0], d)]
        for a, b in bounds:
            cols = good[:, a:b].astype(np.float64)
            mean[a:b] = cols.mean(axis=0)
            std[a:b] = cols.std(axis=0)
    std = np.where(std > 1e-9, std, 1.0)
    thr = np.linspace(-z_max, z_max, levels) if levels > 1 else np.zeros(1)
    db = {"mean": mean, "std": std, "thresholds": thr}
    return db, [f"hog {d} z >= {t:g}" for d in range(ref.shape[1]) for t in thr]


def whole_image_code(x: np.ndarray, ok: np.ndarray, db: dict) -> np.ndarray:
    """The thermometer bits of whole-image descriptors ``x`` on a block's stored scale ``db``."""
    x = np.asarray(x, np.float64)
    mean, std, thr = (np.asarray(db[k], np.float64) for k in ("mean", "std", "thresholds"))
    z = (x - mean) / std
    bits = (z[:, :, None] >= thr[None, None, :]).reshape(len(x), x.shape[1] * len(thr))
    bits[~np.asarray(ok, bool)] = False
    return bits
