"""Readers of 2D laser logs: CARMEN ``FLASER`` / ``ROBOTLASER1`` lines, optionally interleaved
with a g2o pose graph (``VERTEX_SE2`` / ``VERTEX2`` poses, ``EDGE_SE2`` / ``EDGE2`` loop edges).

This module owns turning one log file into a :class:`LaserLog` of arrays; the laser features of
Section III are computed from it by :mod:`bmmplace.features.laser`.

Formats (one record a line, whitespace separated; the format is detected from the content, never
from the file name, and gzip is recognised by its magic bytes):

``FLASER n r_1 … r_n x y theta odom_x odom_y odom_theta [timestamp host logger_timestamp]``
    n ranges (metres) over a 180° field of view starting at -90° (right of the robot).  The beam
    step is 180°/n when n is 180 or 360 (1° or 0.5°, last beam at +89° / +89.5°, as in the Intel
    and ACES logs) and 180°/(n-1) otherwise (e.g. 181 beams: -90°..+90°).  FLASER carries no maximum
    range: a reading ``>= flaser_max_range`` (default 81.0 m; the Intel log writes 81.83 m for "no
    return") is a no-return.  ``x y theta`` is the robot's (corrected) pose.
``ROBOTLASER1 type start_angle fov angular_res max_range accuracy remission_mode n r_1 … r_n
n_rem rem_1 … laser_x laser_y laser_theta robot_x robot_y robot_theta [tv rv fwd side turn
timestamp host logger_timestamp]``
    Beam i has bearing ``start_angle + i * angular_res``; a reading ``>= max_range`` is a no-return.
    The pose kept is ``robot_x robot_y robot_theta``.
``VERTEX_SE2 id x y theta`` / ``VERTEX2 id x y theta``
    The corrected pose of the next laser line; it replaces the pose written in that line.
``EDGE_SE2 i j …`` / ``EDGE2 i j …`` after a ``#LOOP EDGES`` comment
    Vertices i and j were seen at the same place: kept, mapped to scan indices, as extra ground
    truth.  Edges in any other section (e.g. ``#SEQUENTIAL EDGES``) are odometry and skipped.

Every other record (``ODOM``, ``NEFF``, ``PARAM``, ``SYNC``, ``#`` comments, …) is skipped; a
line that does not start with an upper-case message name is garbage, a malformed line.

Readings: NaN, inf, negative or zero ranges are *invalid* (counted in ``n_invalid``); finite
readings at or beyond the maximum range are *no-return* (counted in ``n_no_return``).  Both are
kept in ``ranges`` as read; the feature code decides what they mean.  A scan that has no valid
return at all is kept (a real view with few bits) and counted in ``n_empty_scans``.

Malformed lines — too few fields, fewer ranges than announced, non-numeric values, a beam count
or beam geometry different from the log's first scan, a loop edge naming an unknown vertex — raise
:class:`~bmmplace.errors.DataError` with the file and line number, unless
``on_bad_input="skip"``: then the line is skipped and recorded in ``skipped``.  Timestamps out of
order are counted (``n_unordered_timestamps``), never fatal: the order in the file is the truth.
"""

from __future__ import annotations

import array
import gzip
import io
import logging
import math
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bmmplace.config import Config
from bmmplace.errors import ConfigError, DataError, setting

log = logging.getLogger(__name__)

_DEFAULTS = Config()  # the reader's defaults are the config schema's

LASER_KEYWORDS = ("FLASER", "ROBOTLASER1")
VERTEX_KEYWORDS = ("VERTEX_SE2", "VERTEX2")
EDGE_KEYWORDS = ("EDGE_SE2", "EDGE2")
_SNIFF_LINES = 5000  # is_laser_log looks this far for a laser line
_GEOMETRY_TOL = 1e-6  # radians: ROBOTLASER1 beam geometry must match the first scan's
# A record starts with an upper-case message name (FLASER, ODOM, VERTEX_SE2, ...); a line that
# does not is garbage (a torn write, binary junk), a malformed line rather than a record to skip.
_RECORD_NAME = re.compile(r"[A-Z][A-Z0-9_]*\Z")


@dataclass
class LaserLog:
    """One laser log as arrays, scans in file order.

    Attributes:
        path: the file read.
        ranges: float32 (n_scans, n_beams), metres, as read (invalid and no-return included).
        angles: float64 (n_beams,), bearing of each beam relative to the robot heading, radians,
            counter-clockwise (beam 0 is the rightmost).
        max_range: float32 (n_scans,), a reading at or beyond this is a no-return.
        poses: float64 (n_scans, 3), x, y, theta: the corrected pose (the VERTEX line before the
            scan if any, else the pose written in the laser line).
        timestamps: float64 (n_scans,), seconds, NaN where the line has none.
        line_numbers: int64 (n_scans,), 1-based line of each scan in the (decompressed) file.
        loop_edges: int64 (n_edges, 2), pairs of scan indices joined by ``#LOOP EDGES``.
        n_invalid: readings that are NaN, inf, negative or zero.
        n_no_return: readings at or beyond the maximum range.
        n_unordered_timestamps: scans whose timestamp is earlier than the previous scan's.
        skipped: (line number, reason) of each line skipped under ``on_bad_input="skip"``.
        n_empty_scans: scans without a single valid return (kept, not an error).
        format: ``"FLASER"`` or ``"ROBOTLASER1"``.
    """

    path: str
    ranges: np.ndarray
    angles: np.ndarray
    max_range: np.ndarray
    poses: np.ndarray
    timestamps: np.ndarray
    line_numbers: np.ndarray
    loop_edges: np.ndarray
    n_invalid: int
    n_no_return: int
    n_unordered_timestamps: int
    skipped: list = field(default_factory=list)
    n_empty_scans: int = 0
    format: str = ""

    @property
    def n_scans(self) -> int:
        return int(self.ranges.shape[0])


def _open_text(path: Path):
    """Open ``path`` as text, decompressing gzip when the content starts with its magic bytes."""
    try:
        with open(path, "rb") as fh:
            magic = fh.read(2)
    except IsADirectoryError as err:
        raise DataError("is a folder, not a laser log", path=path, hint="give the log file itself") from err
    except OSError as err:
        raise DataError(
            f"cannot read the laser log: {err.strerror or err}", path=path, hint="check the path and its permissions"
        ) from err
    raw = gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")
    return io.TextIOWrapper(raw, encoding="utf-8", errors="replace")


def is_laser_log(path) -> bool:
    """Whether ``path`` looks like a CARMEN / g2o laser log, judged from its content.

    True when a ``FLASER`` or ``ROBOTLASER1`` line occurs among the first 5,000 lines (plain or
    gzip).  A missing, unreadable or binary file is simply not a laser log (False).
    """
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with _open_text(p) as fh:
            for i, line in enumerate(fh):
                if i >= _SNIFF_LINES:
                    break
                if "\x00" in line:
                    return False
                head = line.split(None, 1)
                if head and head[0] in LASER_KEYWORDS:
                    return True
    except (OSError, EOFError, DataError, gzip.BadGzipFile, zlib.error):
        return False
    return False


class _Bad(Exception):
    """A malformed line: the reason, reported with the file and line number by the reader."""


def _floats(tokens, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        for tok in tokens:
            try:
                float(tok)
            except ValueError:
                raise _Bad(f"{what}: {tok!r} is not a number") from None
        raise _Bad(f"{what}: not numbers") from None


def _flaser_angles(n: int) -> np.ndarray:
    step = math.pi / n if n in (180, 360) else math.pi / max(n - 1, 1)
    return -math.pi / 2 + step * np.arange(n, dtype=np.float64)


def _parse_flaser(tok, flaser_max_range):
    if len(tok) < 2:
        raise _Bad("FLASER line without a beam count")
    try:
        n = int(tok[1])
    except ValueError:
        raise _Bad(f"FLASER beam count {tok[1]!r} is not an integer") from None
    if n <= 0:
        raise _Bad(f"FLASER announces {n} beams")
    if len(tok) < 2 + n:
        raise _Bad(f"FLASER announces {n} ranges but has {len(tok) - 2}")
    if len(tok) < 2 + n + 6:
        raise _Bad(f"FLASER has {len(tok)} fields, needs at least {n + 8} (ranges and 6 pose values)")
    r = _floats(tok[2 : 2 + n], "FLASER range")
    pose = _floats(tok[2 + n : 5 + n], "FLASER pose")
    ts = _timestamp(tok, 8 + n)
    return r, _flaser_angles(n), float(flaser_max_range), pose, ts


def _parse_robotlaser(tok):
    if len(tok) < 9:
        raise _Bad(f"ROBOTLASER1 has {len(tok)} fields, needs at least 9 before the ranges")
    head = _floats(tok[2:7], "ROBOTLASER1 header")
    try:
        n = int(tok[8])
    except ValueError:
        raise _Bad(f"ROBOTLASER1 beam count {tok[8]!r} is not an integer") from None
    if n <= 0:
        raise _Bad(f"ROBOTLASER1 announces {n} beams")
    if len(tok) < 10 + n:
        raise _Bad(f"ROBOTLASER1 announces {n} ranges but has {max(len(tok) - 9, 0)} fields after the count")
    r = _floats(tok[9 : 9 + n], "ROBOTLASER1 range")
    try:
        n_rem = int(tok[9 + n])
    except ValueError:
        raise _Bad(f"ROBOTLASER1 remission count {tok[9 + n]!r} is not an integer") from None
    if n_rem < 0:
        raise _Bad(f"ROBOTLASER1 announces {n_rem} remissions")
    k = 10 + n + n_rem  # first field of the laser pose
    if len(tok) < k + 6:
        raise _Bad(f"ROBOTLASER1 has {len(tok)} fields, needs at least {k + 6} (ranges, remissions, poses)")
    pose = _floats(tok[k + 3 : k + 6], "ROBOTLASER1 robot pose")
    start, _fov, res, max_range = head[0], head[1], head[2], head[3]
    if not (math.isfinite(max_range) and max_range > 0):
        raise _Bad(f"ROBOTLASER1 maximum range {max_range!r} is not a positive number")
    angles = start + res * np.arange(n, dtype=np.float64)
    ts = _timestamp(tok, k + 11)
    return r, angles, float(max_range), pose, ts


def _timestamp(tok, i) -> float:
    if len(tok) <= i:
        return math.nan
    try:
        return float(tok[i])
    except ValueError:
        return math.nan


class _ScanStore:
    """The scans read so far, growing with the log without holding a Python object per scan.

    Ranges are parsed as float64 into a staging block of ``_STAGE`` scans; a full block has its
    readings counted (invalid, no-return, empty scans: in float64, on the values as read) and
    is appended, as float32, to an ``array.array``, which grows in place (``realloc``, a
    ``mremap`` for large buffers: no copy) and becomes the final array without a copy
    (``np.frombuffer``).  So reading a log holds its float32 ranges and one block, where lists
    of per-scan float64 arrays stacked at the end held about five times as much.
    """

    _STAGE = 2048

    def __init__(self, n_beams: int):
        self.n_beams = n_beams
        self.n = 0
        self._block = np.empty((self._STAGE, n_beams), np.float64)
        self._block_mr = np.empty(self._STAGE, np.float64)
        self._k = 0  # scans in the staging block
        self._ranges = array.array("f")
        self._max_range = array.array("d")
        self._poses = array.array("d")
        self._stamps = array.array("d")
        self._lines = array.array("q")
        self.n_invalid = 0
        self.n_no_return = 0
        self.n_empty = 0

    def add(self, r: np.ndarray, mr: float, pose: np.ndarray, ts: float, lineno: int) -> None:
        self._block[self._k] = r
        self._block_mr[self._k] = mr
        self._k += 1
        self.n += 1
        self._max_range.append(mr)
        self._poses.extend(pose.tolist())
        self._stamps.append(ts)
        self._lines.append(lineno)
        if self._k == self._STAGE:
            self._flush()

    def _flush(self) -> None:
        R, mr = self._block[: self._k], self._block_mr[: self._k]
        finite = np.isfinite(R)
        invalid = ~finite | (np.where(finite, R, 1.0) <= 0)
        no_return = ~invalid & (R >= mr[:, None])
        self.n_invalid += int(np.count_nonzero(invalid))
        self.n_no_return += int(np.count_nonzero(no_return))
        self.n_empty += int(np.count_nonzero(np.all(invalid | no_return, axis=1)))
        self._ranges.frombytes(R.astype(np.float32).tobytes())
        self._k = 0

    def arrays(self):
        """(ranges float32 (n, beams), max_range float64, poses (n, 3), timestamps, line numbers)."""
        self._flush()
        self._block = self._block_mr = None

        def final(buf, dtype, shape):
            return np.frombuffer(buf, dtype=dtype).reshape(shape) if len(buf) else np.zeros(shape, dtype)

        return (
            final(self._ranges, np.float32, (self.n, self.n_beams)),
            final(self._max_range, np.float64, (self.n,)),
            final(self._poses, np.float64, (self.n, 3)),
            final(self._stamps, np.float64, (self.n,)),
            final(self._lines, np.int64, (self.n,)),
        )


def read_laser_log(
    path,
    *,
    on_bad_input: str = _DEFAULTS.dataset.on_bad_input,
    flaser_max_range: float = _DEFAULTS.extract.laser.flaser_max_range,
) -> LaserLog:
    """Read a CARMEN / g2o laser log (plain or gzip) into a :class:`LaserLog`.

    Args:
        path: the log file.
        on_bad_input: ``"fail"`` raises :class:`DataError` at the first malformed line (with its
            file and line number); ``"skip"`` skips it, counts it and records it in ``skipped``.
        flaser_max_range: FLASER lines carry no maximum range; a reading at or beyond this many
            metres is a no-return (the Intel log writes 81.83 m).  ROBOTLASER1 lines use their own.

    Raises:
        DataError: unreadable file, a malformed line (``on_bad_input="fail"``), or no scans.
        ConfigError: a bad ``on_bad_input`` or ``flaser_max_range``.
    """
    if on_bad_input not in ("fail", "skip"):
        raise ConfigError(
            f"on_bad_input must be fail or skip, not {on_bad_input!r}",
            hint=f"e.g. {setting('dataset.on_bad_input', 'skip')}",
        )
    if not (isinstance(flaser_max_range, (int, float)) and math.isfinite(flaser_max_range) and flaser_max_range > 0):
        raise ConfigError(
            f"flaser_max_range must be a positive number of metres, not {flaser_max_range!r}",
            hint="e.g. 81.0 for the Intel log",
        )
    p = Path(path)
    if not p.exists():
        raise DataError("no such laser log", path=p, hint="check the path (dataset.path)")

    store: _ScanStore | None = None
    angles = None
    fmt = None
    skipped: list[tuple[int, str]] = []
    vertex_of_scan: dict[int, int] = {}  # g2o vertex id -> scan index
    pending_vertex = None  # (id, pose) waiting for its scan
    raw_edges: list[tuple[int, int, int]] = []  # (line, i, j) in vertex ids
    in_loop = False

    def bad(lineno: int, reason: str):
        if on_bad_input == "skip":
            skipped.append((lineno, reason))
            return
        raise DataError(reason, path=p, line=lineno, hint="fix or delete the line, or set dataset.on_bad_input: skip")

    try:
        fh = _open_text(p)
        with fh:
            for lineno, line in enumerate(fh, start=1):
                tok = line.split()
                if not tok:
                    continue
                key = tok[0]
                if key.startswith("#"):
                    text = line.strip().lstrip("#").strip().upper()
                    if text.endswith("EDGES"):  # section header: #LOOP EDGES, #SEQUENTIAL EDGES
                        in_loop = text.startswith("LOOP")
                    continue
                try:
                    if not _RECORD_NAME.match(key):
                        raise _Bad(f"not a log record: {key[:20]!r} is not a message name such as FLASER")
                    if key in LASER_KEYWORDS:
                        if key == "FLASER":
                            r, ang, mr, pose, ts = _parse_flaser(tok, flaser_max_range)
                        else:
                            r, ang, mr, pose, ts = _parse_robotlaser(tok)
                        if angles is None:
                            angles, fmt = ang, key
                        elif len(ang) != len(angles):
                            raise _Bad(f"{key} has {len(ang)} beams, the log's first scan has {len(angles)}")
                        elif np.max(np.abs(ang - angles)) > _GEOMETRY_TOL:
                            raise _Bad(f"{key} beam angles differ from the log's first scan")
                        if store is None:
                            store = _ScanStore(len(angles))
                        if pending_vertex is not None:
                            vertex_of_scan[pending_vertex[0]] = store.n
                            pose = pending_vertex[1]
                            pending_vertex = None
                        store.add(r, mr, pose, ts, lineno)
                    elif key in VERTEX_KEYWORDS:
                        if len(tok) < 5:
                            raise _Bad(f"{key} has {len(tok)} fields, needs 5 (id x y theta)")
                        try:
                            vid = int(tok[1])
                        except ValueError:
                            raise _Bad(f"{key} id {tok[1]!r} is not an integer") from None
                        pending_vertex = (vid, _floats(tok[2:5], f"{key} pose"))
                    elif key in EDGE_KEYWORDS and in_loop:
                        if len(tok) < 3:
                            raise _Bad(f"{key} has {len(tok)} fields, needs at least 3 (i j …)")
                        try:
                            raw_edges.append((lineno, int(tok[1]), int(tok[2])))
                        except ValueError:
                            raise _Bad(f"{key} vertex ids {tok[1]!r} {tok[2]!r} are not integers") from None
                except _Bad as why:
                    bad(lineno, str(why))
    except (OSError, EOFError, gzip.BadGzipFile, zlib.error) as err:
        raise DataError(
            f"cannot read the laser log: {err}", path=p, hint="the file may be truncated or not gzip; re-download it"
        ) from err

    if store is None:
        raise DataError(
            "no laser scans (FLASER or ROBOTLASER1 lines) in the file", path=p, hint="give a CARMEN or g2o laser log"
        )

    edges = []
    for lineno, i, j in raw_edges:
        if i in vertex_of_scan and j in vertex_of_scan:
            edges.append((vertex_of_scan[i], vertex_of_scan[j]))
        else:
            missing = i if i not in vertex_of_scan else j
            bad(lineno, f"loop edge names vertex {missing}, which precedes no scan")

    ranges, mr, poses, ts, lines = store.arrays()
    t_ok = ts[np.isfinite(ts)]
    n_unordered = int(np.count_nonzero(np.diff(t_ok) < 0))

    out = LaserLog(
        path=str(p),
        ranges=ranges,
        angles=np.asarray(angles, dtype=np.float64),
        max_range=mr.astype(np.float32),
        poses=poses,
        timestamps=ts,
        line_numbers=lines,
        loop_edges=np.asarray(edges, dtype=np.int64).reshape(-1, 2),
        n_invalid=store.n_invalid,
        n_no_return=store.n_no_return,
        n_unordered_timestamps=n_unordered,
        skipped=skipped,
        n_empty_scans=store.n_empty,
        format=fmt or "",
    )
    log.info(
        "%s: %d %s scans of %d beams, %d loop edges, %d invalid and %d no-return readings",
        p,
        out.n_scans,
        out.format,
        len(out.angles),
        len(out.loop_edges),
        out.n_invalid,
        out.n_no_return,
    )
    if out.n_empty_scans:
        log.warning("%s: %d scans have no valid return", p, out.n_empty_scans)
    if n_unordered:
        log.warning("%s: %d timestamps are earlier than the one before; keeping file order", p, n_unordered)
    if skipped:
        log.warning(
            "%s: skipped %d malformed lines (first at line %d: %s)", p, len(skipped), skipped[0][0], skipped[0][1]
        )
    return out
