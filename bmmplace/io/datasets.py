"""Datasets: turn the ``dataset`` config section into a reference and a working sequence.

Four layouts (see the README):

``laser-log``      one CARMEN / g2o laser log, split in time: the first ``split`` fraction of
                   its scans is the reference, the rest the working sequence.  A view's id is the
                   scan's 0-based position among the log's scans.
``image-folders``  a reference folder and a working folder of images (files directly inside
                   each; subfolders ignored).  A view's id is its file name.
``sequences``      a reference and a working folder, each holding ``poses.csv``
                   (``view,timestamp,x,y,theta``), optionally ``laser.log`` and one subfolder of
                   images per camera (the folder name is the camera's name).  Each pose row is a
                   view; it takes the image and the scan nearest to it in time, if that is
                   within ``dataset.sync_tolerance_s`` (null: any distance).  A view with no frame
                   that close gets nothing from that sensor (no image: no SIFT; no scan: a scan of
                   invalid readings), is counted in the dataset's stats (``unsynced_<role>_<sensor>``,
                   stored in features.h5) and logged as a warning — rather than silently reusing
                   one frame for every view across a gap in a stream.
``rosbag``         a ROS1 ``.bag`` or ROS2 bag folder as reference and another as working, or
                   one bag split in time (``path`` and ``split``); read by ``io.rosbag``.

A log split in time gives the reference ``[0, split)`` and the working sequence
``[split, split_end)`` of its views (``split_end`` null: to the end).  ``roles`` says which of
the two a command needs: a map is built from the reference alone (``split`` may then be 1, the
whole log) and a nightly run against a map reads the working sequence alone (``split`` may be 0);
the folder of a role not needed is not read, and its sequence is empty.

Relative paths in a config file were resolved against its folder by ``config.load``; any
other relative path is taken relative to the current directory.  Nothing here writes files.
"""

from __future__ import annotations

import csv
import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bmmplace.errors import ConfigError, DataError, flag, setting

log = logging.getLogger(__name__)

SKIP_FLAG = flag("on-bad-input skip", "dataset.on_bad_input: skip")


@dataclass
class LaserData:
    ranges: np.ndarray  # float32 (n, beams)
    angles: np.ndarray  # float64 (beams,)
    max_range: np.ndarray  # float32 (n,)


@dataclass
class Sequence:
    """One traversal: views with optional poses, camera images and laser scans."""

    ids: list[str]
    poses: np.ndarray  # (n, 3), NaN when unknown
    timestamps: np.ndarray  # (n,), NaN when unknown
    cameras: dict[str, list] = field(default_factory=dict)  # frames: paths, EncodedFrames, or None (no frame in sync)
    laser: LaserData | None = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass
class Dataset:
    kind: str
    reference: Sequence
    working: Sequence
    input_files: list[Path]  # every raw file read (hashed for the cache key)
    loop_edges: list[tuple[str, str]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    stats: dict = field(default_factory=dict)


def file_sha256(path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while True:
            block = fh.read(chunk)
            if not block:
                break
            h.update(block)
    return h.hexdigest()


def _require(cfg: dict, key: str, example: str):
    value = cfg[key]
    if value in (None, ""):
        raise ConfigError(
            f"dataset.{key} is not set", path="config", hint=f"give it, e.g. {setting('dataset.' + key, example)}"
        )
    return value


def _existing(path_value, key: str, want_dir: bool) -> Path:
    p = Path(str(path_value)).expanduser()
    if not p.exists():
        raise ConfigError(f"dataset.{key} does not exist", path=p, hint=f"check the path given as dataset.{key}")
    if want_dir and not p.is_dir():
        raise ConfigError(f"dataset.{key} is not a folder", path=p, hint=f"give a folder as dataset.{key}")
    if not want_dir and not p.is_file():
        raise ConfigError(f"dataset.{key} is not a file", path=p, hint=f"give a file as dataset.{key}")
    return p


def _select(n: int, cfg: dict) -> np.ndarray:
    """Indices kept by ``max_views`` (first n) then ``stride``."""
    idx = np.arange(n)
    if cfg["max_views"] is not None:
        if cfg["max_views"] < 1:
            raise ConfigError(
                "dataset.max_views must be at least 1",
                path="config",
                hint=f"e.g. {setting('dataset.max_views', 200)}, or null for all",
            )
        idx = idx[: cfg["max_views"]]
    stride = cfg["stride"]
    if stride < 1:
        raise ConfigError(
            "dataset.stride must be at least 1", path="config", hint=f"e.g. {setting('dataset.stride', 2)}"
        )
    return idx[::stride]


ROLES = ("reference", "working")


def empty_sequence() -> Sequence:
    """The sequence of a role a command does not read (see ``roles`` in the module docstring)."""
    return Sequence(ids=[], poses=np.zeros((0, 3)), timestamps=np.zeros(0))


def load_dataset(cfg: dict, roles: tuple[str, ...] = ROLES) -> Dataset:
    """Read the dataset described by the config's ``dataset`` section (the sequences of ``roles``)."""
    d = dict(cfg["dataset"])
    d["_flaser_max_range"] = cfg["extract"]["laser"]["flaser_max_range"]
    d["_roles"] = tuple(roles)
    kind = d["kind"]
    if kind == "laser-log":
        return _load_laser_log(d)
    if kind == "image-folders":
        return _load_image_folders(d)
    if kind == "sequences":
        return _load_sequences(d)
    if kind == "rosbag":
        from bmmplace.io.rosbag import load_rosbag

        return load_rosbag(d)
    raise ConfigError(
        f"unknown dataset.kind {kind!r}", path="config", hint="use laser-log, image-folders, sequences or rosbag"
    )


# --------------------------------------------------------------------------- laser-log


def split_index(n: int, split: float, path, unit: str, hint: str) -> int:
    """How many of ``n`` views in time order form the reference when split at ``split``."""
    if not 0.0 < split < 1.0:
        raise ConfigError(
            f"dataset.split must be between 0 and 1 (exclusive), not {split}",
            path="config",
            hint=f"e.g. {setting('dataset.split', 0.5)}",
        )
    n_ref = int(round(split * n))
    if n_ref < 1 or n_ref >= n:
        raise DataError(f"{n} {unit} are too few to split at {split}", path=path, hint=hint)
    return n_ref


def split_range(n: int, d: dict, path, unit: str, hint: str) -> tuple[int, int]:
    """``(n_ref, n_end)``: views ``[0, n_ref)`` are the reference, ``[n_ref, n_end)`` the working part.

    ``dataset.split`` as ``split_index``, except that a reading of one role alone may take the
    whole log for it (``split`` 1 for the reference of a map, 0 for the working log of a night);
    ``dataset.split_end`` (null: the end) cuts the working part short, e.g. the middle third.
    """
    roles = d.get("_roles", ROLES)
    split, end = d["split"], d.get("split_end")
    if roles == ("reference",) and split == 1.0:
        n_ref = n
    elif roles == ("working",) and split == 0.0:
        n_ref = 0
    else:
        n_ref = split_index(n, split, path, unit, hint)
    if end is None:
        return n_ref, n
    if not split < end <= 1.0:
        raise ConfigError(
            f"dataset.split_end must lie above dataset.split ({split}) and at most 1, not {end}",
            path="config",
            hint=f"e.g. {setting('dataset.split_end', 'null')} (to the end of the log)",
        )
    n_end = int(round(end * n))
    if "working" in roles and n_end <= n_ref:
        raise DataError(f"{n} {unit} leave no working view between {split} and {end}", path=path, hint=hint)
    return n_ref, n_end


def _load_laser_log(d: dict) -> Dataset:
    from bmmplace.io.laserlog import read_laser_log

    path = _existing(_require(d, "path", "../shared/datasets/laser/intel-corrected.log.gz"), "path", False)
    logdata = read_laser_log(path, on_bad_input=d["on_bad_input"], flaser_max_range=d["_flaser_max_range"])
    n = len(logdata.ranges)
    keep = _select(n, d)
    n_ref, n_end = split_range(len(keep), d, path, "scans", "use a longer log or another dataset.split")
    ids = [str(i) for i in keep]

    def seq(sel: np.ndarray, id_list: list[str]) -> Sequence:
        # Consecutive scans (no stride) as a slice: the ranges are a view of the log's, not a
        # copy (the largest array of a long log).
        if len(sel) and np.all(np.diff(sel) == 1):
            sel = slice(int(sel[0]), int(sel[-1]) + 1)
        return Sequence(
            ids=id_list,
            poses=logdata.poses[sel].astype(np.float64),
            timestamps=logdata.timestamps[sel].astype(np.float64),
            laser=LaserData(ranges=logdata.ranges[sel], angles=logdata.angles, max_range=logdata.max_range[sel]),
        )

    ref = seq(keep[:n_ref], ids[:n_ref])
    work = seq(keep[n_ref:n_end], ids[n_ref:n_end])
    edges = [(str(a), str(b)) for a, b in np.asarray(logdata.loop_edges).reshape(-1, 2)]
    skipped = [f"{path}:{line}: {reason}" for line, reason in logdata.skipped]
    skipped += _check_scans(logdata, path, d["on_bad_input"])
    stats = {
        "n_scans": n,
        "n_invalid_readings": int(logdata.n_invalid),
        "n_no_return_readings": int(getattr(logdata, "n_no_return", 0)),
        "n_unordered_timestamps": int(getattr(logdata, "n_unordered_timestamps", 0)),
    }
    return Dataset("laser-log", ref, work, [path], edges, skipped, stats)


_CHECK_BLOCK = 4096  # scans checked at a time


def _check_scans(logdata, path: Path, on_bad: str) -> list[str]:
    """Scans with NaN/inf readings, or without a single valid return, under ``on_bad_input``.

    The reader counts such readings (they are invalid, not malformed lines).  A batch run must
    not silently turn them into features, so ``fail`` raises at the scan's line; ``skip`` keeps
    the scan with its invalid readings masked (the laser features use valid returns only) and
    lists it, so the run ends with exit code 3.  Zero and negative readings alone are not an
    error (some lasers write 0 for no return); they are counted as invalid.
    """
    ranges = np.asarray(logdata.ranges)
    if ranges.size == 0:
        return []
    max_range = np.asarray(logdata.max_range, dtype=np.float64)
    # In blocks of scans: the float64 copy and masks of a whole long log would be several times
    # the size of its ranges.
    n_nonfinite = np.zeros(len(ranges), np.int64)
    any_valid = np.zeros(len(ranges), bool)
    for a in range(0, len(ranges), _CHECK_BLOCK):
        R = np.asarray(ranges[a : a + _CHECK_BLOCK], dtype=np.float64)
        mr = max_range[a : a + _CHECK_BLOCK, None]
        finite = np.isfinite(R)
        valid = finite & (np.where(finite, R, 0.0) > 0) & (np.where(finite, R, np.inf) < mr)
        n_nonfinite[a : a + len(R)] = np.count_nonzero(~finite, axis=1)
        any_valid[a : a + len(R)] = valid.any(axis=1)
    out = []
    for i in np.flatnonzero((n_nonfinite > 0) | ~any_valid):
        line = int(logdata.line_numbers[i])
        if not any_valid[i]:
            what = f"scan {i} has no valid return (every reading is no-return, zero, negative, NaN or inf)"
        else:
            what = f"scan {i} has {int(n_nonfinite[i])} NaN/inf readings"
        if on_bad != "skip":
            raise DataError(
                what,
                path=path,
                line=line,
                hint=f"fix the log, or use {SKIP_FLAG} to keep the scan with those readings masked",
            )
        out.append(f"{path}:{line}: {what} (kept, invalid readings masked)")
    return out


# --------------------------------------------------------------------------- image-folders


def _load_image_folders(d: dict) -> Dataset:
    from bmmplace.features.vision import list_images

    roles = d.get("_roles", ROLES)
    seqs = []
    files: list[Path] = []
    for role in ROLES:
        if role not in roles:
            seqs.append(empty_sequence())
            continue
        folder = _existing(_require(d, role, "DIR"), role, True)
        images = list_images(folder)
        images = [images[i] for i in _select(len(images), d)]
        n = len(images)
        seqs.append(
            Sequence(
                ids=[p.name for p in images],
                poses=np.full((n, 3), np.nan),
                timestamps=np.full(n, np.nan),
                cameras={"camera1": images},
            )
        )
        files.extend(images)
    if d["ground_truth"]:
        files.append(_existing(d["ground_truth"], "ground_truth", False))
    return Dataset("image-folders", seqs[0], seqs[1], files)


# --------------------------------------------------------------------------- sequences


def _read_poses_csv(path: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    if not path.is_file():
        raise DataError(
            "poses.csv not found",
            path=path,
            hint="a sequences folder needs poses.csv with columns view,timestamp,x,y,theta",
        )
    ids, stamps, poses = [], [], []
    # Undecodable bytes become U+FFFD and then fail the header or number checks with a line.
    with open(path, newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        want = ["view", "timestamp", "x", "y", "theta"]
        if header is None or [h.strip() for h in header[:5]] != want:
            raise DataError(
                f"header must be {','.join(want)}", path=path, line=1, hint="see the sequences layout in the README"
            )
        for lineno, row in enumerate(reader, start=2):
            if not row or not "".join(row).strip():
                continue
            try:
                if len(row) < 5:
                    raise ValueError
                t, x, y, th = (float(v) for v in row[1:5])
            except ValueError:
                raise DataError(
                    "expected view,timestamp,x,y,theta with numbers",
                    path=path,
                    line=lineno,
                    hint="fix or remove the line",
                ) from None
            # Views are paired with images and scans by time, so time must not run backwards
            # here (unlike a laser log, where file order is the truth and this is a warning).
            if stamps and t < stamps[-1]:
                raise DataError(
                    f"timestamp {t:g} is earlier than the previous row's {stamps[-1]:g}",
                    path=path,
                    line=lineno,
                    hint="sort the rows by time; views are paired with images and scans by time",
                )
            ids.append(row[0].strip())
            stamps.append(t)
            poses.append((x, y, th))
    if not ids:
        raise DataError("no views", path=path, hint="poses.csv needs one row per view")
    if len(set(ids)) != len(ids):
        raise DataError("view ids are not unique", path=path, hint="give every row its own view id")
    return ids, np.asarray(poses, dtype=np.float64), np.asarray(stamps, dtype=np.float64)


def _image_time(path: Path) -> float:
    try:
        return float(path.stem)
    except ValueError:
        raise DataError(
            "image file name is not a timestamp",
            path=path,
            hint="name camera images by their time in seconds, e.g. 00012.500000.jpg",
        ) from None


def _nearest(times: np.ndarray, query: np.ndarray) -> np.ndarray:
    order = np.argsort(times, kind="stable")
    st = times[order]
    pos = np.clip(np.searchsorted(st, query), 1, len(st) - 1) if len(st) > 1 else np.zeros(len(query), int)
    if len(st) > 1:
        left = st[pos - 1]
        right = st[pos]
        pos = np.where(np.abs(query - left) <= np.abs(right - query), pos - 1, pos)
    return order[pos]


def _in_sync(times: np.ndarray, pick: np.ndarray, stamps: np.ndarray, tolerance) -> np.ndarray:
    """Views whose picked frame lies within ``tolerance`` seconds of the view (all when None)."""
    if tolerance is None:
        return np.ones(len(stamps), bool)
    return np.abs(times[pick] - stamps) <= tolerance


def _load_one_sequence(folder: Path, d: dict) -> tuple[Sequence, list[Path], list[str], dict]:
    from bmmplace.features.vision import IMAGE_EXTENSIONS
    from bmmplace.io.laserlog import read_laser_log

    ids, poses, stamps = _read_poses_csv(folder / "poses.csv")
    keep = _select(len(ids), d)
    ids = [ids[i] for i in keep]
    poses, stamps = poses[keep], stamps[keep]
    files = [folder / "poses.csv"]
    skipped: list[str] = []
    unsynced: dict[str, int] = {}
    tol = d["sync_tolerance_s"]
    cameras: dict[str, list[Path | None]] = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        images = sorted(p for p in sub.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS)
        if not images:
            continue
        times = np.array([_image_time(p) for p in images])
        pick = _nearest(times, stamps)
        ok = _in_sync(times, pick, stamps, tol)
        cameras[sub.name] = [images[i] if o else None for i, o in zip(pick, ok, strict=True)]
        unsynced[sub.name] = int((~ok).sum())
        files.extend(sorted({p for p in cameras[sub.name] if p is not None}))
    laser = None
    log_path = folder / "laser.log"
    if not log_path.exists() and (folder / "laser.log.gz").exists():
        log_path = folder / "laser.log.gz"
    if log_path.exists():
        logdata = read_laser_log(log_path, on_bad_input=d["on_bad_input"], flaser_max_range=d["_flaser_max_range"])
        skipped += [f"{log_path}:{line}: {reason}" for line, reason in logdata.skipped]
        skipped += _check_scans(logdata, log_path, d["on_bad_input"])
        t = logdata.timestamps
        in_sync = np.ones(len(ids), bool)
        if np.all(np.isfinite(t)) and np.all(np.isfinite(stamps)):
            pick = _nearest(t, stamps)
            in_sync = _in_sync(t, pick, stamps, tol)
        elif len(logdata.ranges) >= len(ids):
            pick = keep  # no usable times: scans pair with poses by order
        else:
            raise DataError(
                f"{len(logdata.ranges)} scans for {len(ids)} views and no timestamps to pair them",
                path=log_path,
                hint="give each scan the timestamp of its view",
            )
        ranges = logdata.ranges[pick].copy()
        ranges[~in_sync] = np.nan  # no scan near this view: every reading invalid, no features
        laser = LaserData(ranges=ranges, angles=logdata.angles, max_range=logdata.max_range[pick])
        unsynced["laser"] = int((~in_sync).sum())
        files.append(log_path)
    if not cameras and laser is None:
        raise DataError(
            "no camera folders and no laser.log",
            path=folder,
            hint="a sequences folder holds camera subfolders of images and/or laser.log",
        )
    for sensor, n in unsynced.items():
        if n:
            log.warning(
                "%s: %d of %d views have no %s frame within %s s of their time; they get no %s features",
                folder,
                n,
                len(ids),
                sensor,
                tol,
                sensor,
            )
    return Sequence(ids=ids, poses=poses, timestamps=stamps, cameras=cameras, laser=laser), files, skipped, unsynced


def _load_sequences(d: dict) -> Dataset:
    roles = d.get("_roles", ROLES)
    loaded = {}
    for role in ROLES:
        if role in roles:
            folder = _existing(_require(d, role, f"data_samples/floor/{role}"), role, True)
            loaded[role] = (folder, *_load_one_sequence(folder, d))
        else:
            loaded[role] = (None, empty_sequence(), [], [], {})
    (_, ref, f1, s1, u1), (work_dir, work, f2, s2, u2) = loaded["reference"], loaded["working"]
    if len(roles) == 2 and (set(ref.cameras) != set(work.cameras) or (ref.laser is None) != (work.laser is None)):
        raise DataError(
            f"the working sequence has sensors {sorted(work.cameras) + (['laser'] if work.laser else [])}"
            f" but the reference has {sorted(ref.cameras) + (['laser'] if ref.laser else [])}",
            path=work_dir,
            hint="both sequences need the same cameras and laser",
        )
    files = f1 + f2
    if d["ground_truth"]:
        files.append(_existing(d["ground_truth"], "ground_truth", False))
    stats = {
        f"unsynced_{role}_{sensor}": n for role, u in (("reference", u1), ("working", u2)) for sensor, n in u.items()
    }
    return Dataset("sequences", ref, work, files, [], s1 + s2, stats)


def list_input_files(d: dict, roles: tuple[str, ...] = ROLES) -> list[Path]:
    """The raw files a dataset config reads for ``roles``, without parsing them (for cache keys).

    Errors here are the same clear ones ``load_dataset`` gives for missing paths.
    """
    kind = d["kind"]
    d = {**d, "_roles": tuple(roles)}
    files: list[Path] = []
    if kind == "laser-log":
        files.append(_existing(_require(d, "path", "../shared/datasets/laser/intel-corrected.log.gz"), "path", False))
    elif kind == "image-folders":
        from bmmplace.features.vision import list_images

        for key in roles:
            files.extend(list_images(_existing(_require(d, key, "DIR"), key, True)))
    elif kind == "sequences":
        from bmmplace.features.vision import IMAGE_EXTENSIONS

        for key in roles:
            folder = _existing(_require(d, key, "DIR"), key, True)
            files.append(folder / "poses.csv")
            for name in ("laser.log", "laser.log.gz"):
                if (folder / name).exists():
                    files.append(folder / name)
            for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
                files.extend(sorted(p for p in sub.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS))
    elif kind == "rosbag":
        from bmmplace.io.rosbag import bag_files, bag_paths

        for bag in bag_paths(d)[0]:
            files.extend(bag_files(bag))
    return files
