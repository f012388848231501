"""The worker tasks of stage ``extract``: features of one slice of a camera stream or a laser log.

Kept apart from :mod:`bmmplace.stages.extract` so that a pool worker imports only the feature
code it runs (OpenCV, numpy), not the stage's HDF5 and dataset readers (h5py, scipy, rosbags):
every worker pays its imports before its first task.
"""

from __future__ import annotations

import numpy as np


def _camera_task(job) -> dict:
    """Worker task: SIFT of a slice of one camera stream's frames."""
    from bmmplace.parallel import tune_malloc

    tune_malloc()  # SIFT's pyramids reused from the heap, not faulted in per frame
    paths, cfg, on_bad = job
    return _camera_arrays(paths, cfg, on_bad, False)


def _camera_arrays(paths, cfg: dict, on_bad: str, progress: bool) -> dict:
    """SIFT of each view's frame; a view without a frame in sync (``None``) gets none and ok=False."""
    from bmmplace.features.vision import extract_sift

    have = [i for i, p in enumerate(paths) if p is not None]
    res = extract_sift([paths[i] for i in have], cfg["extract"]["vision"], on_bad_input=on_bad, progress=progress)
    keypoints = [np.zeros((0, 6), np.float32)] * len(paths)
    descriptors = [np.zeros((0, 128), np.float32)] * len(paths)
    ok = np.zeros(len(paths), bool)
    for j, i in enumerate(have):
        keypoints[i], descriptors[i], ok[i] = res.keypoints[j], res.descriptors[j], res.ok[j]
    counts = np.array([len(d) for d in descriptors], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    kp = np.concatenate(keypoints) if counts.sum() else np.zeros((0, 6), np.float32)
    desc = np.concatenate(descriptors) if counts.sum() else np.zeros((0, 128), np.float32)
    skipped = np.asarray([f"{p}: {r}" for p, r in res.skipped], dtype=object)
    out = {
        "keypoints": kp.astype(np.float32),
        "descriptors": desc.astype(np.float32),
        "feature_offsets": offsets,
        "ok": ok,
        "skipped": skipped,
    }
    if res.whole is not None:
        # Whole-image descriptors: zeros where a view has no frame (its ok is False: no bits).
        whole = np.zeros((len(paths), res.whole.shape[1]), np.float32)
        whole[have] = res.whole
        out["whole"] = whole
    return out


def _laser_task(job) -> dict:
    """Worker task: laser features of a slice of scans."""
    ranges, angles, max_range, cfg = job
    from bmmplace.features.laser import extract_laser_features

    return extract_laser_features(ranges, angles, max_range, cfg["extract"]["laser"], progress=False)
