"""How much of the detector's error on an episode comes from the scene around the robot: the 2D
error of one network pass (confidence >= 0.3, against the reference projections) on the frames as
they are, and with everything outside the robot's silhouette at the reference pose (dilated by
3 px) replaced by grey, by grey outside the silhouette and the tool zone, or by the frame itself
blurred (sigma 8 px).

    python bench/background_swap.py EPISODE [--model M] [--every 3]

The silhouette comes from the reference pose, so the swapped frames hand the network the robot's
outline: read the result as an upper bound on what a detector that ignores the scene could
gain, not as a detector. Ground truth is read only to build the swaps and to score.
"""

from __future__ import annotations

import copy

import cv2
import numpy as np
import torch

from _bench_common import detection_errors, episode_parser
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.data.io import read_image
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import Detections, detect
from ctrnetx.pipeline.overlay import render_robot_mask
from ctrnetx.render.silhouette import tool_zone
from ctrnetx.render.synthetic import SyntheticRenderer
from ctrnetx.robot.spec import load_robot

GREY = 128
TOOL_RADIUS_M = 0.12


def _detect_all(model, images: list[np.ndarray], batch: int = 8) -> Detections:
    with torch.no_grad():
        parts = [detect(model, images[i : i + batch]) for i in range(0, len(images), batch)]
    return Detections(*[np.concatenate([getattr(p, k) for p in parts]) for k in ("uv", "confidence", "part_prob", "mask_prob")])


def swaps(images: list[np.ndarray], silhouettes: np.ndarray, zones: np.ndarray) -> dict[str, list[np.ndarray]]:
    """The variants of `images` (each `(H, W, 3)` uint8) given the reference `silhouettes` and
    tool `zones` (`(T, H, W)` bool)."""
    kernel = np.ones((7, 7), np.uint8)
    robot = [cv2.dilate(s.astype(np.uint8), kernel) > 0 for s in silhouettes]
    return {
        "as recorded": images,
        "robot on grey": [np.where(r[..., None], im, GREY).astype(np.uint8) for im, r in zip(images, robot)],
        "robot and tool zone on grey": [np.where((r | z)[..., None], im, GREY).astype(np.uint8) for im, r, z in zip(images, robot, zones)],
        "robot on the frame blurred": [np.where(r[..., None], im, cv2.GaussianBlur(im, (0, 0), 8)).astype(np.uint8) for im, r in zip(images, robot)],
    }


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--every", type=int, default=3, help="use every n-th frame")
    a = ap.parse_args()
    model = load_model(a.model).eval()
    for path in [p for d in a.dirs for p in find_episodes(d)]:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
        kps = robot.keypoint_set(model.cfg.keypoint_set)
        intr = ep.intrinsics
        idx = list(range(0, len(ep), a.every))
        renderer = SyntheticRenderer(robot, robot.urdf.source_path)
        try:
            silhouettes = np.stack([render_robot_mask(renderer, robot, ep.joints[i], intr, T_ref) for i in idx])
        finally:
            renderer.close()
        q = torch.as_tensor(ep.joints[idx], dtype=torch.float64)
        zones = tool_zone(robot, q, torch.as_tensor(T_ref), torch.as_tensor(intr.K), intr.height, intr.width, TOOL_RADIUS_M).numpy()
        sub = copy.copy(ep)
        sub.joints = ep.joints[idx]
        print(f"{path}: {len(idx)} frames; one pass, confident detections (>= 0.3) against the reference projections")
        print("| frames | detections | median px | p90 px | " + " | ".join(dict.fromkeys(kps.parts)) + " |")
        print("|---|---|---|---|" + "---|" * len(dict.fromkeys(kps.parts)))
        for name, images in swaps([read_image(ep.image_path(i)) for i in idx], silhouettes, zones).items():
            e = detection_errors(robot, kps, sub, _detect_all(model, images), T_ref, 0.3)
            parts = " | ".join(f"{v['median_px']:.1f}" for v in e["parts"].values())
            print(f"| {name} | {e['count']} | {e['median_px']:.1f} | {e['p90_px']:.1f} | {parts} |")


if __name__ == "__main__":
    main()
