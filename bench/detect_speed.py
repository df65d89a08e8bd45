"""Detection speed with and without the second pass on a crop around a small robot.

    python bench/detect_speed.py DIR... [--model M] [--frames 160] [--batch 8]

DIR: a folder of episodes (`DIR/episodes/*/images/*`) or one episode (`DIR/images/*`). Per
folder, frames per second of `detect` (one pass), of `detect_zoomed` (the second pass,
`ZoomConfig()`) and of `detect_zoomed` with a `RobotTrack` per episode (the pipeline's default:
each batch detected straight on the crop around the robot of the batch before), on the first
`--frames` images in time order, in batches of `--batch` within an episode (with a track: the
first frame alone, `frame_batches`, as the pipeline does), fused over `--scales`, 2 threads, after one warm-up batch;
and how many frames were detected on a crop, and how many of those in one pass.
"""

import argparse
import glob
import os
import time

import torch

from ctrnetx.data.io import read_image
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import RobotTrack, ZoomConfig, detect, detect_zoomed, frame_batches


def _episodes(folder: str, limit: int) -> list[list]:
    """The images of `folder`'s episodes, each episode's in order, `limit` images in all."""
    dirs = sorted(glob.glob(os.path.join(folder, "episodes", "*", "images"))) or [os.path.join(folder, "images")]
    out, left = [], limit
    for d in dirs:
        paths = sorted(glob.glob(os.path.join(d, "*")), key=lambda p: (len(p), p))  # frame_2 before frame_10
        if paths and left > 0:
            out.append([read_image(p) for p in paths[:left]])
            left -= len(out[-1])
    if not out:
        raise SystemExit(f"no images under {folder}/episodes/*/images or {folder}/images")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=160)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--scales", default="1", help="comma-separated network input scales whose heatmaps are fused (`CalibrationConfig.detect_scales`)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    scales = tuple(float(x) for x in args.scales.split(","))
    print("| folder | frames | one pass frames/s | with the second pass frames/s | tracked (default) frames/s | frames on a crop: untracked / tracked, of which in one pass |")
    print("|---|---|---|---|---|---|")
    for folder in args.dirs:
        episodes = _episodes(folder, args.frames)
        n = sum(len(e) for e in episodes)
        rates, on_crop, one_pass = [], [0, 0], 0
        for how in ("one", "zoom", "track"):
            zoom = None if how == "one" else ZoomConfig()
            detect_zoomed(model, episodes[0][: args.batch], zoom=zoom, scales=scales)  # warm-up
            t0 = time.perf_counter()
            for images in episodes:
                track = RobotTrack() if how == "track" else None
                for frames in frame_batches(len(images), args.batch, track is not None):
                    batch = images[frames.start : frames.stop]
                    d = detect(model, batch, scales=scales) if zoom is None else detect_zoomed(model, batch, zoom=zoom, track=track, scales=scales)
                    if zoom is not None:
                        on_crop[how == "track"] += int(d.zoomed.sum())
                if track is not None:
                    one_pass += track.frames_tracked
            rates.append(n / (time.perf_counter() - t0))
        print(f"| {os.path.basename(os.path.normpath(folder))} | {n} | {rates[0]:.1f} | {rates[1]:.1f} | {rates[2]:.1f} | {on_crop[0]} / {on_crop[1]}, {one_pass} |")


if __name__ == "__main__":
    main()
