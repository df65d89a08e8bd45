"""How well the outline's share of edges tells right starts from wrong ones: every start of the
batch outline alignment (`outline.start_poses`: the keypoint estimate, its depth-scaled and turned
copies) aligned briefly as `outline.choose_start` does, with its share of outline samples on edges
within the final search radius (3 px) and within the keep radius (1 px), its keypoint agreement
and its ADD to the reference pose.

    python bench/start_shares.py DIR [DIR ...] [--cache C] [--model M] [--threshold 0.95] [--json OUT.jsonl]

For every episode with `ground_truth.json` under DIR: one line per episode (the keypoint
estimate's ADD, the start that ends closest, the chosen one). Then over all starts: the highest
1 px share among starts that end more than 100 mm off, and how many of the starts that end within
20 mm reach `--threshold` (`OutlineConfig.trusted_edge_share`). ADD on DREAM's 7 link origins.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, episode_name, episode_parser  # noqa: E402

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, keypoint_agreement, outline_pixel_scale, resolve_config  # noqa: E402
from ctrnetx.pipeline.outline import OutlineAligner, OutlineConfig, episode_frames, representative_frames, robot_centre, start_poses, working_view  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def episode_starts(path: str, model, model_path: str | None, cache: str | None) -> dict | None:
    """The episode's starts, each briefly aligned: shares, agreement, ADD (mm); None without a keypoint estimate."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    cfg = resolve_config(CalibrationConfig(), model)
    det, _ = cached_detections(model, model_path, ep, path, cfg, cache)
    dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()

    def add_mm(T: np.ndarray) -> float:
        return 1000 * float(np.mean([add_error(T, T_true, p) for p in dream]))

    cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, dataclasses.replace(cfg, outline=False))
    if cal.T_cam_base is None:
        return None
    T0 = cal.T_cam_base
    w, h = ep.intrinsics.width, ep.intrinsics.height
    view_px = det.view_diagonal(w, h, cfg.confidence_threshold)
    kp3d = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), model.cfg.keypoint_set, shrink=cfg.keypoint_shrink).numpy()

    def agreement(T: np.ndarray) -> float:
        return keypoint_agreement(T, kp3d, det.uv, cal.visibility.keypoint_ok, ep.intrinsics.K, ep.distortion, cfg.reprojection_threshold * view_px)

    ocfg = OutlineConfig(pixel_scale=outline_pixel_scale(view_px, w, h))
    intr, ocfg = working_view(ep.intrinsics, ocfg)
    size = None if intr is ep.intrinsics else (intr.width, intr.height)
    few = representative_frames(ep.joints, ocfg.start_frames)
    images = episode_frames(ep, few, size)
    aligner = OutlineAligner(robot, ocfg)
    rows = []
    try:
        for desc, T in start_poses(T0, robot_centre(robot, ep.joints[few]), ocfg.start_depth_scales, ocfg.start_rotations_deg):
            Ta, rec = aligner.align(T, ep.joints[few], images, intr, rounds=ocfg.start_rounds, uncertainty=False, require_gain=False, fine=False, share_within_px=ocfg.keep_within_px)
            rows.append({"start": desc["start"], "share_3px": rec["edge_share_after"], "share_1px": rec["edge_share_within_px_after"], "agreement": round(agreement(Ta), 4), "add_mm": round(add_mm(Ta), 1)})
    finally:
        aligner.close()
    return {"episode": episode_name(path), "configurations": len(few), "keypoint_estimate_add_mm": round(add_mm(T0), 1), "starts": rows}


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--threshold", type=float, default=OutlineConfig().trusted_edge_share, help="1 px share to count (default: OutlineConfig.trusted_edge_share)")
    ap.add_argument("--json", default=None, help="append one JSON line per episode here")
    args = ap.parse_args()
    model = load_model(args.model).eval()
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    far, near = [], []
    for path in paths:
        r = episode_starts(path, model, args.model, args.cache)
        if r is None:
            print(f"{episode_name(path)}: no keypoint estimate")
            continue
        if args.json:
            with open(args.json, "a") as f:
                f.write(json.dumps(r) + "\n")
        best = min(r["starts"], key=lambda s: s["add_mm"])
        print(f"{r['episode']}: keypoint estimate {r['keypoint_estimate_add_mm']:.1f} mm; closest start '{best['start']}' {best['add_mm']:.1f} mm "
              f"(1 px share {best['share_1px']:.3f}, 3 px {best['share_3px']:.3f}, agreement {best['agreement']:.3f})", flush=True)
        for s in r["starts"]:
            if r["configurations"] < OutlineConfig().trusted_min_frames:
                continue  # too few configurations to trust an outline at any share
            if s["add_mm"] > 100:
                far.append((s["share_1px"], r["episode"], s["start"]))
            elif s["add_mm"] < 20:
                near.append(s["share_1px"])
    print(f"\nstarts (episodes with at least {OutlineConfig().trusted_min_frames} configurations): {len(far)} end more than 100 mm off, {len(near)} within 20 mm")
    if far:
        top = max(far)
        print(f"highest 1 px share of a start more than 100 mm off: {top[0]:.3f} ({top[1]}, {top[2]})")
    if near:
        print(f"starts within 20 mm with a 1 px share of at least {args.threshold:g}: {sum(v >= args.threshold for v in near)} of {len(near)}")


if __name__ == "__main__":
    main()
