"""Make a far-camera copy of an episode: every image shrunk by --scale into the middle of a grey
frame of the original size, the intrinsics changed to match, so the robot is smaller in the
image while the pose, joints and ground truth stay. For checking small-robot detection on real
footage (`CalibrationConfig.detect_zoom_below`). With --canvas C the frame is C times the
original size instead, so that the robot is small in the image at the original's resolution (a
far camera with a high-resolution sensor: `--scale 1 --canvas 3`). `--scale S --canvas S` with S > 1
enlarges every image (bicubic) instead: the same view at a higher resolution, for checking that
pixel settings carry over to larger images. With --canvas below --scale the enlarged image is cut
to the frame around its centre: a camera with a narrower view from the same place, so that more of
the robot is cut off by the frame (`--scale 1.5 --canvas 1`: the middle two thirds of each image at
the original resolution; every pixel then holds 1/1.5 of the original detail).

    python bench/shrink_episode.py EP OUT [--scale 0.5] [--canvas 1] [--seed 0]

The frame is grey (114) with pixel noise of 4 grey levels; the shrunk image keeps its own
content. Pixel centres at integers: u' = s (u + 0.5) - 0.5 + offset, so fx, fy scale by s and
cx' = s (cx + 0.5) - 0.5 + ox (cy likewise). Distortion coefficients, if any, are kept as they are
(they act on normalised coordinates, which the shrink leaves unchanged).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

import cv2
import numpy as np

from ctrnetx.data.io import read_image, write_image

EPISODE_FILES = ("joints.csv", "robot.json", "ground_truth.json", "dataset_extrinsics.json")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("episode")
    ap.add_argument("out")
    ap.add_argument("--scale", type=float, default=0.5)
    ap.add_argument("--canvas", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if not 0.05 <= args.scale <= 8.0:
        sys.exit("error: --scale must lie in [0.05, 8]")
    if not 1.0 <= args.canvas <= 8.0:
        sys.exit("error: --canvas must lie in [1, 8]")
    if os.path.exists(args.out):
        sys.exit(f"error: {args.out} exists; remove it or choose another folder")
    with open(os.path.join(args.episode, "camera.json")) as f:
        cam = json.load(f)
    W0, H0 = int(cam["width"]), int(cam["height"])
    W, H = round(W0 * args.canvas), round(H0 * args.canvas)
    w, h = max(1, round(W0 * args.scale)), max(1, round(H0 * args.scale))
    ox, oy = (W - w) // 2, (H - h) // 2  # negative: the scaled image is cut to the frame
    sx, sy = w / W0, h / H0
    K = np.asarray(cam["K"], dtype=np.float64)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5 + ox
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5 + oy
    os.makedirs(os.path.join(args.out, "images"))
    for name in EPISODE_FILES:
        if os.path.exists(os.path.join(args.episode, name)):
            shutil.copy(os.path.join(args.episode, name), args.out)
    with open(os.path.join(args.out, "camera.json"), "w") as f:
        json.dump({**cam, "K": K.tolist(), "width": W, "height": H}, f, indent=1)
    rng = np.random.default_rng(args.seed)
    names = sorted(os.listdir(os.path.join(args.episode, "images")))
    for name in names:
        image = read_image(os.path.join(args.episode, "images", name))
        frame = np.clip(114 + rng.normal(0, 4, (H, W, 3)), 0, 255).astype(np.uint8)
        scaled = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if args.scale <= 1 else cv2.INTER_CUBIC)
        fx0, fy0, sx0, sy0 = max(ox, 0), max(oy, 0), max(-ox, 0), max(-oy, 0)
        cw, ch = min(w - sx0, W - fx0), min(h - sy0, H - fy0)
        frame[fy0 : fy0 + ch, fx0 : fx0 + cw] = scaled[sy0 : sy0 + ch, sx0 : sx0 + cw]
        write_image(os.path.join(args.out, "images", name), frame)
    print(f"{len(names)} images resized to {w}x{h} {'inside' if w <= W and h <= H else 'cut to'} {W}x{H} -> {args.out}")


if __name__ == "__main__":
    main()
