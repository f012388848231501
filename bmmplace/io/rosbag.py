"""ROS bags: laser scans, camera images and poses read straight from a ROS1 or ROS2 bag.

This module owns the ``rosbag`` dataset kind and ``bmmplace convert``.  Bags are read with the
pure-Python ``rosbags`` library, so no ROS installation is needed.  A BAG is a ROS1 ``.bag``
file or a ROS2 bag folder (``metadata.yaml`` beside its sqlite3 or mcap files).

Topics (``dataset.rosbag``): ``laser_topic`` (``sensor_msgs/LaserScan``), ``camera_topics``
(``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``) and ``pose_topic``
(``nav_msgs/Odometry``, ``geometry_msgs/PoseStamped``, ``geometry_msgs/PoseWithCovarianceStamped``,
or ``tf`` for the transform between the two ``tf_frames``).  A topic left null is found by its
message type when the bag has exactly one such topic (cameras: every image topic); with several,
the error names them.  A camera is named after its topic (``/camera1/image_raw/compressed`` →
``camera1``), and that name is its block's (``camera1/sift``) and its folder's in ``convert``.

Views: one per pose message, or one every ``view_every_m`` metres travelled or
``view_every_s`` seconds.  Each view takes, from every sensor, the message nearest to it in
time (header stamps; the bag's receive time when a stamp is zero) if it lies within
``dataset.sync_tolerance_s``; otherwise the view gets no features from that sensor and is
counted (``stat_n_unpaired_<sensor>`` in ``features.h5``), never paired with a far-away frame.

Frames reach the SIFT extractor as :class:`~bmmplace.features.vision.EncodedFrame` bytes: a
``CompressedImage`` as it is in the bag (so a JPEG gives the same features as the same JPEG in
an image folder), a raw ``Image`` encoded losslessly as PNG (which ``convert`` writes to disk, so
a run on the converted folder equals the run on the bag).  The frames views are paired with are
held in memory; ``view_every_m`` or ``dataset.max_views`` bounds that on long bags.

Laser readings follow REP 117: ``+inf`` is a no-return (kept as ``range_max``), NaN, ``-inf`` and
readings below ``range_min`` are invalid (kept as 0); readings at or beyond ``range_max`` are
no-returns, as in the laser logs.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import struct
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bmmplace.errors import ConfigError, DataError, flag, setting
from bmmplace.features.vision import IMAGE_EXTENSIONS, EncodedFrame
from bmmplace.io.datasets import Dataset, LaserData, Sequence, _nearest, _select, split_range

log = logging.getLogger(__name__)

POSE_TOPIC = setting("dataset.rosbag.pose_topic", "TOPIC")

LASER_TYPES = ("sensor_msgs/msg/LaserScan",)
IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/PoseWithCovarianceStamped")
TF_TYPE = "tf2_msgs/msg/TFMessage"

# Raw sensor_msgs/Image encodings: (channels, numpy dtype, OpenCV conversion to BGR or None).
# Bayer codes follow cv_bridge (ROS names the pattern from the top-left pixel, OpenCV from the
# second row's second pixel).
_ENCODINGS = {
    "mono8": (1, np.uint8, None),
    "8uc1": (1, np.uint8, None),
    "mono16": (1, np.uint16, None),
    "16uc1": (1, np.uint16, None),
    "bgr8": (3, np.uint8, None),
    "8uc3": (3, np.uint8, None),
    "rgb8": (3, np.uint8, "COLOR_RGB2BGR"),
    "bgra8": (4, np.uint8, "COLOR_BGRA2BGR"),
    "8uc4": (4, np.uint8, "COLOR_BGRA2BGR"),
    "rgba8": (4, np.uint8, "COLOR_RGBA2BGR"),
    "bgr16": (3, np.uint16, None),
    "rgb16": (3, np.uint16, "COLOR_RGB2BGR"),
    "bayer_rggb8": (1, np.uint8, "COLOR_BayerBG2BGR"),
    "bayer_bggr8": (1, np.uint8, "COLOR_BayerRG2BGR"),
    "bayer_gbrg8": (1, np.uint8, "COLOR_BayerGR2BGR"),
    "bayer_grbg8": (1, np.uint8, "COLOR_BayerGB2BGR"),
    "yuv422": (2, np.uint8, "COLOR_YUV2BGR_UYVY"),
    "uyvy": (2, np.uint8, "COLOR_YUV2BGR_UYVY"),
    "yuv422_yuy2": (2, np.uint8, "COLOR_YUV2BGR_YUY2"),
    "yuyv": (2, np.uint8, "COLOR_YUV2BGR_YUY2"),
}
# Topic name parts that say what kind of image a topic carries, not which camera it is.
_GENERIC_PARTS = {
    "image",
    "image_raw",
    "image_rect",
    "image_color",
    "image_rect_color",
    "image_mono",
    "image_rect_raw",
    "compressed",
    "raw",
    "rgb",
    "color",
}
_GEOMETRY_TOL = 1e-6  # radians: beams of every scan must match the first scan's


# --------------------------------------------------------------------------- opening


def bag_files(path) -> list[Path]:
    """The files of a bag (hashed for the cache key): the ``.bag``, or a ROS2 bag's
    ``metadata.yaml`` and the storage files it names."""
    p = Path(str(path)).expanduser()
    if not p.exists():
        raise ConfigError("the bag does not exist", path=p, hint="check the path given for the bag")
    if p.is_file():
        if p.suffix != ".bag":
            raise ConfigError(
                "not a ROS bag: a ROS1 bag is a .bag file, a ROS2 bag a folder with metadata.yaml",
                path=p,
                hint="give a .bag file (rename it to end in .bag) or a ROS2 bag folder",
            )
        return [p]
    meta = p / "metadata.yaml"
    if not meta.is_file():
        raise DataError(
            "not a ROS2 bag folder: no metadata.yaml",
            path=p,
            hint="give the folder `ros2 bag record` wrote, or a ROS1 .bag file",
        )
    import yaml

    try:
        info = yaml.safe_load(meta.read_text(errors="replace")) or {}
        rel = info["rosbag2_bagfile_information"]["relative_file_paths"]
        names = [str(r) for r in rel]
    except (yaml.YAMLError, KeyError, TypeError) as err:
        raise DataError(
            f"cannot read the bag's metadata.yaml: {err}", path=meta, hint="the bag may be damaged; re-copy it"
        ) from None
    files = [meta]
    for name in names:
        f = p / name
        if not f.is_file():
            raise DataError(
                f"the bag's storage file {name} is missing",
                path=p,
                hint="metadata.yaml names it; re-copy the whole bag folder",
            )
        files.append(f)
    return files


def _rosbags_errors() -> tuple[type, ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    errors: list[type] = [
        AnyReaderError,
        ReaderError1,
        ReaderError2,
        SerdeError,
        TypesysError,
        struct.error,
        EOFError,
        OSError,
    ]
    try:
        import apsw

        errors.append(apsw.Error)
    except ImportError:  # pragma: no cover - rosbags installs apsw for its sqlite3 storage
        pass
    return tuple(errors)


def _damaged(path, err) -> DataError:
    what = " ".join(str(a) for a in getattr(err, "args", ()) if a) or type(err).__name__
    return DataError(
        f"cannot read the bag: {what}",
        path=path,
        hint="the bag may be truncated or damaged: reindex a ROS1 bag (rosbag reindex) or re-copy it",
    )


class _Bag:
    """An open bag: its topics with their message types, and messages with clear errors."""

    def __init__(self, path):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(str(path)).expanduser()
        bag_files(self.path)
        self.errors = _rosbags_errors()
        try:
            # ROS2 bags written without message definitions are read with the Humble types.
            self.reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.reader.open()
            self.topics = {name: info.msgtype for name, info in self.reader.topics.items()}
        except self.errors as err:
            raise _damaged(self.path, err) from None
        self.is2 = self.reader.is2

    def close(self) -> None:
        try:
            self.reader.close()
        except self.errors:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def listing(self) -> str:
        return ", ".join(f"{t} ({_short(m)})" for t, m in sorted(self.topics.items())) or "none"

    def messages(self, topics, desc: str):
        """``(topic, msgtype, receive time ns, raw bytes)`` of ``topics``, in receive-time order."""
        conns = [c for c in self.reader.connections if c.topic in set(topics)]
        if not conns:
            return
        total = sum(c.msgcount for c in conns)
        show = log.isEnabledFor(logging.INFO) and sys.stderr.isatty()
        it = self.reader.messages(connections=conns)
        try:
            for conn, stamp, raw in tqdm(it, total=total, desc=desc, unit="msg", disable=not show, leave=False):
                yield conn.topic, conn.msgtype, stamp, raw
        except self.errors as err:
            raise _damaged(self.path, err) from None

    def decode(self, raw, msgtype: str, topic: str):
        try:
            return self.reader.deserialize(raw, msgtype)
        except self.errors + (KeyError, ValueError, IndexError) as err:
            raise DataError(
                f"cannot decode a {_short(msgtype)} message on {topic}: {err}",
                path=self.path,
                hint="the bag may be damaged, or its message type definition unknown",
            ) from None


def _short(msgtype) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs/Image`` (the name ROS1 users know)."""
    return str(msgtype).replace("/msg/", "/")


def _stamp(msg, receive_ns: int) -> float:
    """Seconds of a message's header stamp, or of its receive time when the stamp is zero."""
    st = msg.header.stamp
    if st.sec == 0 and st.nanosec == 0:
        return receive_ns / 1e9
    return st.sec + st.nanosec / 1e9


# --------------------------------------------------------------------------- topics


def camera_names(topics: list[str]) -> dict[str, str]:
    """A name for each camera topic: its parts without the generic ones, joined by ``_``.

    ``/camera1/image_raw/compressed`` → ``camera1``.  Topics whose short names collide keep
    every part (``/cam/image_raw`` and ``/cam/image_raw/compressed`` → ``cam_image_raw``,
    ``cam_image_raw_compressed``).  A name is never ``laser`` (the laser's blocks are named so).
    """

    def clean(parts):
        name = "_".join(re.sub(r"[^A-Za-z0-9_.-]", "_", p) for p in parts) or "camera"
        return "camera_laser" if name == "laser" else name

    full = {t: [p for p in t.strip("/").split("/") if p] for t in topics}
    short = {}
    for t, parts in full.items():
        core = list(parts)
        while len(core) > 1 and core[-1].lower() in _GENERIC_PARTS:
            core.pop()
        short[t] = clean(core)
    names = {}
    for t in topics:
        clash = [u for u in topics if short[u] == short[t]]
        names[t] = short[t] if len(clash) == 1 else clean(full[t])
    seen: dict[str, int] = {}
    for t in topics:  # /a/b and /a_b: number the second
        n = names[t]
        if n in seen:
            seen[n] += 1
            names[t] = f"{n}_{seen[n]}"
        else:
            seen[n] = 1
    return names


def _check_topic(bag: _Bag, topic, key: str, types: tuple[str, ...]) -> str:
    if not isinstance(topic, str) or not topic:
        raise ConfigError(
            f"dataset.rosbag.{key} must be a topic name, not {topic!r}",
            path="config",
            hint=f"e.g. {setting('dataset.rosbag.' + key, '/scan')}, or null to find it by type",
        )
    if topic not in bag.topics:
        raise ConfigError(
            f"topic {topic} named by dataset.rosbag.{key} is not in the bag",
            path=bag.path,
            hint=f"the bag has: {bag.listing()}",
        )
    if bag.topics[topic] not in types:
        raise ConfigError(
            f"topic {topic} named by dataset.rosbag.{key} has message type "
            f"{_short(bag.topics[topic])}, not {' or '.join(_short(t) for t in types)}",
            path=bag.path,
            hint=f"the bag has: {bag.listing()}",
        )
    return topic


def _of_type(bag: _Bag, types) -> list[str]:
    return sorted(t for t, m in bag.topics.items() if m in types)


def _several(bag: _Bag, key: str, what: str, candidates: list[str]) -> ConfigError:
    return ConfigError(
        f"the bag has {len(candidates)} {what} topics: {', '.join(candidates)}",
        path=bag.path,
        hint=f"choose one with {setting('dataset.rosbag.' + key, candidates[0])}",
    )


@dataclass
class Topics:
    laser: str | None
    cameras: dict[str, str]  # camera name -> topic
    pose: str  # a pose topic, or "tf"
    tf: list[str] = field(default_factory=list)


def resolve_topics(bag: _Bag, rcfg: dict) -> Topics:
    """The topics read, from ``dataset.rosbag`` or, where null, by message type."""
    laser = rcfg.get("laser_topic")
    if laser is None:
        found = _of_type(bag, LASER_TYPES)
        if len(found) > 1:
            raise _several(bag, "laser_topic", "LaserScan", found)
        laser = found[0] if found else None
    else:
        laser = _check_topic(bag, laser, "laser_topic", LASER_TYPES)
    cams = rcfg.get("camera_topics")
    if cams is None:
        cams = _of_type(bag, IMAGE_TYPES)
    else:
        if isinstance(cams, str):
            cams = [cams]
        if not isinstance(cams, list):
            raise ConfigError(
                f"dataset.rosbag.camera_topics must be a list of topics, not {cams!r}",
                path="config",
                hint=f"e.g. {setting('dataset.rosbag.camera_topics', '[/camera1/image_raw]')}",
            )
        cams = [_check_topic(bag, c, "camera_topics", IMAGE_TYPES) for c in cams]
        if len(set(cams)) != len(cams):
            raise ConfigError(
                "dataset.rosbag.camera_topics names a topic twice", path="config", hint="list each camera topic once"
            )
    tf_topics = _of_type(bag, (TF_TYPE,))
    pose = rcfg.get("pose_topic")
    if pose is None:
        found = _of_type(bag, POSE_TYPES)
        if len(found) > 1:
            raise _several(bag, "pose_topic", "pose (Odometry, PoseStamped, PoseWithCovarianceStamped)", found)
        if found:
            pose = found[0]
        elif tf_topics:
            pose = "tf"
        else:
            raise DataError(
                "no pose source: the bag has no Odometry, PoseStamped or PoseWithCovarianceStamped topic and no tf",
                path=bag.path,
                hint=f"record one, or name it with {POSE_TOPIC}; the bag has: {bag.listing()}",
            )
    elif pose == "tf":
        if not tf_topics:
            raise DataError(
                "no pose source: dataset.rosbag.pose_topic is tf but the bag has no tf topic",
                path=bag.path,
                hint=f"name a pose topic instead; the bag has: {bag.listing()}",
            )
    else:
        pose = _check_topic(bag, pose, "pose_topic", POSE_TYPES)
    return Topics(laser=laser, cameras={n: t for t, n in camera_names(cams).items()}, pose=pose, tf=tf_topics)


# --------------------------------------------------------------------------- poses


def _yaw(qx, qy, qz, qw) -> float:
    return math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def _pose_of(msg, msgtype: str):
    p = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    q = p.orientation
    return p.position.x, p.position.y, _yaw(q.x, q.y, q.z, q.w)


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of quaternions (n, 4) given as x, y, z, w."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def _edge_at(samples, times: np.ndarray) -> np.ndarray:
    """Homogeneous transforms (n, 4, 4) of one tf edge at ``times``: linear in translation,
    normalised-linear in the quaternion between the samples around each time, held outside them."""
    t = np.array([s[0] for s in samples])
    order = np.argsort(t, kind="stable")
    t = t[order]
    tr = np.array([s[1] for s in samples])[order]
    q = np.array([s[2] for s in samples])[order]
    for i in range(1, len(q)):  # same hemisphere, so interpolation takes the short way
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    out = np.tile(np.eye(4), (len(times), 1, 1))
    trans = np.stack([np.interp(times, t, tr[:, k]) for k in range(3)], axis=1)
    quat = np.stack([np.interp(times, t, q[:, k]) for k in range(4)], axis=1)
    out[:, :3, :3] = _quat_matrix(quat)
    out[:, :3, 3] = trans
    return out


def _tf_poses(edges: dict, static: set, frames, path) -> tuple[np.ndarray, np.ndarray]:
    """Times and (x, y, yaw) of frame ``frames[1]`` in frame ``frames[0]`` from tf edges."""
    if not (isinstance(frames, list) and len(frames) == 2 and all(isinstance(f, str) and f for f in frames)):
        raise ConfigError(
            f"dataset.rosbag.tf_frames must be two frame names, not {frames!r}",
            path="config",
            hint=f"e.g. {setting('dataset.rosbag.tf_frames', '[map, base_link]')}",
        )
    root, target = (f.strip("/") for f in frames)
    known = sorted({f for e in edges for f in e})
    for f in (root, target):
        if f not in known:
            raise DataError(
                f"no pose source: frame {f} is not in the bag's tf",
                path=path,
                hint=f"set dataset.rosbag.tf_frames to two of: {', '.join(known) or 'none'}",
            )
    nbr: dict[str, list[tuple[str, tuple[str, str], bool]]] = {}
    for parent, child in edges:
        nbr.setdefault(parent, []).append((child, (parent, child), True))
        nbr.setdefault(child, []).append((parent, (parent, child), False))
    prev = {root: None}
    queue = [root]
    while queue:
        f = queue.pop(0)
        for g, edge, forward in nbr.get(f, []):
            if g not in prev:
                prev[g] = (f, edge, forward)
                queue.append(g)
    if target not in prev:
        raise DataError(
            f"no pose source: tf does not connect {root} and {target}",
            path=path,
            hint="record the transforms between them, or set dataset.rosbag.tf_frames",
        )
    chain = []
    f = target
    while prev[f] is not None:
        f0, edge, forward = prev[f]
        chain.append((edge, forward))
        f = f0
    chain.reverse()
    moving = [e for e, _ in chain if e not in static]
    if not moving:
        raise DataError(
            f"no pose source: the transform from {root} to {target} is static",
            path=path,
            hint="record the moving transform on /tf, or name a pose topic",
        )
    driver = max(moving, key=lambda e: len(edges[e]))  # views at the fastest moving edge's times
    times = np.sort(np.array([s[0] for s in edges[driver]]))
    T = np.tile(np.eye(4), (len(times), 1, 1))
    for edge, forward in chain:
        E = _edge_at(edges[edge], times)
        T = T @ (E if forward else np.linalg.inv(E))
    poses = np.stack([T[:, 0, 3], T[:, 1, 3], np.arctan2(T[:, 1, 0], T[:, 0, 0])], axis=1)
    return times, poses


# --------------------------------------------------------------------------- images and scans


def _compressed_suffix(fmt: str, data: bytes) -> str | None:
    if data.startswith(b"\xff\xd8"):
        return ".jpg"
    if data.startswith(b"\x89PNG\r\n\x1a\n"):
        return ".png"
    words = re.split(r"[^a-z0-9]+", fmt.lower())
    if "compresseddepth" in words:
        return None
    for w in words:
        ext = ".jpg" if w == "jpeg" else f".{w}"
        if ext in IMAGE_EXTENSIONS:
            return ext
    return None


def raw_image_png(msg) -> bytes:
    """A raw ``sensor_msgs/Image`` as PNG bytes (lossless; colour as BGR, 16-bit kept)."""
    import cv2

    enc = str(msg.encoding).lower()
    if enc not in _ENCODINGS:
        raise ValueError(f"unsupported image encoding {msg.encoding!r} (supported: {', '.join(_ENCODINGS)})")
    ch, dtype, conv = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    size = np.dtype(dtype).itemsize
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    if h <= 0 or w <= 0 or step < w * ch * size or data.size < h * step:
        raise ValueError(f"image of {w}x{h} {enc} with row step {step} needs {h * step} bytes, has {data.size}")
    rows = data[: h * step].reshape(h, step)[:, : w * ch * size]
    img = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<"))
    img = img.astype(dtype).reshape((h, w) if ch == 1 else (h, w, ch))
    if conv is not None:
        img = cv2.cvtColor(img, getattr(cv2, conv))
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("cannot encode the image as PNG")
    return png.tobytes()


def _beam_angles(angle_min: float, increment: float, n: int) -> np.ndarray:
    """Beam bearings of a scan.  A message carries them as float32; when they are a FLASER
    geometry to that precision (180° from -90°, e.g. 1° beams) the exact FLASER bearings are
    used, so a bag and the laser.log ``convert`` writes of it give the same features."""
    from bmmplace.io.laserlog import _flaser_angles

    angles = float(angle_min) + float(increment) * np.arange(n, dtype=np.float64)
    flaser = _flaser_angles(n)
    if np.max(np.abs(angles - flaser)) <= _GEOMETRY_TOL:
        return flaser
    return angles


def _scan_ranges(msg) -> tuple[np.ndarray, float]:
    """Ranges as float32 with REP 117's special values mapped; returns (ranges, max range)."""
    r = np.array(msg.ranges, dtype=np.float32)
    rmax, rmin = float(msg.range_max), float(msg.range_min)
    r[np.isposinf(r)] = rmax  # +inf: nothing within range, a no-return
    bad = ~np.isfinite(r)  # NaN: erroneous, -inf: too close
    if rmin > 0:
        bad |= r < rmin
    r[bad] = 0.0  # 0 is an invalid reading for the laser features
    return r, rmax


# --------------------------------------------------------------------------- reading a traversal


@dataclass
class Traversal:
    """Every view of one bag, with the sensor messages paired with them."""

    path: Path
    topics: Topics
    times: np.ndarray  # (n,) seconds
    poses: np.ndarray  # (n, 3)
    laser: LaserData | None  # per view; NaN ranges where unpaired
    laser_times: np.ndarray  # (n,) time of each view's scan, NaN where unpaired
    cameras: dict[str, list]  # name -> per view EncodedFrame or None
    camera_times: dict[str, np.ndarray]
    unpaired: dict[str, int]
    skipped: list[str]
    n_pose_messages: int
    beams: tuple[float, float] | None = None  # the scans' angle_min and angle_increment

    def subset(self, sel: np.ndarray) -> Traversal:
        las = None
        if self.laser is not None:
            las = LaserData(self.laser.ranges[sel], self.laser.angles, self.laser.max_range[sel])
        unpaired = {"laser": int(np.count_nonzero(np.isnan(self.laser_times[sel])))} if las is not None else {}
        for name, frames in self.cameras.items():
            unpaired[name] = sum(frames[i] is None for i in sel)
        return Traversal(
            self.path,
            self.topics,
            self.times[sel],
            self.poses[sel],
            las,
            self.laser_times[sel],
            {n: [f[i] for i in sel] for n, f in self.cameras.items()},
            {n: t[sel] for n, t in self.camera_times.items()},
            unpaired,
            self.skipped,
            self.n_pose_messages,
            self.beams,
        )


def _rcfg(d: dict) -> dict:
    r = d.get("rosbag") or {}
    for key in ("view_every_m", "view_every_s"):
        v = r.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
            raise ConfigError(
                f"dataset.rosbag.{key} must be a positive number or null, not {v!r}",
                path="config",
                hint=f"e.g. {setting('dataset.rosbag.' + key, 0.5)}",
            )
    if r.get("view_every_m") is not None and r.get("view_every_s") is not None:
        raise ConfigError(
            "dataset.rosbag.view_every_m and view_every_s are both set",
            path="config",
            hint="set one of them, or neither for one view per pose message",
        )
    return r


def _tolerance(d: dict) -> float:
    tol = d.get("sync_tolerance_s", 0.1)
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol >= 0:
        raise ConfigError(
            f"dataset.sync_tolerance_s must be a number of seconds >= 0, not {tol!r}",
            path="config",
            hint=f"e.g. {setting('dataset.sync_tolerance_s', 0.1)}",
        )
    return float(tol)


def _view_indices(times: np.ndarray, poses: np.ndarray, rcfg: dict) -> np.ndarray:
    """Pose messages that become views: all, or one every ``view_every_m`` / ``view_every_s``."""
    every_m, every_s = rcfg.get("view_every_m"), rcfg.get("view_every_s")
    if every_m is None and every_s is None:
        return np.arange(len(times))
    keep = [0]
    travelled = 0.0
    for i in range(1, len(times)):
        if every_m is not None:
            travelled += float(np.hypot(*(poses[i, :2] - poses[i - 1, :2])))
            if travelled >= every_m:
                keep.append(i)
                travelled = 0.0
        elif times[i] - times[keep[-1]] >= every_s:
            keep.append(i)
    return np.asarray(keep, dtype=np.int64)


def _pair(sensor_times: np.ndarray, view_times: np.ndarray, tol: float) -> np.ndarray:
    """Index of each view's nearest sensor message, -1 where none lies within ``tol``."""
    if len(sensor_times) == 0:
        return np.full(len(view_times), -1, dtype=np.int64)
    pick = _nearest(sensor_times, view_times)
    return np.where(np.abs(sensor_times[pick] - view_times) <= tol, pick, -1).astype(np.int64)


@dataclass
class _Streams:
    """What the first pass over a bag keeps: poses, tf, every scan, and image times only."""

    pose_t: list = field(default_factory=list)
    pose_xyt: list = field(default_factory=list)
    tf_edges: dict = field(default_factory=dict)  # (parent, child) -> [(t, xyz, quaternion)]
    tf_static: set = field(default_factory=set)
    scans: list = field(default_factory=list)  # (ranges, max range)
    scan_t: list = field(default_factory=list)
    geometry: tuple | None = None  # (beams, angle_min, angle_increment)
    frames: dict = field(default_factory=dict)  # camera -> [(position in its topic, t)]


def _first_pass(bag: _Bag, topics: Topics, bad, skip_message) -> _Streams:
    s = _Streams(frames={n: [] for n in topics.cameras})
    cam_topic = {t: n for n, t in topics.cameras.items()}
    position = {t: -1 for t in cam_topic}
    wanted = list(cam_topic) + ([topics.laser] if topics.laser else [])
    wanted += topics.tf if topics.pose == "tf" else [topics.pose]
    for topic, msgtype, recv, raw in bag.messages(wanted, "reading bag"):
        if topic in position:
            position[topic] += 1
        try:
            msg = bag.decode(raw, msgtype, topic)
        except DataError as err:
            skip_message(err, recv)
            continue
        if topic == topics.pose:
            s.pose_t.append(_stamp(msg, recv))
            s.pose_xyt.append(_pose_of(msg, msgtype))
        elif topic in cam_topic:
            s.frames[cam_topic[topic]].append((position[topic], _stamp(msg, recv)))
        elif topic == topics.laser:
            t = _stamp(msg, recv)
            n = len(msg.ranges)
            geo = (n, float(msg.angle_min), float(msg.angle_increment))
            rmax = float(msg.range_max)
            if not (math.isfinite(rmax) and rmax > 0):
                bad(f"scan at {t:.6f} on {topic} has range_max {rmax}", "fix the laser driver's range_max")
                continue
            g = s.geometry
            if g is None:
                s.geometry = geo
            elif n != g[0] or abs(geo[1] - g[1]) > _GEOMETRY_TOL or abs(geo[2] - g[2]) * max(n, 1) > _GEOMETRY_TOL:
                bad(
                    f"scan at {t:.6f} on {topic} has {n} beams from {geo[1]:.6f} rad, the first scan "
                    f"{g[0]} from {g[1]:.6f} rad",
                    "give one laser's scans on the topic",
                )
                continue
            s.scans.append(_scan_ranges(msg))
            s.scan_t.append(t)
        else:  # tf
            for tr in msg.transforms:
                key = (tr.header.frame_id.strip("/"), tr.child_frame_id.strip("/"))
                v, q = tr.transform.translation, tr.transform.rotation
                s.tf_edges.setdefault(key, []).append((_stamp(tr, recv), (v.x, v.y, v.z), (q.x, q.y, q.z, q.w)))
                if topic.endswith("tf_static"):
                    s.tf_static.add(key)
    return s


def _frame_of(msg, msgtype: str, label: str, bad) -> EncodedFrame | None:
    """A camera message as encoded bytes: a CompressedImage as it is, a raw Image as PNG."""
    if msgtype == "sensor_msgs/msg/CompressedImage":
        data = bytes(np.asarray(msg.data, dtype=np.uint8))
        suffix = _compressed_suffix(str(msg.format), data)
        if suffix is None:
            bad(f"image {label}: unsupported CompressedImage format {msg.format!r}", "give JPEG or PNG images")
            return None
        return EncodedFrame(label, data, suffix)
    try:
        return EncodedFrame(label, raw_image_png(msg), ".png")
    except ValueError as err:
        bad(f"image {label}: {err}", "give images in one of the supported encodings")
        return None


def _read_frames(bag: _Bag, topics: Topics, chosen: dict, cameras: dict, bad) -> None:
    """Second pass: the frames paired with views (``chosen``: camera -> {position: views})."""
    cam_topic = {t: n for n, t in topics.cameras.items()}
    position = {t: -1 for t in cam_topic}
    for topic, msgtype, recv, raw in bag.messages(list(cam_topic), "reading images"):
        position[topic] += 1
        name = cam_topic[topic]
        views_of = chosen[name].get(position[topic])
        if not views_of:
            continue
        msg = bag.decode(raw, msgtype, topic)
        where = f"{topic}@{_stamp(msg, recv):.6f}"
        frame = _frame_of(msg, msgtype, where, bad)
        if frame is not None:
            frame = EncodedFrame(f"{bag.path}:{where}", frame.data, frame.suffix)
        for i in views_of:
            cameras[name][i] = frame


def read_traversal(path, d: dict) -> Traversal:
    """Read one bag as a sequence of views (``d`` is the ``dataset`` config section)."""
    rcfg = _rcfg(d)
    tol = _tolerance(d)
    on_bad = d.get("on_bad_input", "fail")
    skipped: list[str] = []

    def bad(what: str, hint: str) -> None:
        if on_bad != "skip":
            raise DataError(what, path=path, hint=f"{hint}, or set dataset.on_bad_input: skip")
        log.warning("skipping %s: %s", path, what)
        skipped.append(f"{path}: {what}")

    def skip_message(err: DataError, recv: int) -> None:
        if on_bad != "skip":
            raise err
        log.warning("skipping %s", err)
        skipped.append(f"{path}: {err.message} (message at {recv / 1e9:.6f})")

    with _Bag(path) as bag:
        path = bag.path
        topics = resolve_topics(bag, rcfg)
        if topics.laser is None and not topics.cameras:
            raise DataError(
                "the bag has no LaserScan and no image topic",
                path=path,
                hint=f"name them in dataset.rosbag; the bag has: {bag.listing()}",
            )
        s = _first_pass(bag, topics, bad, skip_message)
        if topics.pose == "tf":
            times, poses = _tf_poses(s.tf_edges, s.tf_static, rcfg.get("tf_frames", ["map", "base_link"]), path)
        else:
            if not s.pose_t:
                raise DataError(
                    f"no pose source: the pose topic {topics.pose} has no messages",
                    path=path,
                    hint=f"name another with {POSE_TOPIC}, or tf",
                )
            order = np.argsort(np.asarray(s.pose_t), kind="stable")
            times = np.asarray(s.pose_t, dtype=np.float64)[order]
            poses = np.asarray(s.pose_xyt, dtype=np.float64).reshape(-1, 3)[order]
        n_pose = len(times)
        views = _view_indices(times, poses, rcfg)
        times, poses = times[views], poses[views]

        laser = None
        laser_times = np.full(len(times), np.nan)
        unpaired: dict[str, int] = {}
        if topics.laser is not None:
            if not s.scans:
                raise DataError(
                    f"the laser topic {topics.laser} has no usable scans",
                    path=path,
                    hint=f"name another with {setting('dataset.rosbag.laser_topic', 'TOPIC')}",
                )
            st = np.asarray(s.scan_t)
            pick = _pair(st, times, tol)
            have = pick >= 0
            n_beams = s.geometry[0]
            R = np.full((len(times), n_beams), np.nan, dtype=np.float32)  # NaN: no scan, no laser features
            MR = np.full(len(times), s.scans[0][1], dtype=np.float32)
            for i in np.flatnonzero(have):
                R[i], MR[i] = s.scans[pick[i]]
            laser = LaserData(ranges=R, angles=_beam_angles(s.geometry[1], s.geometry[2], n_beams), max_range=MR)
            laser_times[have] = st[pick[have]]

        cameras: dict[str, list] = {}
        camera_times: dict[str, np.ndarray] = {}
        chosen: dict[str, dict[int, list[int]]] = {}
        for name in topics.cameras:
            where = np.array([p for p, _ in s.frames[name]], dtype=np.int64)
            ft = np.array([t for _, t in s.frames[name]], dtype=np.float64)
            pick = _pair(ft, times, tol)
            cameras[name] = [None] * len(times)
            camera_times[name] = np.full(len(times), np.nan)
            camera_times[name][pick >= 0] = ft[pick[pick >= 0]]
            chosen[name] = {}
            for i in np.flatnonzero(pick >= 0):
                chosen[name].setdefault(int(where[pick[i]]), []).append(int(i))
        if any(chosen.values()):
            # Keep the bytes of only the frames paired with a view.
            _read_frames(bag, topics, chosen, cameras, bad)

    if laser is not None:
        unpaired["laser"] = int(np.count_nonzero(np.isnan(laser_times)))
    for name in cameras:  # frames dropped as bad input count as unpaired too
        unpaired[name] = sum(f is None for f in cameras[name])
    tr = Traversal(
        path,
        topics,
        times,
        poses,
        laser,
        laser_times,
        cameras,
        camera_times,
        unpaired,
        skipped,
        n_pose,
        None if s.geometry is None else s.geometry[1:],
    )
    log.info(
        "%s: %d views from %d pose messages (%s); laser %s; cameras %s",
        path,
        len(times),
        n_pose,
        topics.pose,
        topics.laser or "none",
        ", ".join(f"{n} ({t})" for n, t in topics.cameras.items()) or "none",
    )
    for sensor, k in unpaired.items():
        if k:
            log.warning(
                "%s: %d of %d views have no %s message within %g s: no %s features for them",
                path,
                k,
                len(times),
                sensor,
                tol,
                sensor,
            )
    return tr


def _sequence(tr: Traversal, ids: list[str]) -> Sequence:
    return Sequence(ids=ids, poses=tr.poses, timestamps=tr.times, cameras=dict(tr.cameras), laser=tr.laser)


def bag_paths(d: dict) -> tuple[list[Path], bool]:
    """The bags a ``rosbag`` dataset names, and whether it is one bag to split."""
    one = d.get("path")
    two = (d.get("reference"), d.get("working"))
    if one not in (None, "") and any(v not in (None, "") for v in two):
        raise ConfigError(
            "dataset.path and dataset.reference/working are both set",
            path="config",
            hint="give dataset.path (one bag, split by dataset.split) or "
            "dataset.reference and dataset.working (two bags)",
        )
    if one not in (None, ""):
        return [Path(str(one)).expanduser()], True
    roles = d.get("_roles", ("reference", "working"))
    for key, v in zip(("reference", "working"), two):
        if v in (None, "") and key in roles:
            raise ConfigError(
                f"dataset.{key} is not set",
                path="config",
                hint="give dataset.reference and dataset.working (two bags), or dataset.path (one bag to split)",
            )
    return [Path(str(v)).expanduser() for v, key in zip(two, ("reference", "working")) if key in roles], False


def load_rosbag(d: dict) -> Dataset:
    """The ``rosbag`` dataset: two bags, or one bag split in time like a laser log."""
    paths, split_one = bag_paths(d)
    files = [f for p in paths for f in bag_files(p)]
    if split_one:
        tr = read_traversal(paths[0], d)
        keep = _select(len(tr.times), d)
        n_ref, n_end = split_range(
            len(keep),
            d,
            paths[0],
            "views",
            "use a longer bag, more views (view_every_m) or another dataset.split",
        )
        ids = [str(i) for i in keep]
        parts = [tr.subset(keep[:n_ref]), tr.subset(keep[n_ref:n_end])]
        seqs = [_sequence(parts[0], ids[:n_ref]), _sequence(parts[1], ids[n_ref:n_end])]
        skipped = tr.skipped
    else:
        parts = []
        for p in paths:
            tr = read_traversal(p, d)
            keep = _select(len(tr.times), d)
            parts.append(tr.subset(keep))
        seqs = [_sequence(t, [str(i) for i in range(len(t.times))]) for t in parts]
        if len(parts) == 1:  # one role alone (a map's reference, a night's working bag)
            from bmmplace.io.datasets import empty_sequence

            one = "reference" in d.get("_roles", ())
            seqs = [seqs[0], empty_sequence()] if one else [empty_sequence(), seqs[0]]
        read = list(parts)
        parts = [parts[0], parts[0]] if len(parts) == 1 else parts
        ref, work = parts
        if set(ref.cameras) != set(work.cameras) or (ref.laser is None) != (work.laser is None):

            def sensors(t):
                return sorted(t.cameras) + (["laser"] if t.laser is not None else [])

            raise DataError(
                f"the working bag has sensors {sensors(work)} but the reference has {sensors(ref)}",
                path=paths[1],
                hint="name the same topics for both with dataset.rosbag",
            )
        skipped = [line for t in read for line in t.skipped]
    if d.get("ground_truth"):
        from bmmplace.io.datasets import _existing

        files.append(_existing(d["ground_truth"], "ground_truth", False))
    read = parts if split_one else read  # the parts of one bag, or each bag read once
    n_pose = parts[0].n_pose_messages if split_one else sum(t.n_pose_messages for t in read)
    stats = {"n_pose_messages": int(n_pose)}
    for sensor in read[0].unpaired:
        stats[f"n_unpaired_{sensor}"] = int(sum(t.unpaired.get(sensor, 0) for t in read))
    return Dataset("rosbag", seqs[0], seqs[1], files, [], list(skipped), stats)


# --------------------------------------------------------------------------- convert


def _fmt_range(v: np.float32) -> str:
    # The shortest text that reads back as the same float32, so a scan round-trips exactly.
    return np.format_float_positional(np.float32(v), unique=True, trim="-")


def _laser_lines(tr: Traversal, flaser_max_range: float) -> list[str]:
    """One CARMEN line per distinct scan paired with a view, in time order.

    FLASER when the beams are FLASER's (180° from -90°) and every valid reading is below
    ``flaser_max_range`` (FLASER has no maximum range: no-returns are written as at least that
    value, so the reader finds them again); ROBOTLASER1, which carries the geometry and the
    maximum range, otherwise.
    """
    from bmmplace.io.laserlog import _flaser_angles

    las = tr.laser
    rows = {}
    for i in np.argsort(tr.laser_times, kind="stable"):
        t = tr.laser_times[i]
        if np.isfinite(t) and t not in rows:
            rows[t] = i
    n = len(las.angles)
    r_all = las.ranges[list(rows.values())] if rows else np.zeros((0, n), np.float32)
    mr = las.max_range[list(rows.values())] if rows else np.zeros(0, np.float32)
    valid = np.isfinite(r_all) & (r_all > 0) & (r_all < mr[:, None])
    flaser = np.max(np.abs(las.angles - _flaser_angles(n))) <= _GEOMETRY_TOL and not np.any(
        valid & (r_all >= flaser_max_range)
    )
    out = []
    for (t, i), r, m in zip(rows.items(), r_all, mr):
        x, y, th = tr.poses[i]
        pose = f"{x:.9f} {y:.9f} {th:.9f}"
        stamp = f"{t:.9f} bmmplace {t:.9f}"
        if flaser:
            r = np.where(r >= m, np.maximum(r, np.float32(flaser_max_range)), r)
            out.append(f"FLASER {n} {' '.join(_fmt_range(v) for v in r)} {pose} {pose} {stamp}")
        else:
            # The message's own start and step, so the reader's start + i * step gives the bag's bearings.
            a0, step = tr.beams
            out.append(
                f"ROBOTLASER1 0 {a0!r} {step * n!r} {step!r} {_fmt_range(m)} 0.01 0 {n} "
                f"{' '.join(_fmt_range(v) for v in r)} 0 {pose} {pose} 0 0 0 0 0 {stamp}"
            )
    return out


def _replaceable(out: Path, names: list[str]) -> list[Path]:
    """What ``--force`` replaces in ``out``: poses.csv, laser.log and the camera folders,
    refusing a camera folder that holds anything but image files."""
    victims = []
    for name in ["poses.csv", "laser.log", *names]:
        p = out / name
        if not p.exists() and not p.is_symlink():
            continue
        if p.is_dir() and not p.is_symlink():
            other = [q.name for q in p.iterdir() if not (q.is_file() and q.suffix.lower() in IMAGE_EXTENSIONS)]
            if other:
                raise ConfigError(
                    f"{p} holds files that are not images ({', '.join(sorted(other)[:3])})",
                    path=out,
                    hint="give an empty or new output folder",
                )
        victims.append(p)
    return victims


def _check_out(out: Path, force: bool) -> bool:
    """Whether ``out`` is a non-empty folder; refused unless ``force``."""
    if out.exists() and not out.is_dir():
        raise ConfigError("the output is a file, not a folder", path=out, hint="give a folder with -o")
    non_empty = out.is_dir() and any(out.iterdir())
    if non_empty and not force:
        raise ConfigError(
            "the output folder is not empty",
            path=out,
            hint=f"give a new folder, or {flag('force', 'force=True')} to replace what an earlier convert wrote",
        )
    return non_empty


def write_sequence(tr: Traversal, out, *, flaser_max_range: float = 81.0, force: bool = False) -> dict:
    """Write one traversal in the ``sequences`` layout: ``poses.csv``, ``laser.log`` (when the bag
    has a laser) and one folder of images per camera, named by their timestamps.

    The folder is built beside ``out`` and moved in when complete.  A non-empty ``out`` is refused
    unless ``force``; then only what a conversion writes is replaced.  Returns counts.
    """
    out = Path(out)
    non_empty = _check_out(out, force)
    victims = _replaceable(out, list(tr.cameras)) if non_empty else []
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    counts = {"views": len(tr.times), "scans": 0}
    try:
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
        rows = ["view,timestamp,x,y,theta"]
        rows += [f"{i},{t:.9f},{x:.9f},{y:.9f},{th:.9f}" for i, (t, (x, y, th)) in enumerate(zip(tr.times, tr.poses))]
        (stage / "poses.csv").write_text("\n".join(rows) + "\n")
        if tr.laser is not None:
            lines = _laser_lines(tr, flaser_max_range)
            head = [
                f"# bmmplace convert of {tr.path}, laser topic {tr.topics.laser}: one line per scan paired with a view",
                "# pose and odom fields: the view's pose",
            ]
            (stage / "laser.log").write_text("\n".join(head + lines) + "\n")
            counts["scans"] = len(lines)
        for name, frames in tr.cameras.items():
            folder = stage / name
            folder.mkdir()
            written = set()
            for frame, t in zip(frames, tr.camera_times[name]):
                if frame is None or id(frame) in written:
                    continue
                written.add(id(frame))
                (folder / f"{t:012.6f}{frame.suffix}").write_bytes(frame.data)
            counts[name] = len(written)
        out.mkdir(parents=True, exist_ok=True)
        for p in victims:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        for p in stage.iterdir():
            os.replace(p, out / p.name)
    except OSError as err:
        from bmmplace.errors import RunError

        raise RunError(
            f"cannot write the converted folder: {err.strerror or err}",
            path=err.filename or out,
            hint="check free disk space and that the folder is writable",
        ) from err
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return counts


def convert_bag(bag, out, cfg: dict, *, force: bool = False) -> tuple[dict, list[str]]:
    """``bmmplace convert``: read ``bag`` as one traversal (all its views, after
    ``view_every_*``, ``max_views`` and ``stride``) and write it to ``out``."""
    d = dict(cfg["dataset"])
    _check_out(Path(out), force)  # before reading a long bag
    tr = read_traversal(bag, d)
    tr = tr.subset(_select(len(tr.times), d))
    counts = write_sequence(
        tr, out, flaser_max_range=cfg["extract"]["laser"].get("flaser_max_range", 81.0), force=force
    )
    counts.update({f"unpaired {k}": v for k, v in tr.unpaired.items() if v})
    return counts, tr.skipped
