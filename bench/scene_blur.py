"""Write a copy of an episode in which everything outside the robot's silhouette at a given pose
(dilated by `--dilate` px) is the frame blurred (sigma `--sigma` px), to measure with
`bench/real.py` what a second detection pass on such frames would give.

    python bench/scene_blur.py EPISODE OUT --pose reference|CALIBRATION.json [--dilate 12] [--sigma 8]
    python bench/real.py OUT --cache C

`--pose reference` uses ground_truth.json (an upper bound: it hands the network the true
outline); a calibration.json from `ctrnetx calibrate` uses that estimate: its `T_cam_base` for
every frame (batch mode), or each frame's own pose where single mode gave one (frames without a
pose stay as recorded). The copy keeps the episode's joints, camera and ground truth. The
pipeline then also aligns its outline on the blurred frames, whose sharp edge follows the
silhouette the blur was cut along: read its batch pose with that in mind.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil

import cv2
import numpy as np

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.data.io import read_image
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.pipeline.overlay import render_robot_mask
from ctrnetx.render.synthetic import SyntheticRenderer
from ctrnetx.robot.spec import load_robot


def frame_poses(episode_dir: str, pose: str, n: int) -> list[np.ndarray | None]:
    """One `(4, 4)` pose (or None) per frame from `pose` (see the module docstring)."""
    if pose == "reference":
        return [np.asarray(load_ground_truth(episode_dir)["T_cam_base"], float)] * n
    with open(pose) as f:
        cal = json.load(f)
    frames = cal.get("frames")
    if cal.get("mode") == "single" and frames:
        out: list[np.ndarray | None] = [None] * n
        for i, fr in enumerate(frames[:n]):
            if fr.get("T_cam_base") is not None:
                out[i] = np.asarray(fr["T_cam_base"], float)
        return out
    return [np.asarray(cal["T_cam_base"], float)] * n


def blur_outside(image: np.ndarray, robot_mask: np.ndarray, dilate_px: int, sigma_px: float) -> np.ndarray:
    """`image (H, W, 3)` uint8 with the pixels farther than `dilate_px` from `robot_mask (H, W)`
    replaced by the image blurred with a Gaussian of `sigma_px`."""
    k = 2 * dilate_px + 1
    keep = cv2.dilate(robot_mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
    return np.where(keep[..., None], image, cv2.GaussianBlur(image, (0, 0), sigma_px)).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("episode")
    ap.add_argument("out")
    ap.add_argument("--pose", required=True)
    ap.add_argument("--dilate", type=int, default=12)
    ap.add_argument("--sigma", type=float, default=8.0)
    a = ap.parse_args()
    robot = load_robot(robot_ref_of(a.episode))
    ep = load_episode(a.episode, robot.joint_names)
    poses = frame_poses(a.episode, a.pose, len(ep))
    shutil.copytree(a.episode, a.out, dirs_exist_ok=True)
    renderer = SyntheticRenderer(robot, robot.urdf.source_path)
    changed = 0
    try:
        for i in range(len(ep)):
            if poses[i] is None:
                continue
            mask = render_robot_mask(renderer, robot, ep.joints[i], ep.intrinsics, poses[i])
            img = blur_outside(read_image(ep.image_path(i)), mask, a.dilate, a.sigma)
            dst = os.path.join(a.out, os.path.relpath(ep.image_path(i), a.episode))
            cv2.imwrite(dst, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            changed += 1
    finally:
        renderer.close()
    print(f"{a.out}: {changed} of {len(ep)} frames blurred outside the robot (dilated {a.dilate} px)")


if __name__ == "__main__":
    main()
