"""Stage ``extract``: raw views → per-view features (``features.h5``).

Cameras: OpenCV SIFT keypoints and descriptors per frame (``vision.extract_sift``).
Laser: the scan's ranges plus the continuous laser features of Section III (long lines,
scan boundary, Hu-moment contour vectors, range histogram, polar occupancy) from
``laser.extract_laser_features``; with ``extract.laser.render`` the reference also gets views
rendered from its scans at other headings (``features.render``, ``with_rendered``), extracted as
the scanned ones are.  Nothing is binarised here, so the binarise stage can be
re-tuned without re-extracting.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np

from bmmplace import schema
from bmmplace.features.render import render_reference, rendered_id
from bmmplace.io.datasets import Dataset, LaserData, Sequence, load_dataset
from bmmplace.stages.extract_tasks import _camera_arrays, _camera_task, _laser_task  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

ROLES = ("reference", "working")


def _merge_chunks(chunks: list[dict]) -> dict:
    """Concatenate per-chunk arrays; ``*_offsets`` (CSR-style, n+1) are shifted and joined.

    ``*_edges`` (bin edges, the same for every chunk: they come from the config) are kept once.
    """
    out = {}
    for key in chunks[0]:
        parts = [c[key] for c in chunks]
        if key.endswith("_offsets"):
            merged, base = [np.zeros(1, np.int64)], 0
            for part in parts:
                merged.append(np.asarray(part[1:], np.int64) + base)
                base += int(part[-1])
            out[key] = np.concatenate(merged)
        elif key.endswith("_edges"):
            out[key] = np.asarray(parts[0])
        else:
            out[key] = np.concatenate([np.asarray(p) for p in parts])
    return out


# Tasks a worker gets per checkpoint chunk, at least: all of a stage's tasks are queued at once,
# so the only idle time is at the very end, while the last tasks finish; small last tasks keep
# it short (with four, 100 frames a stream on two workers left one idle for ~0.7 s).
TASKS_PER_WORKER = 8


def _task_size(engine, n: int) -> int:
    """Views per task: ``parallel.chunk_size``, or less so that a chunk of ``n`` views makes at
    least ``TASKS_PER_WORKER`` tasks per worker.  In one process, the whole chunk: one call."""
    if engine.in_process:
        return max(1, n)
    return max(1, min(engine.chunk_size, -(-n // (TASKS_PER_WORKER * engine.workers))))


def _chunks(ctx, engine, checkpoint_dir: Path, name: str, n: int, task, job):
    """An iterator over ``task(job(start, stop))``'s dicts of arrays, in view order; its tasks
    are queued on ``engine`` by this call.

    A checkpoint chunk holds ``extract.chunk_size`` views and is cut into tasks of at most
    ``parallel.chunk_size`` views (``_task_size``) that ``engine`` runs in its workers
    (``bmmplace.parallel``); each task's result is yielded as it comes (the caller appends it to
    the artifact), and a chunk loaded from a checkpoint is yielded whole.  A finished chunk is
    written atomically to ``checkpoint_dir``; a rerun of the same stage (same cache key) after
    a crash loads it instead of recomputing, so a crash at 90 % of a long log redoes only the
    unfinished chunks.  Only the current chunk's results and those the workers have finished
    ahead of the writing are held, whatever the length of the sequence.
    """
    from bmmplace.parallel import chunk_bounds

    size = max(1, int(ctx.cfg["extract"]["chunk_size"]))
    bounds = chunk_bounds(n, size) or [(0, 0)]
    todo: list[tuple[int, int, int]] = []  # (checkpoint chunk, task start, task stop)
    have: set[int] = set()
    for c, (start, stop) in enumerate(bounds):
        if (checkpoint_dir / f"{name}-{start:08d}.h5").exists():
            have.add(c)
            continue
        tasks = chunk_bounds(stop - start, _task_size(engine, stop - start)) or [(0, 0)]
        todo += [(c, start + a, start + b) for a, b in tasks]
    results = engine.imap(task, [job(a, b) for _, a, b in todo], desc=f"extract {name}", progress=ctx.progress)
    return _stream(engine, checkpoint_dir, name, bounds, have, todo, results, task, job)


def _stream(engine, checkpoint_dir: Path, name: str, bounds, have, todo, results, task, job):
    from bmmplace.parallel import chunk_bounds

    k = 0
    for c, (start, stop) in enumerate(bounds):
        path = checkpoint_dir / f"{name}-{start:08d}.h5"
        arrays = schema.read_checkpoint(path) if c in have else None
        if arrays is not None:
            log.info("extract: %s views %d-%d from checkpoint", name, start, stop)
            yield arrays
            continue
        if c in have:  # unreadable checkpoint (a crash while it was written): redo this chunk
            todo_c = chunk_bounds(stop - start, _task_size(engine, stop - start)) or [(0, 0)]
            arrays = _merge_chunks([task(job(start + a, start + b)) for a, b in todo_c])
            schema.write_checkpoint(path, arrays)
            yield arrays
            continue
        pending = []
        while k < len(todo) and todo[k][0] == c:
            part = next(results)
            k += 1
            pending.append(part)
            yield part
        schema.write_checkpoint(path, _merge_chunks(pending))
        del pending


def run(ctx, prov: schema.Provenance) -> None:
    from bmmplace.parallel import Engine

    with Engine(ctx.cfg) as engine:
        _run(ctx, prov, engine)


# What a pool worker of this stage imports: its tasks' module and the feature code they call.
_WORKER_MODULES = ("bmmplace.stages.extract_tasks", "bmmplace.features.vision", "bmmplace.features.laser")


def _run(ctx, prov: schema.Provenance, engine) -> None:
    cfg = ctx.cfg
    # The workers start (and import) while the dataset is read, not after: every stream is cut
    # into TASKS_PER_WORKER tasks a worker, so any but a toy dataset uses the pool (for a few
    # views it then starts for nothing: about a second of the other cores).
    engine.start(*_WORKER_MODULES)
    data: Dataset = load_dataset(cfg, roles=ctx.roles)
    on_bad = cfg["dataset"]["on_bad_input"]
    use_vision = cfg["extract"]["vision"]["enabled"]
    use_laser = cfg["extract"]["laser"]["enabled"]
    rendered_from = None
    if use_laser and "reference" in ctx.roles:
        data.reference, rendered_from = with_rendered(data.reference, cfg["extract"]["laser"]["render"], ctx.progress)
    seqs = {role: getattr(data, role) for role in ctx.roles}
    if not any((use_vision and seq.cameras) or (use_laser and seq.laser is not None) for seq in seqs.values()):
        from bmmplace.errors import ConfigError

        raise ConfigError(
            "no sensor to extract: the dataset has no enabled camera or laser",
            path="config",
            hint="enable extract.vision or extract.laser for this dataset",
        )
    checkpoints = ctx.run_dir / ".partial" / f"extract-{prov.key('features')[:16]}"
    checkpoints.mkdir(parents=True, exist_ok=True)
    skipped = list(data.skipped)
    for line in skipped:
        log.warning("skipped %s", line)

    # Every stream's tasks are queued before the first result is written, so the workers go on
    # with the next stream (the working sequence, another camera) while this process writes.
    streams = {}
    for role, seq in seqs.items():
        if use_vision:
            for name, paths in seq.cameras.items():
                streams[role, name] = _chunks(
                    ctx,
                    engine,
                    checkpoints,
                    f"{role}-{name}",
                    len(paths),
                    _camera_task,
                    lambda a, b, paths=paths: (paths[a:b], cfg, on_bad),
                )
        if use_laser and seq.laser is not None:
            las = seq.laser
            streams[role, "laser"] = _chunks(
                ctx,
                engine,
                checkpoints,
                f"{role}-laser",
                len(las.ranges),
                _laser_task,
                lambda a, b, las=las: (las.ranges[a:b], las.angles, las.max_range[a:b], cfg),
            )

    def camera(c, role: str, name: str, paths) -> None:
        # Each task's views go into the file as they come (HDF5 chunked, growable datasets):
        # only one chunk of features is held, whatever the length of the sequence.
        schema.write_strings(c, "files", ["" if p is None else str(p) for p in paths])
        for arr in streams.pop((role, name)):
            for key in ("keypoints", "descriptors"):
                schema.append_rows(c, f"{key}/data", arr[key])
                schema.append_offsets(c, f"{key}/offsets", arr["feature_offsets"])
            schema.append_rows(c, "ok", arr["ok"], compression=None)
            if "whole" in arr:
                schema.append_rows(c, "whole", arr["whole"])
            lines = [str(x) for x in arr["skipped"]]
            for line in lines:
                log.warning("skipped %s", line)
            skipped.extend(lines)

    def laser(lg, role: str, las) -> None:
        lg.create_dataset("max_range", data=las.max_range.astype(np.float32))
        lg.create_dataset("angles", data=np.asarray(las.angles, dtype=np.float64))
        fg = lg.create_group("features")
        for arr in streams.pop((role, "laser")):
            for key, value in arr.items():
                if key.endswith("_offsets"):
                    schema.append_offsets(fg, key, value)
                elif key.endswith("_edges"):  # the config's bin edges: once
                    if key not in fg:
                        fg.create_dataset(key, data=np.asarray(value))
                else:
                    schema.append_rows(fg, key, value)
        size = max(1, int(cfg["extract"]["chunk_size"]))
        for a in range(0, len(las.ranges), size):
            schema.append_rows(lg, "ranges", las.ranges[a : a + size].astype(np.float32))
        if "ranges" not in lg:
            lg.create_dataset("ranges", data=las.ranges.astype(np.float32))

    def fill(f):
        for role, seq in seqs.items():
            g = f.create_group(role)
            schema.write_strings(g, "ids", seq.ids)
            g.create_dataset("poses", data=np.asarray(seq.poses, dtype=np.float64).reshape(-1, 3))
            g.create_dataset("timestamps", data=np.asarray(seq.timestamps, dtype=np.float64))
            if role == "reference" and rendered_from is not None:
                g.create_dataset("rendered_from", data=rendered_from)
            if use_vision:
                for name, paths in seq.cameras.items():
                    camera(g.create_group(f"camera/{name}"), role, name, paths)
            if use_laser and seq.laser is not None:
                laser(g.create_group("laser"), role, seq.laser)
        if ctx.map_dir is not None:  # a run against a map: its reference views, not copied (schema)
            f["reference"] = schema.map_link(ctx.map_path("extract"), "reference")
        t = f.create_group("truth")
        edges = np.asarray(data.loop_edges, dtype=object).reshape(-1, 2)
        t.create_dataset("loop_edges", data=edges, dtype=schema.STR, shape=edges.shape)
        schema.write_strings(f, "skipped", skipped)
        for k, v in data.stats.items():
            f.attrs[f"stat_{k}"] = v
        f.attrs["dataset_kind"] = data.kind

    schema.write_artifact(ctx.path("extract"), "features", prov, fill)
    # This run's checkpoints, and any that a crashed run with another config left behind
    # (they would otherwise stay forever; only one process uses the run directory).
    for stale in checkpoints.parent.glob("extract-*"):
        shutil.rmtree(stale, ignore_errors=True)
    n_ref, n_work = len(data.reference), len(data.working)
    log.info(
        "extract: %d reference and %d working views; cameras %s; laser %s; %d skipped",
        n_ref,
        n_work,
        sorted(getattr(data, ctx.roles[0]).cameras) or "none",
        "yes" if getattr(data, ctx.roles[0]).laser is not None and use_laser else "no",
        len(skipped),
    )


def with_rendered(seq: Sequence, rcfg: dict, progress: bool = False) -> tuple[Sequence, np.ndarray | None]:
    """The reference sequence with its rendered views (``features.render``), each right after
    its source view, and ``rendered_from`` (n,): -1 for a scanned view, the index of the source
    view (in the returned sequence) for a rendered one.

    ``(seq, None)`` when nothing is rendered: no offsets, no laser, no known pose — or a camera,
    whose frame a rendered view would not have (its place would lack the camera's bits).
    """
    if not rcfg["headings_deg"] or seq.laser is None or len(seq) == 0:
        return seq, None
    if seq.cameras:
        log.info("extract: no rendered reference views: the views have a camera, which a rendered view lacks")
        return seq, None
    las = seq.laser
    r, mr, poses, src = render_reference(las.ranges, las.angles, las.max_range, seq.poses, rcfg, progress=progress)
    if len(src) == 0:
        return seq, None
    k = len(rcfg["headings_deg"])
    n_each = len(src) // k  # render_reference: the same views at every offset, offset by offset
    offsets = np.repeat(np.asarray(rcfg["headings_deg"], dtype=np.float64), n_each)
    # Each source view, then its rendered views in the order of the offsets: the sequence stays
    # in time order (a rendered view takes its source's time, the walls as the reference saw them).
    n = len(seq)
    key = np.concatenate([np.arange(n) * 1.0, src + (1 + np.arange(len(src)) // n_each) / (k + 1.0)])
    order = np.argsort(key, kind="stable")
    is_rendered = order >= n
    new_pos = np.empty(len(order), np.int64)
    new_pos[order] = np.arange(len(order))
    ids = np.asarray(list(seq.ids) + [rendered_id(seq.ids[k], o) for k, o in zip(src, offsets)], dtype=object)
    rendered_from = np.full(len(order), -1, np.int64)
    rendered_from[is_rendered] = new_pos[src[order[is_rendered] - n]]
    times = np.asarray(seq.timestamps, dtype=np.float64)
    laser = LaserData(
        ranges=np.concatenate([np.asarray(las.ranges, dtype=np.float32), r])[order],
        angles=las.angles,
        max_range=np.concatenate([np.asarray(las.max_range, dtype=np.float32), mr])[order],
    )
    out = Sequence(
        ids=[str(x) for x in ids[order]],
        poses=np.concatenate([np.asarray(seq.poses, dtype=np.float64), poses])[order],
        timestamps=np.concatenate([times, times[src]])[order],
        laser=laser,
    )
    log.info("extract: %d rendered reference views at %s deg", len(src), rcfg["headings_deg"])
    return out, rendered_from


# --------------------------------------------------------------------------- readers


def read_poses(f, role: str) -> tuple[list[str], np.ndarray]:
    """(view ids, poses (n × 3), NaN where unknown) of one sequence, without the features."""
    return schema.read_strings(f[role], "ids"), f[role]["poses"][()]


def read_sequence(f, role: str, *, ranges: bool = True, lazy: bool = False) -> dict:
    """The parts of ``features.h5`` a later stage needs, for one sequence.

    ``ranges=False`` leaves out the raw laser ranges (``None``), the largest array of a long log,
    for a stage that needs only the features.  ``lazy=True`` leaves the laser features (the open
    HDF5 group), the camera descriptors (a ``schema.Ragged`` over the open dataset) and the
    whole-image descriptors (the open dataset) in the file (``f`` must stay open while they are
    used), for a stage that reads them in pieces.
    """
    g = f[role]
    out = {
        "ids": schema.read_strings(g, "ids"),
        "poses": g["poses"][()],
        "timestamps": g["timestamps"][()],
        "segment": g["segment"][()] if "segment" in g else None,
        "rendered_from": g["rendered_from"][()] if "rendered_from" in g else None,
        "cameras": {},
        "laser": None,
    }
    if "camera" in g:
        for name in g["camera"]:
            c = g["camera"][name]
            out["cameras"][name] = {
                "descriptors": schema.read_ragged(c, "descriptors", lazy=lazy),
                "ok": c["ok"][()],
                "whole": (c["whole"] if lazy else c["whole"][()]) if "whole" in c else None,
            }
    if "laser" in g:
        lg = g["laser"]
        out["laser"] = {
            "features": lg["features"] if lazy else {k: lg["features"][k][()] for k in lg["features"]},
            "ranges": lg["ranges"][()] if ranges else None,
            "max_range": lg["max_range"][()],
            "angles": lg["angles"][()],
        }
    return out
