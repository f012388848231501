"""Rendered reference views: what a reference place looks like from headings the robot never faced.

A 180° scanner that comes back along a corridor the other way sees walls its reference scan at
that spot had behind it.  Every laser block (Tables I–II, D2, pairs, shape contexts) describes one
scan's field of view, so such a revisit shares few bits with its true place — on `fhw` three
working views in four face away from their nearest reference view.  But the reference
sequence has poses, and the scans before and after a place saw most of the walls around it.
This module owns turning them into extra reference views (``extract.laser.render``):

- each reference scan's valid returns become wall *segments* in the world frame (the log's
  poses): consecutive returns in beam order are joined when they lie at most
  ``join_m + join_share × range`` apart (a step over that is a depth jump, not a wall);
- for each reference view and each heading offset of ``headings_deg``, the segments of the
  reference scans within ``radius_m`` of it are drawn into a z-buffer over the view's own
  beams, from its position at its heading plus the offset: each beam keeps the nearest wall
  it meets.  Segments are sampled at half a beam's angle as seen from the view, so a wall
  leaves no gap for a farther one to show through;
- a beam that meets no wall is written 0 — an *invalid* reading (unknown), not a no-return
  (free space to the maximum range): nothing seen there is not the same as nothing there.

The rendered scans go through the same laser features and bits as the real ones; their
views are reference places of their own, ``<id>@<offset>`` (``schema``: ``reference/rendered_from``),
at the source view's position, each right after its source in the reference sequence
(``stages.extract.with_rendered``), so the verification's submaps (``scanmatch``) take them in
with the scans around them.  The peers never see them: they score the scanned views and a
rendered place takes its source's score (``evaluation.peers.scanned_views``).  Only the
reference's relative poses over ``radius_m`` are used, as the verification's submaps use them
(odometry gives those as well).  Views with a camera are not rendered (a rendered view would
have no frame), nor the views ``map extend`` adds.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

__all__ = ["wall_segments", "render_scan", "render_reference", "rendered_id"]


def wall_segments(ranges, angles, max_range: float, pose, join_m: float, join_share: float) -> np.ndarray:
    """(s, 4) x0, y0, x1, y1 of one scan's wall segments in the world frame of ``pose``."""
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0) & (r < float(max_range))
    r = np.where(ok, r, 0.0)
    x = pose[0] + r * np.cos(pose[2] + a)
    y = pose[1] + r * np.sin(pose[2] + a)
    i = np.flatnonzero(ok[:-1] & ok[1:])
    gap = np.hypot(x[i + 1] - x[i], y[i + 1] - y[i])
    i = i[gap <= join_m + join_share * np.minimum(r[i], r[i + 1])]
    return np.stack([x[i], y[i], x[i + 1], y[i + 1]], axis=1)


def render_scan(segments: np.ndarray, pose, angles, max_range: float, min_range: float = 0.05) -> np.ndarray:
    """Ranges (beams,) seen from ``pose`` along ``angles``: where each beam's ray first meets a
    segment, 0 where it meets none within ``max_range``.

    The beams are assumed evenly spaced in increasing bearing, as the log readers give them.
    Each segment is paired only with the beams whose bearing lies within the angle it subtends
    from the view, so the cost is the pairs that can meet, not segments × beams.
    """
    a = np.asarray(angles, dtype=np.float64)
    out = np.zeros(len(a), dtype=np.float64)
    if len(segments) == 0 or len(a) == 0:
        return out
    step = (a[-1] - a[0]) / (len(a) - 1) if len(a) > 1 else 1.0
    c, s = np.cos(pose[2]), np.sin(pose[2])
    # The segments in the view's frame (x ahead).
    dx0, dy0 = segments[:, 0] - pose[0], segments[:, 1] - pose[1]
    dx1, dy1 = segments[:, 2] - pose[0], segments[:, 3] - pose[1]
    p0 = np.stack([c * dx0 + s * dy0, -s * dx0 + c * dy0], 1)
    p1 = np.stack([c * dx1 + s * dy1, -s * dx1 + c * dy1], 1)
    keep = np.minimum(np.hypot(*p0.T), np.hypot(*p1.T)) < max_range
    p0, p1 = p0[keep], p1[keep]
    if len(p0) == 0:
        return out
    # The bearings a segment subtends: the shorter arc between its ends (it misses the origin).
    f0 = np.arctan2(p0[:, 1], p0[:, 0])
    df = (np.arctan2(p1[:, 1], p1[:, 0]) - f0 + np.pi) % (2 * np.pi) - np.pi
    lo = f0 + np.minimum(df, 0.0)
    hi = lo + np.abs(df)
    seg_parts, beam_parts = [], []
    for shift in (-2 * np.pi, 0.0, 2 * np.pi):  # an arc may lie past +-pi of the beams' bearings
        j0 = np.ceil((lo + shift - a[0]) / step)
        j1 = np.floor((hi + shift - a[0]) / step)
        live = np.flatnonzero((j1 >= 0) & (j0 <= len(a) - 1) & (j1 >= j0))  # arcs within the beams
        if live.size == 0:
            continue
        j0 = np.maximum(j0[live], 0).astype(np.int64)
        n = np.minimum(j1[live], len(a) - 1).astype(np.int64) - j0 + 1
        at = np.repeat(np.arange(live.size), n)
        seg_parts.append(live[at])
        beam_parts.append(j0[at] + np.arange(at.size) - np.repeat(np.cumsum(n) - n, n))
    if not seg_parts:
        return out
    seg, beam = np.concatenate(seg_parts), np.concatenate(beam_parts)
    if len(seg) == 0:
        return out
    # Ray o + t d against segment p0 + u e: t = (p0 x e) / (d x e).
    d = np.stack([np.cos(a[beam]), np.sin(a[beam])], 1)
    e = (p1 - p0)[seg]
    den = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (p0[seg, 0] * e[:, 1] - p0[seg, 1] * e[:, 0]) / den
    ok = np.isfinite(t) & (t >= min_range) & (t < max_range)
    if not ok.any():
        return out
    buf = np.full(len(a), np.inf)
    np.minimum.at(buf, beam[ok], t[ok])
    hit = np.isfinite(buf)
    out[hit] = buf[hit]
    return out


def rendered_id(view_id: str, offset_deg: float) -> str:
    """The id of the view rendered from ``view_id`` at ``offset_deg``: ``12@180``."""
    return f"{view_id}@{offset_deg:g}"


def render_reference(
    ranges, angles, max_range, poses, cfg: dict, *, segment=None, progress: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rendered views of a reference sequence under ``extract.laser.render`` (``cfg``).

    ``ranges`` (n, beams), ``max_range`` (n,), ``poses`` (n, 3); ``segment`` (n,) optional: views of
    different segments (a map's nights, each in its own frame) never see each other's walls.
    Returns ``(ranges, max_range, poses, source)`` of the rendered views, ordered by offset then
    by source view: float32 (m, beams), float32 (m,), float64 (m, 3), int64 (m,) the index of
    each one's source view.  Views whose pose is unknown are not rendered.
    """
    ranges = np.asarray(ranges)
    angles = np.asarray(angles, dtype=np.float64)
    max_range = np.asarray(max_range, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    offsets = [float(o) for o in cfg["headings_deg"]]
    n = len(ranges)
    known = np.flatnonzero(np.isfinite(poses).all(axis=1))
    empty = (
        np.zeros((0, ranges.shape[1] if ranges.ndim == 2 else 0), np.float32),
        np.zeros(0, np.float32),
        np.zeros((0, 3)),
        np.zeros(0, np.int64),
    )
    if not offsets or len(known) == 0:
        return empty
    seg_of = np.zeros(n, np.int64) if segment is None else np.asarray(segment, dtype=np.int64)
    walls = [np.zeros((0, 4))] * n
    for k in known:
        walls[k] = wall_segments(ranges[k], angles, max_range[k], poses[k], cfg["join_m"], cfg["join_share"])
    tree = cKDTree(poses[known, :2])
    out_r, out_p, out_src = [], [], []
    for off in offsets:
        for k in tqdm(known, desc=f"render @{off:g}", unit="view", disable=not progress, leave=False):
            near = known[tree.query_ball_point(poses[k, :2], float(cfg["radius_m"]))]
            near = near[seg_of[near] == seg_of[k]]
            segs = np.concatenate([walls[j] for j in near]) if len(near) else np.zeros((0, 4))
            heading = np.arctan2(np.sin(poses[k, 2] + np.radians(off)), np.cos(poses[k, 2] + np.radians(off)))
            pose = np.array([poses[k, 0], poses[k, 1], heading])
            out_r.append(render_scan(segs, pose, angles, max_range[k]))
            out_p.append(pose)
            out_src.append(k)
    return (
        np.asarray(out_r, dtype=np.float32).reshape(-1, len(angles)),
        max_range[np.asarray(out_src, np.int64)].astype(np.float32),
        np.asarray(out_p, dtype=np.float64).reshape(-1, 3),
        np.asarray(out_src, dtype=np.int64),
    )
