#!/usr/bin/env python3
"""Simulate the shipped multi-sensor sample: two traversals of one small indoor floor.

No real log with two cameras and a 2D laser can be shipped, so this script makes one.  A robot
drives twice around a corridor loop (rooms, doorways, a hall, a long side corridor, a dead-end
stub) and logs, at every view,

* camera1, looking ahead, and camera2, looking 90 degrees to the left (like the paper's camera 1
  looking into the hallway and camera 2 looking onto its side, Figs. 2 and 3);
* a 180-beam 2D laser (-90..+89 degrees, 1 degree apart) written as CARMEN ``FLASER`` lines,
  with range noise, dropouts and "no return" beyond the sensor's range written as 81.83;
* the ground-truth pose.

The first traversal is the reference sequence, the second the working sequence: it runs
offset sideways, with heading noise and a different lighting.  The images come from a
column-wise raycaster (one ray per image column against the wall segments, the wall texture
sampled where the ray hits, scaled by distance; flat floor and ceiling).  Every wall carries
procedurally drawn posters, notices, gratings, mosaics and doors, each one different, so
that SIFT finds stable features.

The output layout is what the ``sequences`` dataset reader expects (see data_samples/README.md):

    OUT/map.png                          top view of the floor and both routes
    OUT/{reference,working}/poses.csv    view,timestamp,x,y,theta
    OUT/{reference,working}/laser.log    one FLASER line per view
    OUT/{reference,working}/camera1/<f"{t:012.6f}">.jpg
    OUT/{reference,working}/camera2/<f"{t:012.6f}">.jpg

The same seed gives byte-identical files.  Only numpy, OpenCV and tqdm are used.

Usage:
    python scripts/make_sample.py --out data_samples/floor --seed 0
"""

from __future__ import annotations

import argparse
import logging
import math
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from bmmplace.errors import BmmError, ConfigError, RunError

log = logging.getLogger(__name__)

# --- the floor plan --------------------------------------------------------------------------
# The free space is carved out of a solid occupancy grid as axis-aligned rectangles (metres);
# the walls are the boundary between free and solid cells.  The route is the centre line of a
# 2.5 m wide corridor loop, 28 m x 12 m, driven counter-clockwise from (2, 0) heading east.
GRID_M = 0.25  # occupancy cell size
GRID_BOUNDS = (-16.0, -11.0, 46.0, 20.0)  # x0, y0, x1, y1 of the grid
FREE = [
    (-1.25, -1.25, 29.25, 1.25),  # south corridor
    (26.75, -1.25, 29.25, 13.25),  # east corridor
    (-14.0, 10.75, 29.25, 13.25),  # north corridor, running on 13 m west of the loop
    (-1.25, -1.25, 1.25, 13.25),  # west corridor
    (3.0, -6.5, 9.0, -1.5),  # room A (office), south of the south corridor
    (5.0, -1.5, 6.0, -1.25),  #   its door
    (9.5, -4.0, 12.0, -1.5),  # room B (store)
    (10.25, -1.5, 11.25, -1.25),  #   its door
    (19.5, -9.0, 25.0, -1.5),  # hall C
    (20.5, -1.5, 24.0, -1.25),  #   its wide opening
    (29.25, 5.0, 44.0, 7.0),  # branch corridor east, longer than the laser's range
    (20.0, 2.5, 26.75, 4.25),  # dead-end stub into the central block
    (8.0, 5.0, 16.0, 10.5),  # room D inside the central block
    (11.0, 10.5, 12.5, 10.75),  #   its door, off the north corridor
    (3.0, 13.5, 7.0, 17.5),  # office E, north of the north corridor
    (4.5, 13.25, 5.5, 13.5),  #   its door
    (7.25, 13.5, 11.0, 17.5),  # office F
    (9.0, 13.25, 10.0, 13.5),  #   its door
    (22.0, 13.25, 25.0, 14.5),  # shallow alcove
    (-7.0, 3.0, -1.5, 8.0),  # room G, west of the west corridor
    (-1.5, 5.0, -1.25, 6.5),  #   its door
]
SOLID = [
    (21.5, -5.5, 22.0, -5.0),  # pillars in hall C
    (23.0, -7.5, 23.5, -7.0),
    (14.5, 6.0, 15.5, 9.0),  # cabinet in room D
    (-1.25, 9.0, -1.0, 10.0),  # low cupboard against the west corridor's wall
]
ROUTE_CORNERS = [(0.0, 0.0), (28.0, 0.0), (28.0, 12.0), (0.0, 12.0)]
ROUTE_START = (2.0, 0.0)
CORNER_RADIUS = 1.0

# --- the sensors -----------------------------------------------------------------------------
WALL_HEIGHT = 2.6  # m, floor to ceiling
CAMERA_HEIGHT = 1.2  # m above the floor
FOV_DEG = 65.0  # horizontal field of view of both cameras
CAMERAS = {"camera1": 0.0, "camera2": math.pi / 2}  # mounting yaw: ahead, to the left
TEX_RES = 160  # wall texels per metre
MIP_LEVELS = 6
SEG_PAD = 32  # texels of plain padding between segments in the texture atlas
LASER_BEAMS = 180
LASER_ANGLES = np.deg2rad(np.arange(-90, 90, 1.0))
LASER_MAX_RANGE = 10.0  # m; a return beyond it is no return
LASER_NO_RETURN = 81.83  # what a CARMEN log writes for no return (as in the Intel log)
LASER_SIGMA = 0.015  # m, range noise
LASER_DROPOUT = 0.005  # probability that a beam returns nothing
VIEW_PERIOD = 0.5  # s between views
WORKING_START = 300.0  # s, the working run's first timestamp

# The two traversals.  Offsets are to the right of the direction of travel (metres).
RUNS = {
    "reference": dict(
        t0=0.0,
        phase=0.0,
        offset=0.0,
        offset_jitter=0.02,
        heading_sigma_deg=1.0,
        gain=1.0,
        bias=0.0,
        falloff_m=10.0,
        gradient=(0.0, 0.0),
        tint=(1.0, 1.0, 1.0),
        stream=1,
    ),
    "working": dict(
        t0=WORKING_START,
        phase=0.5,
        offset=0.4,
        offset_jitter=0.03,
        heading_sigma_deg=2.5,
        gain=0.75,
        bias=22.0,
        falloff_m=7.0,
        gradient=(-0.25, 0.12),
        tint=(0.90, 0.97, 1.06),
        stream=2,
    ),
}
WORKING_OFFSET_M = RUNS["working"]["offset"]


# --- geometry --------------------------------------------------------------------------------
@dataclass
class World:
    """Wall segments (free space on their right when walking from p0 along d) and textures."""

    p0: np.ndarray  # (S, 2) start points
    d: np.ndarray  # (S, 2) unit directions
    length: np.ndarray  # (S,) metres
    normal: np.ndarray  # (S, 2) unit normals pointing into free space
    offset: np.ndarray  # (S,) first atlas column of each segment
    mips: list  # texture atlas, level 0 = TEX_RES texels per metre, then halved


def occupancy_grid() -> tuple[np.ndarray, float, float]:
    x0, y0, x1, y1 = GRID_BOUNDS
    nx, ny = round((x1 - x0) / GRID_M), round((y1 - y0) / GRID_M)
    solid = np.ones((ny, nx), dtype=bool)

    def cells(r):
        return (
            slice(round((r[1] - y0) / GRID_M), round((r[3] - y0) / GRID_M)),
            slice(round((r[0] - x0) / GRID_M), round((r[2] - x0) / GRID_M)),
        )

    for r in FREE:
        solid[cells(r)] = False
    for r in SOLID:
        solid[cells(r)] = True
    return solid, x0, y0


def wall_segments(solid: np.ndarray, x0: float, y0: float) -> list[tuple]:
    """Maximal straight runs of the free/solid boundary, as (p0, p1) with free space on the right."""
    segs = []
    ny, nx = solid.shape
    # vertical boundaries at x = x0 + i*GRID_M between columns i-1 and i
    for i in range(1, nx):
        left_free = ~solid[:, i - 1] & solid[:, i]  # wall faces -x
        right_free = solid[:, i - 1] & ~solid[:, i]  # wall faces +x
        x = x0 + i * GRID_M
        for mask, facing in ((left_free, -1), (right_free, +1)):
            for a, b in _runs(mask):
                ya, yb = y0 + a * GRID_M, y0 + b * GRID_M
                # normal n = (facing, 0); direction d = (-n_y, n_x) = (0, facing)
                segs.append(((x, ya), (x, yb)) if facing > 0 else ((x, yb), (x, ya)))
    for j in range(1, ny):
        below_free = ~solid[j - 1, :] & solid[j, :]  # wall faces -y
        above_free = solid[j - 1, :] & ~solid[j, :]  # wall faces +y
        y = y0 + j * GRID_M
        for mask, facing in ((below_free, -1), (above_free, +1)):
            for a, b in _runs(mask):
                xa, xb = x0 + a * GRID_M, x0 + b * GRID_M
                # normal (0, facing); direction (-facing, 0)
                segs.append(((xb, y), (xa, y)) if facing > 0 else ((xa, y), (xb, y)))
    return segs


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(m))
    return list(zip(edges[0::2], edges[1::2]))


def cast(world: World, origin: np.ndarray, rays: np.ndarray):
    """Nearest front-facing wall along each ray: (t, segment, u) with origin + t*ray on it.

    ``rays`` need not be unit vectors; t is in units of the ray's length (for camera rays of
    the form forward + k*right it is the depth along the optical axis).
    """
    w = world.p0 - origin  # (S, 2)
    d = world.d
    denom = rays[:, None, 0] * d[None, :, 1] - rays[:, None, 1] * d[None, :, 0]
    w_x_d = w[:, 0] * d[:, 1] - w[:, 1] * d[:, 0]
    w_x_r = w[None, :, 0] * rays[:, None, 1] - w[None, :, 1] * rays[:, None, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = w_x_d[None, :] / denom
        u = w_x_r / denom
    front = (rays @ world.normal.T) < 0
    eps = 1e-6
    ok = front & (t > eps) & (u >= -eps) & (u <= world.length[None, :] + eps)
    t = np.where(ok, t, np.inf)
    k = np.argmin(t, axis=1)
    rows = np.arange(len(rays))
    return t[rows, k], k, np.clip(u[rows, k], 0.0, world.length[k])


# --- wall textures ---------------------------------------------------------------------------
PAINTS = [
    (200, 205, 210),
    (185, 200, 215),
    (170, 190, 200),
    (205, 200, 190),
    (190, 210, 200),
    (215, 215, 215),
    (160, 175, 185),
    (200, 190, 210),
]  # BGR wall paints
LETTERS = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789"


def _row(z: float) -> int:
    """Texture row of height z (m) above the floor; row 0 is the ceiling."""
    return int(round((WALL_HEIGHT - z) * TEX_RES))


def _colour(rng, lo=0, hi=255) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(lo, hi, 3))


def _draw_blobs(rng, img):
    h, w = img.shape[:2]
    img[:] = _colour(rng, 150, 255)
    for _ in range(int(rng.integers(6, 16))):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        ax = (int(rng.integers(4, max(6, w // 4))), int(rng.integers(4, max(6, h // 4))))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, _colour(rng), -1, cv2.LINE_AA)


def _draw_shapes(rng, img):
    h, w = img.shape[:2]
    img[:] = _colour(rng, 0, 255)
    for _ in range(int(rng.integers(5, 12))):
        n = int(rng.integers(3, 7))
        cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(8, max(10, min(w, h) / 3))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        pts = np.stack([cx + r * np.cos(ang), cy + r * np.sin(ang)], 1).astype(np.int32)
        if rng.random() < 0.7:
            cv2.fillPoly(img, [pts], _colour(rng), cv2.LINE_AA)
        else:
            cv2.polylines(img, [pts], True, _colour(rng), int(rng.integers(2, 6)), cv2.LINE_AA)


def _draw_text(rng, img, paper=None):
    h, w = img.shape[:2]
    img[:] = paper if paper is not None else _colour(rng, 215, 255)
    ink = _colour(rng, 0, 90)
    y = int(rng.integers(14, 26))
    title = "".join(rng.choice(list(LETTERS), int(rng.integers(3, 8))))
    cv2.putText(
        img, title, (6, y), cv2.FONT_HERSHEY_DUPLEX, float(rng.uniform(0.7, 1.1)), _colour(rng, 0, 160), 2, cv2.LINE_AA
    )
    y += int(rng.integers(14, 24))
    while y < h - 6:
        line = "".join(rng.choice(list(LETTERS + "   "), int(rng.integers(6, 24))))
        cv2.putText(img, line, (6, y), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.35, 0.55)), ink, 1, cv2.LINE_AA)
        y += int(rng.integers(11, 18))


def _draw_grating(rng, img):
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    if rng.random() < 0.5:  # straight grating at a random angle and period
        a = rng.uniform(0, np.pi)
        phase = (xx * np.cos(a) + yy * np.sin(a)) / rng.uniform(8, 26)
    else:  # rings about a random centre
        phase = np.hypot(xx - rng.uniform(0, w), yy - rng.uniform(0, h)) / rng.uniform(8, 22)
    s = 0.5 + 0.5 * np.sin(2 * np.pi * phase)
    c0, c1 = np.array(_colour(rng, 0, 120)), np.array(_colour(rng, 140, 255))
    img[:] = (c0 + s[..., None] * (c1 - c0)).astype(np.uint8)
    for _ in range(int(rng.integers(1, 4))):  # a few marks break the grating's repetition
        cv2.circle(
            img,
            (int(rng.integers(0, w)), int(rng.integers(0, h))),
            int(rng.integers(6, 20)),
            _colour(rng),
            -1,
            cv2.LINE_AA,
        )


def _draw_mosaic(rng, img):
    h, w = img.shape[:2]
    cell = int(rng.integers(10, 26))
    for y in range(0, h, cell):
        for x in range(0, w, cell):
            img[y : y + cell, x : x + cell] = _colour(rng)


def _draw_notices(rng, img):
    h, w = img.shape[:2]
    img[:] = (60, 110, 160)  # cork board
    for _ in range(int(rng.integers(3, 7))):
        pw, ph = int(rng.integers(30, max(31, w // 2))), int(rng.integers(40, max(41, h // 2)))
        x, y = int(rng.integers(0, max(1, w - pw))), int(rng.integers(0, max(1, h - ph)))
        sheet = np.zeros((ph, pw, 3), np.uint8)
        _draw_text(rng, sheet, paper=_colour(rng, 200, 255))
        img[y : y + ph, x : x + pw] = sheet[: h - y, : w - x]
        cv2.circle(img, (x + pw // 2, y + 4), 3, _colour(rng), -1, cv2.LINE_AA)


def _draw_picture(rng, img):
    h, w = img.shape[:2]
    sky, ground = np.array(_colour(rng, 120, 255)), np.array(_colour(rng, 0, 140))
    horizon = int(rng.uniform(0.3, 0.7) * h)
    img[:horizon] = sky
    img[horizon:] = ground
    for _ in range(int(rng.integers(3, 8))):
        cv2.circle(
            img,
            (int(rng.integers(0, w)), int(rng.integers(0, h))),
            int(rng.integers(8, max(10, h // 3))),
            _colour(rng),
            -1,
            cv2.LINE_AA,
        )
    img[:] = cv2.GaussianBlur(img, (0, 0), 1.5)


DRAWERS = [_draw_blobs, _draw_shapes, _draw_text, _draw_grating, _draw_mosaic, _draw_notices, _draw_picture]


def segment_texture(rng, length_m: float) -> np.ndarray:
    """A wall: paint, skirting board, then framed items (panels) side by side, each different."""
    h, w = _row(0.0), max(1, int(math.ceil(length_m * TEX_RES)))
    paint = np.array(PAINTS[int(rng.integers(len(PAINTS)))], np.float32)
    mottle = cv2.resize(
        rng.normal(0, 1, (max(2, h // 48), max(2, w // 48))).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC
    )
    img = np.clip(paint[None, None, :] + 6.0 * mottle[..., None], 0, 255).astype(np.uint8)
    img[_row(0.10) :] = (40, 45, 50)  # skirting board
    if rng.random() < 0.4:  # dado rail
        img[_row(1.0) - 3 : _row(1.0) + 3] = _colour(rng, 60, 140)
    x = int(rng.uniform(0.05, 0.3) * TEX_RES)
    while x < w - 0.3 * TEX_RES:
        if rng.random() < 0.08:  # a closed door
            dw = int(0.9 * TEX_RES)
            if x + dw > w:
                break
            top = _row(2.05)
            door = _colour(rng, 40, 200)
            cv2.rectangle(img, (x, top), (x + dw, _row(0.0) - 1), (30, 30, 30), -1)
            cv2.rectangle(img, (x + 5, top + 5), (x + dw - 5, _row(0.0) - 1), door, -1)
            cv2.rectangle(img, (x + 16, top + 20), (x + dw - 16, _row(1.2)), tuple(int(c * 0.8) for c in door), 3)
            cv2.circle(img, (x + dw - 18, _row(1.0)), 5, (170, 170, 170), -1, cv2.LINE_AA)
            plate = np.zeros((_row(1.45) - _row(1.6), int(0.3 * TEX_RES), 3), np.uint8)
            _draw_text(rng, plate)  # room sign
            img[_row(1.6) : _row(1.45), x + 24 : x + 24 + plate.shape[1]] = plate
            if rng.random() < 0.6:  # a notice taped on it
                sheet = np.zeros((_row(0.95) - _row(1.35), int(0.25 * TEX_RES), 3), np.uint8)
                DRAWERS[int(rng.integers(len(DRAWERS)))](rng, sheet)
                sx = x + int(rng.integers(20, dw - 20 - sheet.shape[1]))
                img[_row(1.35) : _row(0.95), sx : sx + sheet.shape[1]] = sheet
            x += dw + int(rng.uniform(0.1, 0.5) * TEX_RES)
            continue
        iw = int(rng.uniform(0.35, 0.9) * TEX_RES)
        iw = min(iw, w - x - 4)
        if iw < int(0.2 * TEX_RES):
            break
        z_top = rng.uniform(1.6, 2.2)
        z_bot = rng.uniform(0.75, min(1.3, z_top - 0.35))
        top, bot = _row(z_top), _row(z_bot)
        item = np.zeros((bot - top, iw, 3), np.uint8)
        DRAWERS[int(rng.integers(len(DRAWERS)))](rng, item)
        frame = int(rng.integers(2, 8))
        cv2.rectangle(img, (x - frame, top - frame), (x + iw + frame - 1, bot + frame - 1), _colour(rng, 0, 80), -1)
        img[top:bot, x : x + iw] = item
        x += iw + frame * 2 + int(rng.uniform(0.05, 0.45) * TEX_RES)
    return img


def build_world(rng) -> World:
    solid, x0, y0 = occupancy_grid()
    segs = wall_segments(solid, x0, y0)
    p0 = np.array([s[0] for s in segs], float)
    p1 = np.array([s[1] for s in segs], float)
    length = np.linalg.norm(p1 - p0, axis=1)
    d = (p1 - p0) / length[:, None]
    normal = np.stack([d[:, 1], -d[:, 0]], 1)  # right of the direction: free space
    textures = [segment_texture(rng, L) for L in length]
    widths = np.array([t.shape[1] for t in textures])
    offset = np.concatenate([[0], np.cumsum(widths + SEG_PAD)[:-1]]) + SEG_PAD // 2
    atlas = np.full((_row(0.0), int(offset[-1] + widths[-1] + SEG_PAD), 3), 128, np.uint8)
    for o, t in zip(offset, textures):
        atlas[:, o : o + t.shape[1]] = t
    mips = [atlas]
    for _ in range(MIP_LEVELS - 1):
        mips.append(cv2.pyrDown(mips[-1]))
    return World(p0, d, length, normal, offset.astype(float), mips)


# --- the route -------------------------------------------------------------------------------
def route_polyline(step: float = 0.01) -> np.ndarray:
    """Dense points of the closed route: the corner rectangle with rounded corners, from the start."""
    corners = np.array(ROUTE_CORNERS, float)
    pts = []
    n = len(corners)
    for i in range(n):
        a, b, c = corners[i - 1], corners[i], corners[(i + 1) % n]
        din, dout = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        # straight part from the end of the previous arc to the start of this one
        start = a + din * CORNER_RADIUS
        end = b - din * CORNER_RADIUS
        m = max(2, int(np.linalg.norm(end - start) / step))
        pts.append(start + np.linspace(0, 1, m, endpoint=False)[:, None] * (end - start))
        # quarter arc (left turn) about centre = end + left(din) * R
        left = np.array([-din[1], din[0]])
        centre = end + left * CORNER_RADIUS
        a0 = math.atan2(-left[1], -left[0])
        turn = math.atan2(din[0] * dout[1] - din[1] * dout[0], din @ dout)
        m = max(2, int(abs(turn) * CORNER_RADIUS / step))
        ang = a0 + np.linspace(0, turn, m, endpoint=False)
        pts.append(centre + CORNER_RADIUS * np.stack([np.cos(ang), np.sin(ang)], 1))
    pts = np.concatenate(pts)
    k = int(np.argmin(np.linalg.norm(pts - np.array(ROUTE_START), axis=1)))
    return np.roll(pts, -k, axis=0)


def route_poses(views: int, run: dict, rng) -> np.ndarray:
    """(views, 3) poses x, y, theta: equal arc-length steps around the loop, offset sideways."""
    pts = route_polyline()
    closed = np.vstack([pts, pts[:1]])
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    total = s[-1]
    si = (np.arange(views) + run["phase"]) * total / views
    x, y = np.interp(si, s, closed[:, 0]), np.interp(si, s, closed[:, 1])
    ds = 0.05
    xa, ya = np.interp((si + ds) % total, s, closed[:, 0]), np.interp((si + ds) % total, s, closed[:, 1])
    xb, yb = np.interp((si - ds) % total, s, closed[:, 0]), np.interp((si - ds) % total, s, closed[:, 1])
    heading = np.arctan2(ya - yb, xa - xb)
    lateral = run["offset"] + rng.normal(0, run["offset_jitter"], views)
    x = x + lateral * np.sin(heading)  # right of heading = (sin, -cos)
    y = y - lateral * np.cos(heading)
    theta = heading + np.deg2rad(run["heading_sigma_deg"]) * rng.normal(0, 1, views)
    return np.stack([x, y, _wrap(theta)], 1)


def odometry(poses: np.ndarray, rng) -> np.ndarray:
    """Poses as wheel odometry would report them: noisy increments, integrated (drift)."""
    odom = np.empty_like(poses)
    odom[0] = poses[0]
    for i in range(1, len(poses)):
        x0, y0, t0 = poses[i - 1]
        dx, dy = poses[i, 0] - x0, poses[i, 1] - y0
        fx = math.cos(t0) * dx + math.sin(t0) * dy  # motion in the previous robot frame
        fy = -math.sin(t0) * dx + math.cos(t0) * dy
        dth = _wrap(poses[i, 2] - t0)
        dist = math.hypot(fx, fy)
        fx *= 1.0 + rng.normal(0, 0.02)
        fy += rng.normal(0, 0.01) * dist
        dth += 0.01 * dist + rng.normal(0, 0.01) * dist + rng.normal(0, 0.003)
        ox, oy, ot = odom[i - 1]
        odom[i] = (
            ox + math.cos(ot) * fx - math.sin(ot) * fy,
            oy + math.sin(ot) * fx + math.cos(ot) * fy,
            _wrap(ot + dth),
        )
    return odom


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# --- sensors ---------------------------------------------------------------------------------
def laser_scan(world: World, pose: np.ndarray, rng) -> np.ndarray:
    ang = pose[2] + LASER_ANGLES
    t, _, _ = cast(world, pose[:2], np.stack([np.cos(ang), np.sin(ang)], 1))
    r = t + rng.normal(0, LASER_SIGMA, LASER_BEAMS)
    none = (t > LASER_MAX_RANGE) | (rng.random(LASER_BEAMS) < LASER_DROPOUT)
    return np.where(none, LASER_NO_RETURN, np.maximum(r, 0.02))


def _bilinear(img: np.ndarray, ty: np.ndarray, tx: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    y, x = ty - 0.5, tx - 0.5
    y0, x0 = np.floor(y), np.floor(x)
    fy, fx = (y - y0)[..., None], (x - x0)[..., None]
    y0 = np.clip(y0.astype(np.int64), 0, h - 1)
    x0 = np.clip(x0.astype(np.int64), 0, w - 1)
    y1, x1 = np.minimum(y0 + 1, h - 1), np.minimum(x0 + 1, w - 1)
    a = img[y0, x0].astype(np.float32)
    b = img[y0, x1].astype(np.float32)
    c = img[y1, x0].astype(np.float32)
    e = img[y1, x1].astype(np.float32)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + e * fx) * fy


def render(world: World, pose: np.ndarray, yaw: float, size: tuple[int, int], run: dict, rng) -> np.ndarray:
    """One camera image (BGR uint8) by column-wise raycasting, lit as the run says."""
    W, H = size
    f = (W / 2) / math.tan(math.radians(FOV_DEG) / 2)
    cx, cy = W / 2, H / 2
    phi = pose[2] + yaw
    fwd = np.array([math.cos(phi), math.sin(phi)])
    right = np.array([math.sin(phi), -math.cos(phi)])
    k = (np.arange(W) + 0.5 - cx) / f
    rays = fwd[None, :] + k[:, None] * right[None, :]
    depth, seg, u = cast(world, pose[:2], rays)  # depth along the axis
    depth = np.minimum(depth, 200.0)
    tex_x = world.offset[seg] + u * TEX_RES
    # Texels per pixel decide the mip level: vertically depth/f*TEX_RES, horizontally the
    # step of tex_x between neighbouring columns (foreshortening on walls seen at a slant).
    vert = depth / f * TEX_RES
    step = np.abs(np.gradient(tex_x))
    same = np.ones(W, bool)
    same[1:-1] = (seg[:-2] == seg[1:-1]) & (seg[2:] == seg[1:-1])
    horiz = np.where(same, step, vert)
    level = np.clip(np.log2(np.maximum(np.maximum(vert, np.minimum(horiz, 4 * vert)), 1.0)), 0, MIP_LEVELS - 1)
    rows = np.arange(H) + 0.5
    z = CAMERA_HEIGHT + (cy - rows)[:, None] * depth[None, :] / f  # (H, W) height on the wall
    tex_y = (WALL_HEIGHT - z) * TEX_RES
    wall = (z >= 0) & (z <= WALL_HEIGHT)
    img = np.zeros((H, W, 3), np.float32)
    lo = np.floor(level).astype(int)
    frac = (level - lo)[None, :, None]
    for L in range(MIP_LEVELS):
        cols = np.flatnonzero((lo == L) | ((lo + 1 == L) & (frac[0, :, 0] > 0)))
        if cols.size == 0:
            continue
        s = 2.0**L
        sample = _bilinear(world.mips[L], tex_y[:, cols] / s, np.broadcast_to(tex_x[cols] / s, (H, cols.size)))
        wgt = np.where(lo[cols] == L, 1 - frac[0, cols, 0], frac[0, cols, 0])
        img[:, cols] += sample * wgt[None, :, None]
    # floor and ceiling: flat colours, darker with distance, with a little noise
    below = rows[:, None] - cy
    with np.errstate(divide="ignore"):
        d_floor = np.where(below > 0, CAMERA_HEIGHT * f / below, np.inf)
        d_ceil = np.where(below < 0, (WALL_HEIGHT - CAMERA_HEIGHT) * f / -below, np.inf)
    dist = np.where(wall, depth[None, :], np.where(z < 0, d_floor, d_ceil))
    dist = np.broadcast_to(dist, (H, W))
    flat = np.where((z < 0)[..., None], np.float32([95, 105, 115]), np.float32([205, 205, 200]))
    img = np.where(wall[..., None], img, flat)
    # lighting: corridor lights fall off with distance; the working run also has another
    # exposure (gain, bias), a colour cast and a gradient across the image
    shade = 0.45 + 0.55 * np.exp(-dist / run["falloff_m"])
    gx, gy = run["gradient"]
    xs = (np.arange(W) + 0.5) / W - 0.5
    ys = (np.arange(H) + 0.5) / H - 0.5
    shade = shade * (1 + gx * xs[None, :] + gy * ys[:, None])
    img = img * shade[..., None] * np.float32(run["tint"])[None, None, :]
    img = run["gain"] * img + run["bias"] + rng.normal(0, 1.5, (H, W, 1))
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# --- writing ---------------------------------------------------------------------------------
def stamp(t: float) -> str:
    """The file stem of a view's images: its timestamp, f"{t:012.6f}" (e.g. 00012.500000)."""
    return f"{t:012.6f}"


MARKER = "# bmmplace simulated sample"


def _check_replaceable(run_dir: Path) -> None:
    if not run_dir.exists():
        return
    logf = run_dir / "laser.log"
    try:
        first = logf.open().readline()
    except OSError:
        first = ""
    if not first.startswith(MARKER):
        raise RunError(
            "folder exists and is not a sample written by this script",
            path=run_dir,
            hint="choose another --out or delete the folder",
        )


def write_run(
    world: World,
    out: Path,
    name: str,
    views: int,
    size: tuple[int, int],
    fmt: str,
    quality: int,
    seed: int,
    progress: bool,
) -> tuple[Path, np.ndarray]:
    run = RUNS[name]
    rng = np.random.default_rng([seed, run["stream"]])
    poses = route_poses(views, run, rng)
    odom = odometry(poses, rng)
    times = run["t0"] + VIEW_PERIOD * np.arange(views)
    final = out / name
    _check_replaceable(final)
    tmp = out / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    for cam in CAMERAS:
        (tmp / cam).mkdir(parents=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 9]
    lines = [
        f"{MARKER}: run {name}, seed {seed}, {views} views, one FLASER line per view",
        f"# FLASER {LASER_BEAMS} beams from -90 to +89 deg, 1 deg apart; sensor range "
        f"{LASER_MAX_RANGE:g} m; no return written as {LASER_NO_RETURN}",
        "# pose = ground truth; odom = pose with simulated wheel-odometry drift",
        f"PARAM robot_front_laser_max {LASER_NO_RETURN} sim 0",
    ]
    csv = ["view,timestamp,x,y,theta"]
    for i in tqdm(range(views), desc=name, unit="view", disable=not progress):
        t = times[i]
        for cam, yaw in CAMERAS.items():
            img = render(world, poses[i], yaw, size, run, rng)
            path = tmp / cam / f"{stamp(t)}.{fmt}"
            if not cv2.imwrite(str(path), img, params):
                raise RunError("could not write image", path=path, hint="check the disk")
        r = laser_scan(world, poses[i], rng)
        x, y, th = poses[i]
        ox, oy, ot = odom[i]
        lines.append(
            f"FLASER {LASER_BEAMS} {' '.join(f'{v:.2f}' for v in r)} {x:.6f} {y:.6f} {th:.6f} "
            f"{ox:.6f} {oy:.6f} {ot:.6f} {t:.6f} sim {t:.6f}"
        )
        csv.append(f"{i},{t:.6f},{x:.6f},{y:.6f},{th:.6f}")
    (tmp / "laser.log").write_text("\n".join(lines) + "\n")
    (tmp / "poses.csv").write_text("\n".join(csv) + "\n")
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)
    return final, poses


def draw_map(world: World, runs: dict, path: Path, px_per_m: float = 16.0) -> None:
    """Top view: walls black, reference route blue, working route red, view 0 circled."""
    x0, y0, x1, y1 = GRID_BOUNDS
    W, H = int((x1 - x0) * px_per_m), int((y1 - y0) * px_per_m)
    img = np.full((H, W, 3), 255, np.uint8)

    def px(p):
        return int(round((p[0] - x0) * px_per_m)), int(round((y1 - p[1]) * px_per_m))

    for p, d, L in zip(world.p0, world.d, world.length):
        cv2.line(img, px(p), px(p + d * L), (0, 0, 0), 2)
    for poses, colour in ((runs.get("reference"), (200, 80, 0)), (runs.get("working"), (0, 0, 220))):
        if poses is None:
            continue
        for x, y, th in poses:
            cv2.circle(img, px((x, y)), 2, colour, -1)
            cv2.arrowedLine(
                img,
                px((x, y)),
                px((x + 0.6 * math.cos(th), y + 0.6 * math.sin(th))),
                colour,
                1,
                cv2.LINE_AA,
                tipLength=0.4,
            )
        cv2.circle(img, px(poses[0]), 6, colour, 1)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9])


def make_sample(
    out: Path,
    seed: int = 0,
    views: int = 120,
    image_size=(320, 240),
    fmt: str = "jpg",
    quality: int = 90,
    progress: bool = True,
) -> list[Path]:
    """Write the sample into ``out``; returns the run folders and the map written."""
    if views < 2:
        raise ConfigError(f"--views must be at least 2, got {views}", hint="e.g. --views 120")
    if fmt not in ("jpg", "png"):
        raise ConfigError(f"unknown image format {fmt!r}", hint="use jpg or png")
    if not 1 <= quality <= 100:
        raise ConfigError(f"--quality must be between 1 and 100, got {quality}", hint="e.g. --quality 90")
    if min(image_size) < 16:
        raise ConfigError(
            f"image size {image_size[0]}x{image_size[1]} is too small", hint="use e.g. --image-size 320x240"
        )
    out = Path(out)
    for name in RUNS:  # refuse before spending time on the textures
        _check_replaceable(out / name)
    out.mkdir(parents=True, exist_ok=True)
    world = build_world(np.random.default_rng([seed, 0]))
    written, poses = [], {}
    for name in RUNS:
        folder, poses[name] = write_run(world, out, name, views, image_size, fmt, quality, seed, progress)
        written.append(folder)
    draw_map(world, poses, out / "map.png")
    written.append(out / "map.png")
    return written


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 320x240, got {text!r}") from None
    return w, h


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example:\n  python scripts/make_sample.py --out data_samples/floor --seed 0",
    )
    p.add_argument("--out", type=Path, required=True, help="folder to write (reference/, working/, map.png)")
    p.add_argument("--seed", type=int, default=0, help="seeds the textures, routes, noise (default 0)")
    p.add_argument("--views", type=int, default=120, help="views per traversal (default 120)")
    p.add_argument(
        "--image-size",
        type=_size,
        default=(320, 240),
        metavar="WxH",
        help="camera image size in pixels (default 320x240)",
    )
    p.add_argument("--format", choices=["jpg", "png"], default="jpg", help="image format (default jpg)")
    p.add_argument("--quality", type=int, default=90, help="JPEG quality (default 90)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    a = p.parse_args(argv)
    try:
        written = make_sample(
            a.out, a.seed, a.views, a.image_size, a.format, a.quality, progress=not a.quiet and sys.stderr.isatty()
        )
    except BmmError as err:
        print(f"Error: {err}", file=sys.stderr)
        return err.exit_code
    total = 0
    for path in written:
        files = [path] if path.is_file() else sorted(q for q in path.rglob("*") if q.is_file())
        size = sum(q.stat().st_size for q in files)
        total += size
        if path.is_dir():
            n = {cam: len(list((path / cam).iterdir())) for cam in CAMERAS}
            print(
                f"wrote {path}: poses.csv, laser.log ({a.views} FLASER lines), "
                + ", ".join(f"{cam}/ {k} .{a.format}" for cam, k in n.items())
                + f"  [{size / 1e6:.2f} MB]"
            )
        else:
            print(f"wrote {path}  [{size / 1e6:.2f} MB]")
    print(f"total {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
