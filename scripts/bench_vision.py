"""Benchmark of the camera side: SIFT extraction and the Algorithm 1 feature database.

Prints, each measured in this run against a reference measured in the same run:
  1. extraction time per image: ``extract_sift`` vs a bare loop of ``cv2.imread`` +
     ``SIFT.detectAndCompute`` (target <= 1.15x), on the campus photos and, when present, on
     the shipped sample's camera frames;
  2. database build at 10k / 30k / 100k real SIFT descriptors (frames of ~200, pooled from
     the campus photos augmented by crops, rotations and scale changes): our build vs the
     literal Algorithm 1 (scipy cKDTree rebuilt after every frame), time, entries, peak RSS
     (each run in a fresh process); the same build with ``pca_dim`` 32 and 64;
  3. recall@1 on the campus set (20 database photos, 5 holdout queries) of a cosine nearest
     neighbour on the presence bits, over several ``match_distance`` values.

Usage: .venv/bin/python scripts/bench_vision.py [--sizes 10000 30000 100000] [--repeats 3]
Data: ../shared/datasets/images/campus (Corke, Robotics, Vision and Control, mvtb-data).
"""
from __future__ import annotations

import argparse
import csv
import multiprocessing as mp
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

# Both sides run on one thread (BLAS, cKDTree workers, OpenCV) unless --threads says
# otherwise: the machine is shared, and oversubscribed BLAS threads only add noise.  Set
# before numpy is imported; spawned worker processes inherit it.
THREADS = int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1
for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = str(THREADS)

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from bmmplace.featuredb import FeatureDatabase, binarise_descriptors  # noqa: E402
from bmmplace.vision import PCA, extract_sift, list_images  # noqa: E402

CAMPUS = ROOT.parent / "shared" / "datasets" / "images" / "campus"
CFG = {"n_features": 200, "resize_max_side": None, "contrast_threshold": 0.04,
       "edge_threshold": 10.0, "sigma": 1.6}
MATCH_DISTANCE, RATIO = 250.0, 0.8


# -- 1. extraction ------------------------------------------------------------------------
def bare_loop(paths):
    sift = cv2.SIFT_create(nfeatures=CFG["n_features"])
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        sift.detectAndCompute(img, None)


def bench_extraction(name, paths, repeats):
    ours, bare = [], []
    for _ in range(repeats):         # interleaved, so load from other jobs hits both alike
        t = time.perf_counter(); bare_loop(paths); bare.append((time.perf_counter() - t) / len(paths))
        t = time.perf_counter(); extract_sift(paths, CFG); ours.append((time.perf_counter() - t) / len(paths))
    o, b = statistics.median(ours), statistics.median(bare)
    print(f"  {name:28s} {len(paths):4d} images  extract_sift {1e3 * o:7.1f} ms/img   "
          f"bare loop {1e3 * b:7.1f} ms/img   ratio {o / b:.3f}")


# -- 2. database build --------------------------------------------------------------------
def augmented_frames(n_frames, seed=0):
    """Frames of SIFT descriptors from the campus photos under crops, rotations and scalings."""
    rng = np.random.default_rng(seed)
    photos = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
              for p in list_images(CAMPUS) + list_images(CAMPUS / "holdout")]
    sift = cv2.SIFT_create(nfeatures=CFG["n_features"])
    frames = []
    per_photo = int(np.ceil(n_frames / len(photos)))
    for img in photos:
        h, w = img.shape
        for _ in range(per_photo):
            s = rng.uniform(0.6, 1.2)
            a = rng.uniform(-25, 25)
            m = cv2.getRotationMatrix2D((w / 2, h / 2), a, s)
            warped = cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT)
            cw, ch = int(w * rng.uniform(0.6, 1.0)), int(h * rng.uniform(0.6, 1.0))
            x0, y0 = rng.integers(0, w - cw + 1), rng.integers(0, h - ch + 1)
            _, d = sift.detectAndCompute(warped[y0:y0 + ch, x0:x0 + cw], None)
            if d is not None and len(d):
                frames.append(d.astype(np.float32))
    return frames


def literal_algorithm1(frames, match_distance, ratio):
    """Algorithm 1 as the paper states it: query the tree per frame, then rebuild it."""
    from scipy.spatial import cKDTree
    entries = np.zeros((0, frames[0].shape[1]))
    tree = None
    bound = match_distance / ratio          # a farther second neighbour cannot fail the ratio test
    for f in frames:
        f = f.astype(np.float64)
        if tree is None:
            hit = np.zeros(len(f), bool)
        else:
            d, _ = tree.query(f, k=2, distance_upper_bound=bound, workers=THREADS)
            hit = (d[:, 0] < match_distance) & (d[:, 0] < ratio * d[:, 1])
        entries = np.concatenate([entries, f[~hit]])
        tree = cKDTree(entries)              # destroy and rebuild with the unique points
    return len(entries)


def _worker(kind, path, n, pca_dim, queue):
    cv2.setNumThreads(THREADS)
    frames_all = list(np.load(path, allow_pickle=False).values())
    frames, total = [], 0
    for f in frames_all:
        if total >= n:
            break
        frames.append(f); total += len(f)
    t = time.perf_counter()
    if kind == "literal":
        n_entries = literal_algorithm1(frames, MATCH_DISTANCE, RATIO)
    else:
        if pca_dim:
            pca = PCA.fit(np.concatenate(frames), pca_dim)
            frames = [pca.transform(f) for f in frames]
        db = FeatureDatabase(MATCH_DISTANCE, RATIO)
        db.build(frames)
        n_entries = len(db.entries_)
    secs = time.perf_counter() - t
    queue.put((secs, n_entries, total, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024))


def run_isolated(kind, path, n, pca_dim=None):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_worker, args=(kind, path, n, pca_dim, q))
    p.start()
    out = q.get()
    p.join()
    return out


def bench_build(sizes, skip_literal_above):
    n_frames = int(np.ceil(max(sizes) / 180)) + 10
    t = time.perf_counter()
    frames = augmented_frames(n_frames)
    print(f"  pooled {sum(map(len, frames))} descriptors in {len(frames)} frames "
          f"({time.perf_counter() - t:.0f} s of extraction)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npz"
        np.savez(path, **{f"f{i:05d}": f for i, f in enumerate(frames)})
        base = run_isolated("none", path, 0)   # an empty run: the interpreter's own RSS
        print(f"  (a process that loads the pool and builds nothing peaks at {base[3]:.0f} MiB RSS)")
        for n in sizes:
            ours = run_isolated("ours", path, n)
            line = (f"  N={ours[2]:6d}  ours {ours[0]:7.2f} s, {ours[1]:6d} entries, "
                    f"peak {ours[3]:5.0f} MiB")
            if n <= skip_literal_above:
                lit = run_isolated("literal", path, n)
                line += (f" | literal {lit[0]:7.2f} s, {lit[1]:6d} entries, peak {lit[3]:5.0f} MiB"
                         f" | speed-up {lit[0] / ours[0]:5.1f}x, entries differ "
                         f"{100 * abs(ours[1] - lit[1]) / lit[1]:.3f} %")
            print(line, flush=True)
        n = max(sizes)
        for dim in (64, 32):
            r = run_isolated("ours", path, n, dim)
            print(f"  N={r[2]:6d}  ours with pca_dim={dim}: {r[0]:7.2f} s, {r[1]:6d} entries, "
                  f"peak {r[3]:5.0f} MiB")


# -- 3. campus recall ---------------------------------------------------------------------
def campus_recall():
    db_paths = list_images(CAMPUS)
    q_paths = list_images(CAMPUS / "holdout")
    truth = {}
    with open(CAMPUS / "ground_truth.csv") as fh:
        for row in csv.DictReader(fh):
            truth[Path(row["query"]).name] = set(row["matches"].split(";"))
    ref = extract_sift(db_paths, CFG).descriptors
    work = extract_sift(q_paths, CFG).descriptors
    names = [p.name for p in db_paths]
    for pca_dim in (None, 64, 32):
        for md in (150.0, 200.0, 250.0, 300.0):
            cfg = {"match_distance": md, "ratio": RATIO, "min_views": 1,
                   "max_view_fraction": 1.0, "pca_dim": pca_dim}
            bits = binarise_descriptors(ref, work, cfg)
            r = bits.reference.astype(float).toarray()
            w = bits.working.astype(float).toarray()
            rn = r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
            wn = w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
            best = (wn @ rn.T).argmax(axis=1)
            hits = sum(names[b] in truth[q.name] for b, q in zip(best, q_paths))
            print(f"  pca_dim={str(pca_dim):4s} match_distance={md:5.0f}: {bits.info['n_entries']:5d} "
                  f"entries, {bits.info['mean_bits_reference']:5.1f} bits/ref view, "
                  f"{bits.info['mean_bits_working']:5.1f} bits/query, recall@1 {hits}/{len(q_paths)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10_000, 30_000, 100_000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-literal-above", type=int, default=10 ** 9,
                    help="do not run the literal algorithm above this many descriptors")
    ap.add_argument("--threads", type=int, default=1, help="threads for BLAS and cKDTree")
    ap.add_argument("--only", choices=["extract", "build", "recall"], nargs="*")
    args = ap.parse_args()
    only = set(args.only or ["extract", "build", "recall"])
    cv2.setNumThreads(THREADS)
    if not CAMPUS.is_dir():
        sys.exit(f"{CAMPUS}: campus photos not found (expected ../shared/datasets beside the repo)")
    if "extract" in only:
        print("1. SIFT extraction (median of", args.repeats, "repeats)")
        bench_extraction("campus", list_images(CAMPUS) + list_images(CAMPUS / "holdout"), args.repeats)
        sample = sorted((ROOT / "data_samples" / "floor").glob("*/camera*")) \
            if (ROOT / "data_samples" / "floor").is_dir() else []
        if not sample:
            print("  data_samples/floor/*/camera*/ absent: skipped")
        for folder in sample:
            bench_extraction(str(folder.relative_to(ROOT)), list_images(folder), args.repeats)
    if "build" in only:
        print(f"2. Feature database build (match_distance {MATCH_DISTANCE}, ratio {RATIO})")
        bench_build(args.sizes, args.skip_literal_above)
    if "recall" in only:
        print("3. Campus recall@1, cosine nearest neighbour on the presence bits")
        campus_recall()


if __name__ == "__main__":
    main()
