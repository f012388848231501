"""Ground truth: which reference places are true places of each working view.

Owns the boolean matrix ``truth[q, p]`` (n_queries × n_places): reference place ``p`` is a
true place of working view (query) ``q``.  It is built from one of three sources:

* **poses** — a reference view within ``radius_m`` of the working view (inclusive, Euclidean
  in x, y), optionally with headings within ``heading_deg`` (the difference wrapped to
  [-180°, 180°)).  The paper reports no numeric ground truth; the radius rule is the usual
  one for laser logs split in time (datasets README: 2–3 m indoors).
* **loops** — the g2o ``#LOOP EDGES`` pairs of view ids (either order).
* **csv** — a file with columns ``query,matches`` (matches separated by ``;``).

A working view without any true place is kept as an all-False row: it is a *new place*,
which a good system should give a low confidence rather than a wrong match.

Id rule of the CSV (``match_view_id``): a CSV entry names a view id when it equals the id,
or when the id equals the entry's last path component(s), e.g. the entry
``holdout/P1070492.png`` names the id ``P1070492.png`` (ids are relative to the working or
reference folder, the CSV's entries may be relative to their parent).  Backslashes count as
``/`` and a leading ``./`` is ignored.  When several ids fit, the longest (most specific)
one wins.
"""

from __future__ import annotations

import csv
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bmmplace.config import choices
from bmmplace.errors import ConfigError, DataError, setting

log = logging.getLogger(__name__)

SOURCES = choices("evaluate.truth")


# --------------------------------------------------------------------------- poses


def _as_poses(poses, name: str) -> np.ndarray:
    arr = np.asarray(poses, dtype=float)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise DataError(
            f"{name} must be an (n, 2) or (n, 3) array of x, y[, theta], not shape {arr.shape}",
            hint="give one pose per view",
        )
    if not np.all(np.isfinite(arr)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(arr), axis=1))[0])
        raise DataError(
            f"{name}: pose of view {bad} is not finite ({arr[bad].tolist()})",
            hint="drop views without a pose, or use another ground-truth source",
        )
    return arr


def _wrap_deg(d: np.ndarray) -> np.ndarray:
    """Angle differences in degrees, wrapped to [-180, 180)."""
    return (d + 180.0) % 360.0 - 180.0


def truth_from_poses(
    query_poses, place_poses, radius_m: float, heading_deg: float | None = None, *, heading_unit: str = "rad"
) -> np.ndarray:
    """``truth[q, p]`` = place ``p`` lies within ``radius_m`` of query ``q`` (bool, n_q × n_p).

    Poses are arrays of rows ``x, y[, theta]`` (metres; theta in radians, as in CARMEN and
    g2o logs, or degrees with ``heading_unit="deg"``).  The radius is inclusive.  With
    ``heading_deg`` set, a pair must also have ``|wrap(theta_q - theta_p)| <= heading_deg``,
    the difference wrapped to [-180°, 180°), so 179° and -179° are 2° apart.  The radius
    query uses a k-d tree on the places, so logs of thousands of scans stay fast.
    """
    if isinstance(radius_m, bool) or not isinstance(radius_m, (int, float)) or not radius_m > 0:
        raise ConfigError(
            f"evaluate.radius_m must be a positive number of metres, not {radius_m!r}",
            hint=f"e.g. {setting('evaluate.radius_m', 3.0)}",
        )
    if heading_deg is not None and (
        isinstance(heading_deg, bool) or not isinstance(heading_deg, (int, float)) or heading_deg < 0
    ):
        raise ConfigError(
            f"evaluate.heading_deg must be null or a number of degrees >= 0, not {heading_deg!r}",
            hint=f"e.g. {setting('evaluate.heading_deg', 30)}",
        )
    if heading_unit not in ("rad", "deg"):
        raise ValueError(f"heading_unit must be 'rad' or 'deg', not {heading_unit!r}")
    q = _as_poses(query_poses, "query poses")
    p = _as_poses(place_poses, "place poses")
    if heading_deg is not None and (q.shape[1] < 3 or p.shape[1] < 3):
        raise DataError(
            "evaluate.heading_deg is set but the poses have no heading",
            hint="set evaluate.heading_deg: null, or give poses as x, y, theta",
        )
    truth = np.zeros((len(q), len(p)), dtype=bool)
    if len(q) == 0 or len(p) == 0:
        return truth
    neighbours = cKDTree(p[:, :2]).query_ball_point(q[:, :2], r=float(radius_m))
    counts = np.fromiter((len(n) for n in neighbours), dtype=np.intp, count=len(q))
    rows = np.repeat(np.arange(len(q)), counts)
    cols = np.fromiter((j for n in neighbours for j in n), dtype=np.intp, count=int(counts.sum()))
    if heading_deg is not None and len(rows):
        tq, tp = q[rows, 2], p[cols, 2]
        if heading_unit == "rad":
            tq, tp = np.degrees(tq), np.degrees(tp)
        keep = np.abs(_wrap_deg(tq - tp)) <= float(heading_deg)
        rows, cols = rows[keep], cols[keep]
    truth[rows, cols] = True
    return truth


# --------------------------------------------------------------------------- ids


def _index(ids: Sequence, name: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for i, v in enumerate(ids):
        key = _norm(str(v))
        if key in out:
            raise DataError(
                f"{name}: view id {key!r} occurs twice (views {out[key]} and {i})",
                hint="view ids must be unique within the working and the reference sequence",
            )
        out[key] = i
    return out


def _norm(entry: str) -> str:
    s = entry.strip().replace("\\", "/")
    while s.startswith("./"):
        s = s[2:]
    return s


def match_view_id(entry: str, index: dict[str, int]) -> int | None:
    """The view an entry names (see the module docstring for the rule), or None.

    ``index`` maps normalised view ids to their indices.  Tries the whole entry, then its
    last components from the longest to the shortest suffix, so the most specific id wins.
    """
    s = _norm(entry)
    if s in index:
        return index[s]
    parts = [x for x in s.split("/") if x]
    for k in range(len(parts) - 1, 0, -1):
        hit = index.get("/".join(parts[-k:]))
        if hit is not None:
            return hit
    return None


# --------------------------------------------------------------------------- loop edges


def truth_from_edges(edges: list[tuple[str, str]] | np.ndarray, query_ids, place_ids) -> np.ndarray:
    """``truth[q, p]`` from pairs of view ids joined by loop closures (g2o ``#LOOP EDGES``).

    A pair may come in either order; ids are compared as strings (so a g2o vertex ``130`` is
    the view id ``"130"``).  Pairs of two queries, of two places, or naming an unknown id are
    ignored (counted in the log): a loop within one half of a split log says nothing about
    matching one half against the other.
    """
    qi = _index(query_ids, "query ids")
    pi = _index(place_ids, "place ids")
    truth = np.zeros((len(qi), len(pi)), dtype=bool)
    arr = np.asarray(edges, dtype=object) if not isinstance(edges, np.ndarray) else edges
    if arr.size == 0:
        return truth
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise DataError(
            f"loop edges must be pairs of view ids, not an array of shape {arr.shape}",
            hint="give a list of (id_a, id_b) tuples",
        )
    used = ignored = 0
    for a, b in arr:
        a, b = _norm(str(a)), _norm(str(b))
        hit = False
        if a in qi and b in pi:
            truth[qi[a], pi[b]] = hit = True
        if b in qi and a in pi:
            truth[qi[b], pi[a]] = hit = True
        used += hit
        ignored += not hit
    log.info("loop edges: %d join a working view to a reference view, %d ignored", used, ignored)
    return truth


# --------------------------------------------------------------------------- CSV


def _examples(index: dict[str, int], n: int = 3) -> str:
    keys = list(index)[:n]
    more = ", …" if len(index) > n else ""
    return ", ".join(repr(k) for k in keys) + more if keys else "none"


def truth_from_csv(path, query_ids, place_ids, *, on_unknown: str = "error") -> np.ndarray:
    """``truth[q, p]`` from a CSV with columns ``query,matches`` (matches separated by ``;``).

    Entries name views by the rule of ``match_view_id``.  An empty ``matches`` cell marks a
    new place; a query listed twice gets the union of its rows; a working view missing from
    the file has no true place (logged).  Other columns are ignored.  An entry naming no
    known view is a ``DataError`` with the file and line (``on_unknown="ignore"`` logs and
    skips it instead).
    """
    if on_unknown not in ("error", "ignore"):
        raise ValueError(f"on_unknown must be 'error' or 'ignore', not {on_unknown!r}")
    path = Path(path)
    qi = _index(query_ids, "query ids")
    pi = _index(place_ids, "place ids")
    truth = np.zeros((len(qi), len(pi)), dtype=bool)
    listed = np.zeros(len(qi), dtype=bool)
    hint_cols = "the first line must be the header query,matches"
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except FileNotFoundError as err:
        raise DataError("ground-truth CSV not found", path=path, hint="check dataset.ground_truth") from err
    except OSError as err:
        raise DataError(
            f"cannot read ground-truth CSV: {err.strerror or err}", path=path, hint="check dataset.ground_truth"
        ) from err
    skipped = 0
    with fh:
        reader = csv.reader(fh, strict=True)  # a stray quote is an error, not a silent merge
        try:
            header = next(reader, None)
            if header is None:
                raise DataError("ground-truth CSV is empty", path=path, hint=hint_cols)
            names = [h.strip().lower() for h in header]
            if "query" not in names or "matches" not in names:
                found = ",".join(h.strip() for h in header)
                raise DataError(
                    f"ground-truth CSV has no header query,matches (first line: {found!r})",
                    path=path,
                    line=1,
                    hint=hint_cols,
                )
            cq, cm = names.index("query"), names.index("matches")
            for row in reader:
                line = reader.line_num
                if not row or all(not c.strip() for c in row):
                    continue
                if len(row) != len(header):
                    raise DataError(
                        f"row has {len(row)} fields, the header has {len(header)}",
                        path=path,
                        line=line,
                        hint="quote fields containing commas; separate matches with ';'",
                    )
                entry = row[cq].strip()
                if not entry:
                    raise DataError(
                        "empty query field", path=path, line=line, hint="name a working view in the query column"
                    )
                q = match_view_id(entry, qi)
                if q is None:
                    is_place = match_view_id(entry, pi) is not None
                    msg = (
                        f"query {entry!r} names a reference view, not a working view"
                        if is_place
                        else f"query {entry!r} names no working view"
                    )
                    if on_unknown == "ignore":
                        log.warning("%s:%d: %s; skipped", path, line, msg)
                        skipped += 1
                        continue
                    raise DataError(
                        msg,
                        path=path,
                        line=line,
                        hint=f"give a working-view id or a path ending in one (known: {_examples(qi)})",
                    )
                listed[q] = True
                for m in row[cm].split(";"):
                    m = m.strip()
                    if not m:
                        continue
                    p = match_view_id(m, pi)
                    if p is None:
                        is_query = match_view_id(m, qi) is not None
                        msg = (
                            f"match {m!r} names a working view, not a reference view"
                            if is_query
                            else f"match {m!r} names no reference view"
                        )
                        if on_unknown == "ignore":
                            log.warning("%s:%d: %s; skipped", path, line, msg)
                            skipped += 1
                            continue
                        raise DataError(
                            msg,
                            path=path,
                            line=line,
                            hint=f"give reference-view ids or paths ending in one (known: {_examples(pi)})",
                        )
                    truth[q, p] = True
        except csv.Error as err:
            raise DataError(
                f"not a valid CSV: {err}", path=path, line=reader.line_num, hint="check the quoting"
            ) from err
        except UnicodeDecodeError as err:
            raise DataError("ground-truth CSV is not UTF-8 text", path=path, hint="save it as UTF-8") from err
    missing = int((~listed).sum())
    if missing:
        log.info("%s: %d working view(s) not listed; they have no true place", path, missing)
    return truth


# --------------------------------------------------------------------------- dispatch


def build_truth(
    eval_cfg: dict, *, query_ids, place_ids, query_poses=None, place_poses=None, loop_edges=None, csv_path=None
) -> tuple[np.ndarray, str]:
    """Ground truth from the ``evaluate`` config section; returns ``(truth, source)``.

    ``evaluate.truth: auto`` picks csv if ``csv_path`` is given, else poses if both pose
    arrays are given, else loops if ``loop_edges`` is given.  With ``evaluate.add_loops``
    the loop edges (when given) are OR-ed into pose truth, and the source is
    ``"poses+loops"``.  An explicit source that the dataset cannot provide is a
    ``ConfigError``.
    """
    source = eval_cfg["truth"]
    if source not in SOURCES:
        raise ConfigError(
            f"evaluate.truth must be one of {', '.join(SOURCES)}, not {source!r}",
            hint=f"e.g. {setting('evaluate.truth', 'auto')}",
        )
    have_poses = query_poses is not None and place_poses is not None
    have = {"csv": csv_path is not None, "poses": have_poses, "loops": loop_edges is not None}
    if source == "auto":
        source = next((s for s in ("csv", "poses", "loops") if have[s]), None)
        if source is None:
            raise ConfigError(
                "no ground truth available: no CSV, no poses, no loop edges",
                hint="set dataset.ground_truth to a CSV with columns query,matches",
            )
    elif not have[source]:
        what = {
            "csv": "no ground-truth CSV is given",
            "poses": "the dataset has no poses",
            "loops": "the dataset has no loop edges",
        }[source]
        raise ConfigError(
            f"evaluate.truth is {source}, but {what}",
            hint=f"use {setting('evaluate.truth', 'auto')}"
            + (" or set dataset.ground_truth" if source == "csv" else ""),
        )
    n_q, n_p = len(query_ids), len(place_ids)
    if source == "csv":
        truth = truth_from_csv(csv_path, query_ids, place_ids)
    elif source == "loops":
        truth = truth_from_edges(loop_edges, query_ids, place_ids)
    else:
        if len(query_poses) != n_q or len(place_poses) != n_p:
            raise DataError(
                f"{len(query_poses)} query poses for {n_q} working views and "
                f"{len(place_poses)} place poses for {n_p} reference views",
                hint="give one pose per view",
            )
        truth = truth_from_poses(query_poses, place_poses, eval_cfg["radius_m"], eval_cfg["heading_deg"])
        if eval_cfg["add_loops"] and loop_edges is not None:
            truth |= truth_from_edges(loop_edges, query_ids, place_ids)
            source = "poses+loops"
    log.info(
        "ground truth from %s: %d of %d working views have a true place", source, int(truth.any(axis=1).sum()), n_q
    )
    return truth, source
