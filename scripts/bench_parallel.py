"""Benchmark of the parallel engine and of memory on long inputs.

Prints, each figure measured in this run against a reference measured in the same run:
  1. extraction speed: ``bmmplace extract --jobs 2`` vs ``--jobs 1`` on the same images (the
     first ``--frames`` of the gardenspoint-day reference and query folders, 200 frames of
     960 x 540 by default; the shipped sample when they are missing), each in a fresh process,
     best of ``--repeats``; target >= 1.7x;
  2. peak RSS of extract, binarise and build-fim, each stage in a fresh process, on a synthetic
     CARMEN log of ``--scans`` scans (default 100,000) and on one a tenth as long: the log is
     the first scans of a short real log (intel-corrected) repeated, each copy with range noise
     and its poses shifted, written to a temporary folder.  Printed next to the artifacts' sizes
     (on disk, and the bytes of their arrays), with the growth of RSS from the short to the
     long log against the growth of the arrays;
  3. the same on a folder of ``--images`` synthetic small frames (default 5,000, and a tenth).

Usage: .venv/bin/python scripts/bench_parallel.py [--only speed|laser|images] [--repeats 1] [--frames 100]
       [--scans 100000] [--images 5000] [--keep DIR]
Data: ../shared/datasets (README there); nothing is written into the repository.
"""

from __future__ import annotations

import argparse
import gzip
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "datasets"
GARDENS = SHARED / "images" / "gardenspoint-day"
INTEL = SHARED / "laser" / "intel-corrected.log.gz"
BIN = Path(sys.executable).parent / "bmmplace"
STAGES = ("extract", "binarise", "build-fim")


LAST_CPU = [0.0]  # CPU seconds (user + system, its worker processes included) of the last command


def run_measured(args: list[str], env=None) -> tuple[float, float]:
    """(wall seconds, peak RSS in MiB) of one command in a fresh process; its CPU time in LAST_CPU."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    err = proc.stderr.read().decode(errors="replace")
    proc.stderr.close()
    # wait4's usage includes the command's own waited-for children: the pool's workers.
    LAST_CPU[0] = usage.ru_utime + usage.ru_stime
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"command failed ({code}): {' '.join(args)}\n{err[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0


def h5_array_bytes(path: Path) -> int:
    """Bytes of every dataset of an HDF5 file, uncompressed (what a reader holds in memory)."""
    import h5py

    total = 0

    def visit(_, obj):
        nonlocal total
        if isinstance(obj, h5py.Dataset):
            total += obj.size * obj.dtype.itemsize

    with h5py.File(path, "r") as f:
        f.visititems(visit)
    return total


# --------------------------------------------------------------------------- 1. speed


def bench_speed(tmp: Path, repeats: int, per_folder: int) -> None:
    if (GARDENS / "ref").is_dir():
        sets = [
            f"--set=dataset.reference={GARDENS / 'ref'}",
            f"--set=dataset.working={GARDENS / 'query'}",
            f"--set=dataset.max_views={per_folder}",
        ]
        cfg = ROOT / "configs" / "image-folders.yaml"
        what = f"gardenspoint-day, {2 * per_folder} frames of 960 x 540"
    else:
        cfg, sets, what = ROOT / "configs" / "sample.yaml", [], "the shipped sample"
    print(f"\n1. extraction, {what}: --jobs 2 vs --jobs 1 (fresh process each, best of {repeats})")
    best = {}
    for jobs in (1, 2):
        times = []
        for r in range(repeats):
            out = tmp / f"speed-j{jobs}-{r}"
            wall, rss = run_measured(
                [str(BIN), "extract", "-q", "-c", str(cfg), *sets, "-o", str(out), f"--jobs={jobs}"]
            )
            times.append(wall)
            cpu = LAST_CPU[0]
            shutil.rmtree(out, ignore_errors=True)
        best[jobs] = min(times)
        load = os.getloadavg()[0]
        print(
            f"   --jobs {jobs}: {best[jobs]:7.2f} s  (runs: {', '.join(f'{t:.2f}' for t in times)}); "
            f"last run {cpu:.1f} CPU s = {cpu / wall:.2f} cores busy; load average now {load:.2f}"
        )
    print(f"   speed-up --jobs 2 / --jobs 1: {best[1] / best[2]:.2f}x  (target >= 1.7x)")


# --------------------------------------------------------------------------- 2. laser log


def write_long_log(src: Path, dst: Path, n_scans: int, seed: int = 0) -> None:
    """A CARMEN FLASER log of ``n_scans`` scans: ``src``'s scans repeated, each copy with 1 cm
    range noise and its poses shifted 100 m, timestamps increasing."""
    rng = np.random.default_rng(seed)
    scans = []
    with gzip.open(src, "rt") if src.suffix == ".gz" else open(src) as fh:
        for line in fh:
            tok = line.split()
            if tok and tok[0] == "FLASER":
                n = int(tok[1])
                scans.append((np.array(tok[2 : 2 + n], float), np.array(tok[2 + n : 8 + n], float)))
    if not scans:
        raise SystemExit(f"{src}: no FLASER scans")
    with open(dst, "w") as out:
        for i in range(n_scans):
            r, pose = scans[i % len(scans)]
            copy = i // len(scans)
            noisy = np.where(r < 81.0, np.maximum(0.01, r + rng.normal(0, 0.01, r.shape)), r)
            p = pose.copy()
            p[[0, 3]] += 100.0 * copy
            t = 0.1 * i
            out.write(
                f"FLASER {len(r)} {' '.join(f'{v:.3f}' for v in noisy)} {' '.join(f'{v:.4f}' for v in p)} "
                f"{t:.3f} bench {t:.3f}\n"
            )


def bench_stages(name: str, cfg_args: list[str], out: Path) -> dict:
    """Peak RSS and wall time of each of extract, binarise, build-fim (fresh process each)."""
    res = {}
    for stage in STAGES:
        wall, rss = run_measured([str(BIN), stage, "-q", *cfg_args, "-o", str(out)])
        art = out / {"extract": "features.h5", "binarise": "binary.h5", "build-fim": "fim.h5"}[stage]
        res[stage] = {
            "wall": wall,
            "rss": rss,
            "disk": art.stat().st_size / 2**20,
            "arrays": h5_array_bytes(art) / 2**20,
        }
    return res


def print_table(title: str, sizes: list[int], results: dict) -> None:
    print(f"\n{title}")
    print("   size      stage       wall s   peak RSS MiB   artifact on disk MiB   its arrays MiB")
    for n in sizes:
        for stage, r in results[n].items():
            print(
                f"   {n:>8,}  {stage:<10} {r['wall']:8.1f}   {r['rss']:12.0f}   {r['disk']:20.1f}   {r['arrays']:14.1f}"
            )
    small, big = sizes
    for stage in STAGES:
        a, b = results[small][stage], results[big][stage]
        print(
            f"   {stage:<10} x{big / small:.0f} views: peak RSS +{b['rss'] - a['rss']:.0f} MiB "
            f"(x{b['rss'] / a['rss']:.2f}); its artifact's arrays +{b['arrays'] - a['arrays']:.0f} MiB"
        )


def bench_laser(tmp: Path, n_scans: int) -> None:
    sizes = [n_scans // 10, n_scans]
    results = {}
    for n in sizes:
        log = tmp / f"long-{n}.log"
        write_long_log(INTEL, log, n)
        cfg = ["-c", str(ROOT / "configs" / "laser-log.yaml"), f"--set=dataset.path={log}", "--set=parallel.jobs=1"]
        results[n] = bench_stages("laser", cfg, tmp / f"laser-{n}")
        log.unlink()
    print_table(f"2. synthetic laser log (from {INTEL.name}), extract -> build-fim, --jobs 1", sizes, results)


# --------------------------------------------------------------------------- 3. images


def write_images(folder: Path, n: int, seed: int) -> None:
    """``n`` small textured frames (96 x 72 PNG): blobs and edges SIFT finds keypoints on."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur((rng.random((72, 96 * 4)) * 255).astype(np.uint8), (0, 0), 2.0)
    for i in range(n):
        x0 = int(rng.integers(0, base.shape[1] - 96))
        img = base[:, x0 : x0 + 96].copy()
        for _ in range(6):
            c = (int(rng.integers(0, 96)), int(rng.integers(0, 72)))
            cv2.circle(img, c, int(rng.integers(3, 12)), int(rng.integers(0, 255)), -1)
        cv2.imwrite(str(folder / f"frame{i:06d}.png"), img)


def bench_images(tmp: Path, n_images: int) -> None:
    sizes = [n_images // 10, n_images]
    results = {}
    for n in sizes:
        ref, work = tmp / f"img-{n}" / "ref", tmp / f"img-{n}" / "work"
        write_images(ref, n // 2, 1)
        write_images(work, n - n // 2, 2)
        cfg = [
            "-c",
            str(ROOT / "configs" / "image-folders.yaml"),
            f"--set=dataset.reference={ref}",
            f"--set=dataset.working={work}",
            "--set=parallel.jobs=1",
        ]
        results[n] = bench_stages("images", cfg, tmp / f"images-{n}")
        shutil.rmtree(tmp / f"img-{n}")
    print_table("3. synthetic image folders (96 x 72 frames), extract -> build-fim, --jobs 1", sizes, results)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["speed", "laser", "images"], default=None)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--frames", type=int, default=100, help="speed: frames taken from each gardenspoint folder")
    ap.add_argument("--scans", type=int, default=100_000)
    ap.add_argument("--images", type=int, default=5_000)
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it")
    args = ap.parse_args(argv)
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="bench-parallel-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"bench_parallel: {os.cpu_count()} cores, work folder {tmp}")
    try:
        if args.only in (None, "speed"):
            bench_speed(tmp, args.repeats, args.frames)
        if args.only in (None, "laser"):
            bench_laser(tmp, args.scans)
        if args.only in (None, "images"):
            bench_images(tmp, args.images)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
