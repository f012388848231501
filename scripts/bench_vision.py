"""Benchmark of the camera side: SIFT extraction and the Algorithm 1 feature database.

Prints, each measured in this run against a reference measured in the same run:
  1. extraction time per image: ``extract_sift`` vs a bare loop of ``cv2.imread`` +
     ``SIFT.detectAndCompute`` (target <= 1.15x), on the campus photos and, when present, on
     the shipped sample's camera frames;
  2. database build at 10k / 30k / 100k real SIFT descriptors (frames pooled from the campus
     photos and the sample's camera frames, augmented by crops, rotations and scale changes):
     our build with ``index: exact`` and ``index: flann`` vs the literal Algorithm 1 (scipy
     cKDTree rebuilt after every frame): median time, speed-up, entries and their difference,
     the share of descriptors assigned to a different entry (entries compared by the
     descriptor that created them), peak RSS of each in a fresh process (and its growth over
     the process's RSS after loading the frames); then 300k and 1M for our builds only, with
     the fitted exponent of time vs N; the exact build with ``pca_dim`` 64 and 32;
  3. recall@1 on the campus set (20 database photos, 5 holdout queries) of a cosine nearest
     neighbour on the presence bits, over several ``match_distance`` values.

Usage: .venv/bin/python scripts/bench_vision.py [--only build] [--repeats 3] [--skip-literal-100k]
       [--big-sizes 300000 1000000] [--exact-max 300000] [--pool-cache /tmp/pool.npz]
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
from bmmplace.features.featuredb import FeatureDatabase, binarise_descriptors  # noqa: E402
from bmmplace.features.vision import PCA, extract_sift, list_images  # noqa: E402

CAMPUS = ROOT.parent / "shared" / "datasets" / "images" / "campus"
CFG = {
    "n_features": 200,
    "resize_max_side": None,
    "contrast_threshold": 0.04,
    "edge_threshold": 10.0,
    "sigma": 1.6,
    "whole_image": {"enabled": False},
}  # SIFT alone vs a bare cv2 loop
MATCH_DISTANCE, RATIO = 250.0, 0.8
FLANN = {"flann_trees": 4, "flann_checks": 64, "index_buffer": 16384}  # the binarise.vision defaults


# -- 1. extraction ------------------------------------------------------------------------
def bare_loop(paths):
    sift = cv2.SIFT_create(nfeatures=CFG["n_features"])
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        sift.detectAndCompute(img, None)


def bench_extraction(name, paths, repeats):
    ours, bare = [], []
    for _ in range(repeats):  # interleaved, so load from other jobs hits both alike
        t = time.perf_counter()
        bare_loop(paths)
        bare.append((time.perf_counter() - t) / len(paths))
        t = time.perf_counter()
        extract_sift(paths, CFG)
        ours.append((time.perf_counter() - t) / len(paths))
    o, b = statistics.median(ours), statistics.median(bare)
    print(
        f"  {name:28s} {len(paths):4d} images  extract_sift {1e3 * o:7.1f} ms/img   "
        f"bare loop {1e3 * b:7.1f} ms/img   ratio {o / b:.3f}"
    )


# -- 2. database build --------------------------------------------------------------------
SAMPLE = ROOT / "data_samples" / "floor"


def pool_photos():
    """Grey images to augment: the campus photos, then the sample's camera frames (if present)."""
    paths = list_images(CAMPUS) + list_images(CAMPUS / "holdout")
    if SAMPLE.is_dir():
        for folder in sorted(SAMPLE.glob("*/camera*")):
            paths += list_images(folder)
    return paths


def augmented_frames(n_descriptors, seed=0):
    """Frames of real SIFT descriptors under random crops, rotations and scale changes.

    Each photo yields several consecutive augmented frames (a robot seeing one place a few
    times in a row), photos in order, until ``n_descriptors`` descriptors are pooled.
    """
    rng = np.random.default_rng(seed)
    paths = pool_photos()
    sift = cv2.SIFT_create(nfeatures=CFG["n_features"])
    frames, total, rep = [], 0, 0
    per_photo = max(1, int(np.ceil(n_descriptors / 150 / len(paths))))
    while total < n_descriptors:
        for p in paths:
            img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            h, w = img.shape
            for _ in range(per_photo):
                s = rng.uniform(0.6, 1.2)
                a = rng.uniform(-25, 25)
                m = cv2.getRotationMatrix2D((w / 2, h / 2), a, s)
                warped = cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT)
                cw, ch = int(w * rng.uniform(0.6, 1.0)), int(h * rng.uniform(0.6, 1.0))
                x0, y0 = rng.integers(0, w - cw + 1), rng.integers(0, h - ch + 1)
                _, d = sift.detectAndCompute(warped[y0 : y0 + ch, x0 : x0 + cw], None)
                if d is not None and len(d):
                    frames.append(d.astype(np.float32))
                    total += len(d)
            if total >= n_descriptors:
                break
        rep += 1
    return frames


def literal_algorithm1(frames, match_distance, ratio):
    """Algorithm 1 as the paper states it: query the tree per frame, then rebuild it.

    Returns, per descriptor, the index of the descriptor that created its entry.
    """
    from scipy.spatial import cKDTree

    entries = np.zeros((0, frames[0].shape[1]))
    creators = np.zeros(0, np.int64)
    out = []
    tree = None
    bound = match_distance / ratio  # a farther second neighbour cannot fail the ratio test
    row = 0
    for f in frames:
        f = f.astype(np.float64)
        rows = np.arange(row, row + len(f))
        row += len(f)
        if tree is None:
            hit = np.zeros(len(f), bool)
            nn = np.zeros(len(f), np.int64)
        else:
            d, nn = tree.query(f, k=2, distance_upper_bound=bound, workers=THREADS)
            hit = (d[:, 0] < match_distance) & (d[:, 0] < ratio * d[:, 1])
            nn = nn[:, 0]
        who = rows.copy()
        who[hit] = creators[nn[hit]]
        out.append(who)
        entries = np.concatenate([entries, f[~hit]])
        creators = np.concatenate([creators, rows[~hit]])
        tree = cKDTree(entries)  # destroy and rebuild with the unique points
    return np.concatenate(out)


def peak_rss_mib() -> float:
    """This process's peak RSS (VmHWM).  Not ru_maxrss: Linux carries that over from the parent
    across the spawn's exec, so a child would report the parent's peak (the whole pool)."""
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _worker(kind, path, n, pca_dim, out_path, queue):
    cv2.setNumThreads(THREADS)
    frames, total = [], 0
    with np.load(path, allow_pickle=False) as npz:  # lazily: only the frames needed
        for key in sorted(npz.files):
            if total >= n:
                break
            f = npz[key]
            frames.append(f)
            total += len(f)
    base = peak_rss_mib()
    t = time.perf_counter()
    creators = None
    if kind == "literal":
        creators = literal_algorithm1(frames, MATCH_DISTANCE, RATIO)
        n_entries = int((creators == np.arange(len(creators))).sum())
    elif kind in ("exact", "flann"):
        if pca_dim:
            pca = PCA.fit(np.concatenate(frames), pca_dim)
            frames = [pca.transform(f) for f in frames]
        db = FeatureDatabase(MATCH_DISTANCE, RATIO, index=kind, **FLANN)
        ids = np.concatenate(db.build(frames))
        n_entries = len(db.entries_)
        first = np.full(n_entries, -1, np.int64)
        first[ids[::-1]] = np.arange(len(ids))[::-1]  # creator = first descriptor of each entry
        creators = first[ids]
    else:
        n_entries = 0
    secs = time.perf_counter() - t
    if creators is not None and out_path:
        np.save(out_path, creators)
    queue.put((secs, n_entries, total, peak_rss_mib(), base))


def run_isolated(kind, path, n, pca_dim=None, out_path=None):
    """One build in a fresh spawned process: (seconds, entries, N, peak RSS MiB, RSS before)."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_worker, args=(kind, path, n, pca_dim, out_path, q))
    p.start()
    out = q.get()
    p.join()
    return out


def median_run(kind, path, n, repeats, out_path=None):
    runs = [run_isolated(kind, path, n, out_path=out_path if i == 0 else None) for i in range(repeats)]
    return (statistics.median(r[0] for r in runs),) + runs[0][1:] + (len(runs),)


def bench_build(sizes, big_sizes, repeats, skip_literal_100k, exact_max, pool_cache):
    need = max(sizes + big_sizes)
    t = time.perf_counter()
    cache = Path(pool_cache) if pool_cache else None
    if cache is not None and cache.is_file():
        with np.load(cache, allow_pickle=False) as z:
            frames = [z[k] for k in sorted(z.files)]
        print(f"  descriptor pool read from {cache} (delete it to re-extract)")
    else:
        frames = []
    if sum(map(len, frames)) < need:
        frames = augmented_frames(need)
        if cache is not None:
            np.savez(cache, **{f"f{i:06d}": f for i, f in enumerate(frames)})
    print(
        f"  pool: {sum(map(len, frames))} descriptors in {len(frames)} frames from "
        f"{len(pool_photos())} photos ({time.perf_counter() - t:.0f} s); FLANN {FLANN}"
    )
    times = {"exact": [], "flann": []}
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frames.npz"
        np.savez(path, **{f"f{i:06d}": f for i, f in enumerate(frames)})
        hdr = (
            f"  {'N':>8s} {'build':7s} {'time s':>8s} {'entries':>8s} {'peak MiB':>9s} "
            f"{'(+build)':>9s} {'speed-up':>9s} {'entries vs lit':>15s} {'other entry':>12s}"
        )
        print(hdr)
        for n in sizes + big_sizes:
            lit = None
            if n in sizes and not (skip_literal_100k and n >= 100_000):
                lit = median_run("literal", path, n, repeats if n <= 30_000 else 1, Path(tmp) / "lit.npy")
                print(
                    f"  {lit[2]:8d} {'literal':7s} {lit[0]:8.2f} {lit[1]:8d} {lit[3]:9.0f} "
                    f"{lit[3] - lit[4]:+9.0f}   (median of {lit[5]})",
                    flush=True,
                )
            elif n in sizes:
                print(f"  {n:8d} literal  skipped (--skip-literal-100k): no ratios at this size")
            for kind in ("exact", "flann"):
                if kind == "exact" and n > exact_max:
                    print(f"  {n:8d} exact    skipped (above --exact-max {exact_max})")
                    continue
                r = median_run(kind, path, n, repeats if n <= 100_000 else 1, Path(tmp) / f"{kind}.npy")
                times[kind].append((r[2], r[0]))
                line = f"  {r[2]:8d} {kind:7s} {r[0]:8.2f} {r[1]:8d} {r[3]:9.0f} {r[3] - r[4]:+9.0f}"
                if lit is not None:
                    a = np.load(Path(tmp) / "lit.npy", allow_pickle=False)
                    b = np.load(Path(tmp) / f"{kind}.npy", allow_pickle=False)
                    line += (
                        f" {lit[0] / r[0]:8.1f}x {100 * (r[1] - lit[1]) / lit[1]:+14.3f}% "
                        f"{100 * np.mean(a != b):11.3f}%"
                    )
                line += (
                    f"   (median of {r[5]}; peak {r[3] / lit[3]:.2f}x literal's)" if lit else f"   (median of {r[5]})"
                )
                print(line, flush=True)
        for kind, pts in times.items():
            if len(pts) >= 3:
                nn, tt = np.log([p[0] for p in pts]), np.log([max(p[1], 1e-3) for p in pts])
                tail = slice(-3, None)
                k_all = np.polyfit(nn, tt, 1)[0]
                k_tail = np.polyfit(nn[tail], tt[tail], 1)[0]
                print(f"  {kind}: time ~ N^{k_all:.2f} over all sizes, N^{k_tail:.2f} over the largest three")
        n = max(sizes)
        for dim in (64, 32):
            r = run_isolated("exact", path, n, dim)
            print(f"  {r[2]:8d} exact with pca_dim={dim}: {r[0]:7.2f} s, {r[1]:6d} entries, peak {r[3]:5.0f} MiB")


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
            cfg = {"match_distance": md, "ratio": RATIO, "min_views": 1, "max_view_fraction": 1.0, "pca_dim": pca_dim}
            bits = binarise_descriptors(ref, work, cfg)
            r = bits.reference.astype(float).toarray()
            w = bits.working.astype(float).toarray()
            rn = r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
            wn = w / np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
            best = (wn @ rn.T).argmax(axis=1)
            hits = sum(names[b] in truth[q.name] for b, q in zip(best, q_paths))
            print(
                f"  pca_dim={str(pca_dim):4s} match_distance={md:5.0f}: {bits.info['n_entries']:5d} "
                f"entries, {bits.info['mean_bits_reference']:5.1f} bits/ref view, "
                f"{bits.info['mean_bits_working']:5.1f} bits/query, recall@1 {hits}/{len(q_paths)}"
            )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[10_000, 30_000, 100_000],
        help="sizes where the literal Algorithm 1 is run as the reference",
    )
    ap.add_argument(
        "--big-sizes",
        type=int,
        nargs="*",
        default=[300_000, 1_000_000],
        help="larger sizes, our builds only (growth rate)",
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument(
        "--skip-literal-100k",
        action="store_true",
        help="do not run the literal algorithm at 100k and above (printed as skipped)",
    )
    ap.add_argument(
        "--exact-max", type=int, default=300_000, help="do not run the exact build above this many descriptors"
    )
    ap.add_argument(
        "--pool-cache", default=None, help="npz file keeping the extracted descriptor pool between runs (inputs only)"
    )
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
        sample = (
            sorted((ROOT / "data_samples" / "floor").glob("*/camera*"))
            if (ROOT / "data_samples" / "floor").is_dir()
            else []
        )
        if not sample:
            print("  data_samples/floor/*/camera*/ absent: skipped")
        for folder in sample:
            bench_extraction(str(folder.relative_to(ROOT)), list_images(folder), args.repeats)
    if "build" in only:
        print(f"2. Feature database build (match_distance {MATCH_DISTANCE}, ratio {RATIO})")
        bench_build(args.sizes, args.big_sizes, args.repeats, args.skip_literal_100k, args.exact_max, args.pool_cache)
    if "recall" in only:
        print("3. Campus recall@1, cosine nearest neighbour on the presence bits")
        campus_recall()


if __name__ == "__main__":
    main()
