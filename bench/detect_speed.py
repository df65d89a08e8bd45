"""Detection speed with and without the second pass on a crop around a small robot.

    python bench/detect_speed.py DIR... [--model M] [--frames 160] [--batch 8]

DIR: a folder of episodes (`DIR/episodes/*/images/*`) or one episode (`DIR/images/*`). Per
folder, frames per second of `detect` (one pass) and of `detect_zoomed` (the pipeline's default,
`ZoomConfig()`) on the first `--frames` images in batches of `--batch`, 2 threads, after one
warm-up batch, and how many frames the second pass was kept for.
"""

import argparse
import glob
import os
import time

import torch

from ctrnetx.data.io import read_image
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import ZoomConfig, detect, detect_zoomed


def _images(folder: str, limit: int) -> list:
    paths = sorted(glob.glob(os.path.join(folder, "episodes", "*", "images", "*")) or glob.glob(os.path.join(folder, "images", "*")))
    if not paths:
        raise SystemExit(f"no images under {folder}/episodes/*/images or {folder}/images")
    return [read_image(p) for p in paths[:limit]]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--batch", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    print("| folder | frames | one pass frames/s | with the second pass frames/s | frames detected twice |")
    print("|---|---|---|---|---|")
    for folder in args.dirs:
        images = _images(folder, args.frames)
        rates, twice = [], 0
        for zoom in (None, ZoomConfig()):
            run = (lambda b: detect(model, b)) if zoom is None else (lambda b: detect_zoomed(model, b, zoom=zoom))
            run(images[: args.batch])
            t0 = time.perf_counter()
            for s in range(0, len(images), args.batch):
                d = run(images[s : s + args.batch])
                if zoom is not None:
                    twice += int(d.zoomed.sum())
            rates.append(len(images) / (time.perf_counter() - t0))
        print(f"| {os.path.basename(os.path.normpath(folder))} | {len(images)} | {rates[0]:.1f} | {rates[1]:.1f} | {twice} |")


if __name__ == "__main__":
    main()
