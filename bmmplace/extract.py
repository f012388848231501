"""Stage ``extract``: raw views → per-view features (``features.h5``).

Cameras: OpenCV SIFT keypoints and descriptors per frame (``vision.extract_sift``).
Laser: the scan's ranges plus the continuous laser features of Section III (long lines,
scan boundary, Hu-moment contour vectors, range histogram, polar occupancy) from
``laser.extract_laser_features``.  Nothing is binarised here, so the binarise stage can be
re-tuned without re-extracting.
"""
from __future__ import annotations

import logging

import numpy as np

from . import schema
from .datasets import Dataset, Sequence, load_dataset

log = logging.getLogger(__name__)

ROLES = ("reference", "working")


def _extract_cameras(seq: Sequence, cfg: dict, on_bad: str, progress: bool) -> dict:
    from .vision import extract_sift

    out = {}
    for name, paths in seq.cameras.items():
        res = extract_sift(paths, cfg["extract"]["vision"], on_bad_input=on_bad, progress=progress)
        out[name] = res
    return out


def _extract_laser(seq: Sequence, cfg: dict, progress: bool) -> dict:
    from .laser import extract_laser_features

    las = seq.laser
    return extract_laser_features(las.ranges, las.angles, las.max_range, cfg["extract"]["laser"],
                                  progress=progress)


def run(ctx, prov: schema.Provenance) -> None:
    cfg = ctx.cfg
    data: Dataset = load_dataset(cfg)
    on_bad = cfg["dataset"]["on_bad_input"]
    use_vision = cfg["extract"]["vision"]["enabled"]
    use_laser = cfg["extract"]["laser"]["enabled"]
    results = {}
    skipped = list(data.skipped)
    for role in ROLES:
        seq: Sequence = getattr(data, role)
        cams = _extract_cameras(seq, cfg, on_bad, ctx.progress) if use_vision and seq.cameras else {}
        for res in cams.values():
            skipped += [f"{path}: {reason}" for path, reason in res.skipped]
        las = _extract_laser(seq, cfg, ctx.progress) if use_laser and seq.laser is not None else None
        results[role] = (seq, cams, las)
    if not any(cams or las is not None for _, cams, las in results.values()):
        from .errors import ConfigError
        raise ConfigError("no sensor to extract: the dataset has no enabled camera or laser", path="config",
                          hint="enable extract.vision or extract.laser for this dataset")
    for line in skipped:
        log.warning("skipped %s", line)

    def fill(f):
        for role, (seq, cams, las) in results.items():
            g = f.create_group(role)
            schema.write_strings(g, "ids", seq.ids)
            g.create_dataset("poses", data=np.asarray(seq.poses, dtype=np.float64).reshape(-1, 3))
            g.create_dataset("timestamps", data=np.asarray(seq.timestamps, dtype=np.float64))
            for name, res in cams.items():
                c = g.create_group(f"camera/{name}")
                schema.write_strings(c, "files", [str(p) for p in seq.cameras[name]])
                schema.write_ragged(c, "keypoints", res.keypoints, 6, np.float32)
                schema.write_ragged(c, "descriptors", res.descriptors, 128, np.float32)
                c.create_dataset("ok", data=np.asarray(res.ok, dtype=bool))
            if las is not None:
                lg = g.create_group("laser")
                lg.create_dataset("ranges", data=seq.laser.ranges.astype(np.float32), compression="gzip")
                lg.create_dataset("max_range", data=seq.laser.max_range.astype(np.float32))
                lg.create_dataset("angles", data=np.asarray(seq.laser.angles, dtype=np.float64))
                fg = lg.create_group("features")
                for key, arr in las.items():
                    arr = np.asarray(arr)
                    fg.create_dataset(key, data=arr, compression="gzip" if arr.size > 4096 else None)
        t = f.create_group("truth")
        edges = np.asarray(data.loop_edges, dtype=object).reshape(-1, 2)
        t.create_dataset("loop_edges", data=edges, dtype=schema.STR, shape=edges.shape)
        schema.write_strings(f, "skipped", skipped)
        for k, v in data.stats.items():
            f.attrs[f"stat_{k}"] = v
        f.attrs["dataset_kind"] = data.kind

    schema.write_artifact(ctx.path("extract"), "features", prov, fill)
    n_ref, n_work = len(data.reference), len(data.working)
    log.info("extract: %d reference and %d working views; cameras %s; laser %s; %d skipped",
             n_ref, n_work, sorted(data.reference.cameras) or "none",
             "yes" if data.reference.laser is not None and use_laser else "no", len(skipped))


# --------------------------------------------------------------------------- readers

def read_sequence(f, role: str) -> dict:
    """The parts of ``features.h5`` a later stage needs, for one sequence."""
    g = f[role]
    out = {"ids": schema.read_strings(g, "ids"), "poses": g["poses"][()], "timestamps": g["timestamps"][()],
           "cameras": {}, "laser": None}
    if "camera" in g:
        for name in g["camera"]:
            c = g["camera"][name]
            out["cameras"][name] = {"descriptors": schema.read_ragged(c, "descriptors"), "ok": c["ok"][()]}
    if "laser" in g:
        lg = g["laser"]
        out["laser"] = {"features": {k: lg["features"][k][()] for k in lg["features"]},
                        "ranges": lg["ranges"][()], "max_range": lg["max_range"][()], "angles": lg["angles"][()]}
    return out
