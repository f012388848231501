#!/usr/bin/env python3
"""Write a ``sequences`` folder (e.g. the shipped sample's reference/) as a ROS1 or ROS2 bag.

The bag holds what a robot would log: ``/odom`` (``nav_msgs/Odometry``, frame ``map``, child
``base_link``) or, with ``--poses tf``, ``/tf_static`` ``map``→``odom`` and ``/tf``
``odom``→``base_link``; ``/scan`` (``sensor_msgs/LaserScan``, the ``laser.log`` scans as read,
``range_max`` = ``--max-range``); and per camera folder ``/<camera>/image_raw/compressed``
(``sensor_msgs/CompressedImage``, the image files' bytes as they are) or, with ``--images
ENCODING``, ``/<camera>/image_raw`` (``sensor_msgs/Image``, the decoded frame in mono8, mono16,
rgb8 or bgr8).  Every message's header stamp and receive time is the time of its file: the
poses.csv row, the FLASER timestamp, the image's file name.  Written with the ``rosbags``
library's own writers; no ROS installation needed.

With compressed images a run on the two bags equals a run on the two folders (same
``log_posterior``): the JPEG bytes and the scans reach the features unchanged.

Usage:
    python scripts/sample_to_bag.py data_samples/floor/reference runs/bags/reference.bag
    python scripts/sample_to_bag.py --ros 2 data_samples/floor/working runs/bags/working
    bmmplace run -c configs/rosbag.yaml --set dataset.reference=runs/bags/reference.bag \\
        --set dataset.working=runs/bags/working.bag --set evaluate.radius_m=1.0 -o runs/sample-bag
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np

ENCODINGS = ("mono8", "mono16", "rgb8", "bgr8")
ODOM_IN_MAP = (1.5, -2.0, 0.3)  # --poses tf: the static map -> odom transform (x, y, yaw)


def _stamp_parts(t: float) -> tuple[int, int]:
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def _typestore(ros: int):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
    if "tf2_msgs/msg/TFMessage" not in ts.types:  # not in the Noetic store
        ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    return ts


def _read_folder(folder: Path, views: int | None):
    from bmmplace.features.vision import IMAGE_EXTENSIONS
    from bmmplace.io.datasets import _read_poses_csv
    from bmmplace.io.laserlog import read_laser_log

    ids, poses, times = _read_poses_csv(folder / "poses.csv")
    n = len(ids) if views is None else min(views, len(ids))
    laser = read_laser_log(folder / "laser.log") if (folder / "laser.log").exists() else None
    cams = {}
    for sub in sorted(p for p in folder.iterdir() if p.is_dir()):
        files = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if files:
            cams[sub.name] = files[:n]
    return poses[:n], times[:n], laser, cams


def _quat(yaw: float):
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def _compose(a, b):
    """2D pose composition a ∘ b (x, y, yaw)."""
    x, y, th = a
    return (x + math.cos(th) * b[0] - math.sin(th) * b[1], y + math.sin(th) * b[0] + math.cos(th) * b[1], th + b[2])


def _inverse(a):
    x, y, th = a
    c, s = math.cos(th), math.sin(th)
    return (-c * x - s * y, s * x - c * y, -th)


def write_bag(
    folder,
    bag,
    *,
    ros: int = 1,
    views: int | None = None,
    images: str = "compressed",
    poses_as: str = "odom",
    max_range: float | None = None,
    storage: str = "sqlite3",
) -> Path:
    """Write ``folder`` (a sequences traversal) as a bag at ``bag``; returns its path."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2

    folder, bag = Path(folder), Path(bag)
    if images != "compressed" and images not in ENCODINGS:
        raise ValueError(f"images must be compressed or one of {ENCODINGS}, not {images!r}")
    ts = _typestore(ros)
    T = ts.types
    poses, times, laser, cams = _read_folder(folder, views)
    serialize = ts.serialize_ros1 if ros == 1 else ts.serialize_cdr

    def header(t: float, frame: str):
        sec, ns = _stamp_parts(t)
        kw = {"seq": 0} if ros == 1 else {}
        return T["std_msgs/msg/Header"](
            **kw, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=ns), frame_id=frame
        )

    def pose_msg(p):
        q = _quat(p[2])
        return T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=0.0),
            orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )

    def transform(t: float, parent: str, child: str, p):
        q = _quat(p[2])
        tf = T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=0.0),
            rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        return T["geometry_msgs/msg/TransformStamped"](header=header(t, parent), child_frame_id=child, transform=tf)

    messages = []  # (receive time ns, topic, message)
    for t, p in zip(times, poses):
        if poses_as == "tf":
            odom_pose = _compose(_inverse(ODOM_IN_MAP), tuple(p))
            messages.append(
                (t, "/tf", T["tf2_msgs/msg/TFMessage"](transforms=[transform(t, "odom", "base_link", odom_pose)]))
            )
        else:
            cov = np.zeros(36, np.float64)
            msg = T["nav_msgs/msg/Odometry"](
                header=header(t, "map"),
                child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose_msg(p), covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                    ),
                    covariance=cov,
                ),
            )
            messages.append((t, "/odom", msg))
    if poses_as == "tf":
        messages.append(
            (
                times[0],
                "/tf_static",
                T["tf2_msgs/msg/TFMessage"](transforms=[transform(times[0], "map", "odom", ODOM_IN_MAP)]),
            )
        )
    if laser is not None:
        inc = float(laser.angles[1] - laser.angles[0])
        for i, t in enumerate(laser.timestamps[: len(times)]):
            msg = T["sensor_msgs/msg/LaserScan"](
                header=header(t, "laser"),
                angle_min=float(laser.angles[0]),
                angle_max=float(laser.angles[-1]),
                angle_increment=inc,
                time_increment=0.0,
                scan_time=0.0,
                range_min=0.0,
                range_max=float(laser.max_range[i] if max_range is None else max_range),
                ranges=np.asarray(laser.ranges[i], np.float32),
                intensities=np.zeros(0, np.float32),
            )
            messages.append((t, "/scan", msg))
    for cam, files in cams.items():
        for f in files:
            t = float(f.stem)
            if images == "compressed":
                msg = T["sensor_msgs/msg/CompressedImage"](
                    header=header(t, cam),
                    format="jpeg" if f.suffix.lower() in (".jpg", ".jpeg") else "png",
                    data=np.frombuffer(f.read_bytes(), np.uint8),
                )
                messages.append((t, f"/{cam}/image_raw/compressed", msg))
                continue
            if images in ("mono8", "mono16"):
                img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                if images == "mono16":
                    img = img.astype(np.uint16) * 257
                ch = 1
            else:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if images == "rgb8":
                    img = np.ascontiguousarray(img[:, :, ::-1])
                ch = 3
            h, w = img.shape[:2]
            msg = T["sensor_msgs/msg/Image"](
                header=header(t, cam),
                height=h,
                width=w,
                encoding=images,
                is_bigendian=0,
                step=w * ch * img.itemsize,
                data=np.frombuffer(img.tobytes(), np.uint8),
            )
            messages.append((t, f"/{cam}/image_raw", msg))
    messages.sort(key=lambda m: m[0])

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    writer = Writer1(bag) if ros == 1 else Writer2(bag, version=9, storage_plugin=plugin)
    with writer as w:
        conns = {}
        for _, topic, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=ts)
        for t, topic, msg in messages:
            w.write(conns[topic], int(round(t * 1e9)), serialize(msg, msg.__msgtype__))
    return bag


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folder", type=Path, help="a sequences traversal: poses.csv, laser.log, camera folders")
    ap.add_argument("bag", type=Path, help="the bag to write: NAME.bag (ROS1) or a new folder (ROS2)")
    ap.add_argument(
        "--ros", type=int, choices=(1, 2), default=None, help="ROS version (default: 1 when BAG ends in .bag, else 2)"
    )
    ap.add_argument("--views", type=int, default=None, help="write only the first N views")
    ap.add_argument(
        "--images",
        default="compressed",
        choices=("compressed",) + ENCODINGS,
        help="CompressedImage with the files' bytes, or a raw Image encoding",
    )
    ap.add_argument("--storage", default="sqlite3", choices=("sqlite3", "mcap"), help="ROS2 bag storage")
    ap.add_argument(
        "--poses",
        dest="poses_as",
        default="odom",
        choices=("odom", "tf"),
        help="poses as nav_msgs/Odometry on /odom, or as /tf + /tf_static",
    )
    a = ap.parse_args(argv)
    ros = a.ros or (1 if a.bag.suffix == ".bag" else 2)
    if a.bag.exists():
        print(f"Error: {a.bag}: exists already (delete it or choose another name)", file=sys.stderr)
        return 1
    a.bag.parent.mkdir(parents=True, exist_ok=True)
    write_bag(a.folder, a.bag, ros=ros, views=a.views, images=a.images, poses_as=a.poses_as, storage=a.storage)
    print(f"wrote {a.bag} (ROS{ros})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
