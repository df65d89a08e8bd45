"""Render-and-compare refinement (`ctrnetx calibrate --refine`) against plain batch PnP on the
same episodes: ADD per episode before and after, soft IoU with the predicted masks, seconds.

    python bench/refine.py EPISODES [--model MODEL] [--max-episodes 8] [--ignore-tool] [--iterations N] [--frames N] [--keypoint-weight W]

EPISODES is a folder of episodes with `ground_truth.json` (e.g. `ctrnetx synth DIR --regime
episode`). Ground truth is read only for the printed ADD.
"""

import argparse
import os

import numpy as np
import torch

from ctrnetx.data.episode import load_episode
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, run_detection, used_keypoints
from ctrnetx.data.episode import find_episodes
from ctrnetx.pipeline.refine import RefineConfig, refine_pose
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings, arm_links
from ctrnetx.robot.spec import load_robot


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("episodes")
    ap.add_argument("--model", default=None)
    ap.add_argument("--max-episodes", type=int, default=8)
    ap.add_argument("--ignore-tool", action="store_true", help="leave the tool out of the silhouette")
    ap.add_argument("--iterations", type=int, default=RefineConfig.iterations)
    ap.add_argument("--frames", type=int, default=RefineConfig.frames)
    ap.add_argument("--keypoint-weight", type=float, default=RefineConfig.keypoint_weight)
    ap.add_argument("--coarse-iterations", type=int, default=RefineConfig.coarse_iterations, help="steps at half the mask resolution first")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    robot = load_robot(model.cfg.robot)
    rcfg = RefineConfig(ignore_tool=args.ignore_tool, iterations=args.iterations, frames=args.frames, keypoint_weight=args.keypoint_weight, coarse_iterations=args.coarse_iterations)
    meshes = RobotMeshes(robot, SilhouetteSettings(), links=arm_links(robot) if rcfg.ignore_tool else None)
    cfg = CalibrationConfig()
    rows = []
    print(f"{'episode':>14} {'PnP ADD mm':>11} {'refined mm':>11} {'soft IoU':>15} {'seconds':>8}")
    for path in find_episodes(args.episodes)[: args.max_episodes]:
        ep = load_episode(path, robot.joint_names)
        T_true = np.array(load_ground_truth(path)["T_cam_base"])
        det = run_detection(model, ep, cfg, progress=False)
        cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
        if cal.T_cam_base is None:
            print(f"{os.path.basename(path):>14} no PnP estimate")
            continue
        T, rec = refine_pose(robot, cal.T_cam_base, ep.joints, det.mask_prob, ep.intrinsics, rcfg, meshes, used_keypoints(cal, robot, model.cfg.keypoint_set, ep.joints, det))
        before = episode_errors(cal.T_cam_base, T_true, robot, ep.joints)["add_m"] * 1000
        after = episode_errors(T, T_true, robot, ep.joints)["add_m"] * 1000
        rows.append((before, after, rec.get("seconds", 0.0)))
        iou = f"{rec.get('soft_iou_before', float('nan')):.3f} -> {rec.get('soft_iou_after', float('nan')):.3f}"
        print(f"{os.path.basename(path):>14} {before:>11.1f} {after:>11.1f} {iou:>15} {rec.get('seconds', 0.0):>8.1f}", flush=True)
    if rows:
        b, a, s = (np.array(c) for c in zip(*rows))
        print(f"{'mean':>14} {b.mean():>11.1f} {a.mean():>11.1f} {'':>15} {s.mean():>8.1f}")
        print(f"{'median':>14} {np.median(b):>11.1f} {np.median(a):>11.1f}")
        print(f"refinement lowered ADD on {(a < b).sum()} of {len(rows)} episodes")


if __name__ == "__main__":
    main()
