"""Harder copies of an image set: the working walk at night, at another resolution, or both
sides in small frames (``make stress``).

An image set (``ref/``, ``query/``, ``ground_truth.csv``, as under ``../shared/datasets/images``)
is rewritten into ``OUT/images/<set>-<variant>/`` with the same file names, so the ground truth
holds unchanged and ``scripts/results.py --shared OUT`` scores bmmplace against the peers on it:

  * ``night``: the working frames darkened (gamma 2.4 and half the exposure), a sodium-lamp
    colour cast, one lamp's glow at a random place in the upper half, blur and sensor noise, and
    shrunk to ``--night-size`` (a second camera, as a night walk usually is); the reference is
    the day's frames as they are;
  * ``mixed``: the working frames shrunk to ``--mixed-size``, nothing else changed;
  * ``small``: both sides shrunk to ``--small-size`` (a low-resolution corridor camera).

These are stand-ins for the kinds of set the shared data lacks (a walk by day and again by
night; small frames), not measurements of them: a real night differs in ways a transform does
not make (lit windows, headlights, motion blur).  The transforms are seeded, so a copy is the
same on every run.

    .venv/bin/python scripts/stress_images.py ../shared/datasets/images/gardenspoint-day -o runs/stress-data
    .venv/bin/python scripts/results.py --shared runs/stress-data --out runs/stress --no-combinations
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

log = logging.getLogger("stress_images")

VARIANTS = ("night", "mixed", "small")
EXTS = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}


def night(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A day frame (BGR uint8) as a dark, lamp-lit one."""
    f = img.astype(np.float32) / 255.0
    f = f**2.4 * 0.55  # darker, the shadows crushed
    f = f * np.array([0.55, 0.8, 1.15], np.float32)  # BGR: the orange of sodium lamps
    h, w = f.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cx, cy = rng.uniform(0.2, 0.8) * w, rng.uniform(0.1, 0.5) * h
    glow = 0.25 * np.exp(-(((xx - cx) / (0.25 * w)) ** 2 + ((yy - cy) / (0.25 * h)) ** 2))
    f = f + glow[..., None] * np.array([0.6, 0.85, 1.0], np.float32)
    f = cv2.GaussianBlur(f, (0, 0), 1.2)
    f = f + rng.normal(0.0, 0.02, f.shape).astype(np.float32)
    return np.clip(f * 255.0, 0, 255).astype(np.uint8)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT (e.g. 640x360)") from None
    if w < 4 or h < 4:
        raise argparse.ArgumentTypeError(f"{text!r}: both sides must be at least 4 pixels")
    return w, h


def _frames(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in EXTS)


def _write(path: Path, img: np.ndarray) -> None:
    params = [cv2.IMWRITE_JPEG_QUALITY, 90] if path.suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(path), img, params):
        raise SystemExit(f"Error: {path}: could not be written (check the folder is writable)")


def _copy_side(src: Path, dst: Path, transform) -> int:
    dst.mkdir(parents=True, exist_ok=True)
    frames = _frames(src)
    for p in frames:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise SystemExit(f"Error: {p}: not a readable image (remove it or replace it)")
        _write(dst / p.name, transform(img))
    return len(frames)


def shrink_set(src: Path, dst: Path, size: tuple[int, int]) -> None:
    """``src``'s set with every frame of both sides resized to ``size`` (W, H), and its CSV
    and text files, into ``dst`` (a set of the same place at a lower camera resolution)."""

    def shrink(img):
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA)

    _copy_side(src / "query", dst / "query", shrink)
    _copy_side(src / "ref", dst / "ref", shrink)
    _copy_extras(src, dst)


def _copy_extras(src: Path, dst: Path) -> None:
    for extra in sorted(src.glob("*.csv")) + sorted(src.glob("*.txt")):
        shutil.copyfile(extra, dst / extra.name)


def make_variant(src: Path, out: Path, variant: str, size: tuple[int, int], seed: int = 0) -> Path:
    """``src``'s set rewritten as ``variant`` into ``out/images/<name>-<variant>/``; returns it."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r} (one of {', '.join(VARIANTS)})")
    dst = out / "images" / f"{src.name}-{variant}"
    tmp = dst.with_name(dst.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rng = np.random.default_rng(seed)

    def shrink(img):
        return cv2.resize(img, size, interpolation=cv2.INTER_AREA)

    if variant == "night":
        _copy_side(src / "query", tmp / "query", lambda im: shrink(night(im, rng)))
        (tmp / "ref").symlink_to((src / "ref").resolve(), target_is_directory=True)
    elif variant == "mixed":
        _copy_side(src / "query", tmp / "query", shrink)
        (tmp / "ref").symlink_to((src / "ref").resolve(), target_is_directory=True)
    else:
        shrink_set(src, tmp, size)
    if variant != "small":
        _copy_extras(src, tmp)
    # Written whole, then moved into place: an interrupted run leaves no half set to be scored.
    shutil.rmtree(dst, ignore_errors=True)
    tmp.rename(dst)
    return dst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", type=Path, help="image set folders (ref/, query/, ground_truth.csv)")
    ap.add_argument("-o", "--out", type=Path, required=True, help="folder to write images/<set>-<variant>/ into")
    ap.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    ap.add_argument("--night-size", type=_size, default=(640, 360), help="night working frames (WxH)")
    ap.add_argument("--mixed-size", type=_size, default=(640, 360), help="mixed: working frames (WxH)")
    ap.add_argument("--small-size", type=_size, default=(160, 120), help="small: both sides (WxH)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    sizes = {"night": args.night_size, "mixed": args.mixed_size, "small": args.small_size}
    for src in args.sets:
        for side in ("ref", "query"):
            if not (src / side).is_dir():
                print(f"Error: {src}: no {side}/ folder (give an image set laid out as ref/, query/)", file=sys.stderr)
                return 2
        if not (src / "ground_truth.csv").is_file():
            print(f"Error: {src}: no ground_truth.csv (the copies are scored by it)", file=sys.stderr)
            return 2
        for variant in args.variants:
            dst = make_variant(src, args.out, variant, sizes[variant], seed=args.seed)
            log.info("stress_images: %s -> %s", src, dst)
    return 0


if __name__ == "__main__":
    sys.exit(main())
