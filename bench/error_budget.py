"""Where the pose error comes from, on episodes with a reference pose (real or synthetic).

    python bench/error_budget.py DIR [DIR ...] [--model MODEL] [--cache CACHE]

Per episode it prints the batch pose error split along / across the viewing ray of the robot's
centre, the estimated over the true distance, the pose when the estimate is given only fine
detections (within 10 px of the reference projection: what removing gross detections is worth),
without the end-effector keypoints (the tool's neighbours), with the 3D keypoints on the mesh
(`keypoint_shrink=1`) instead of the model's factor, and the 2D error of the detections against the
robot's size in the image. Per part, the median bias of each keypoint (its median offset over the
episode) and the spread around it. Ground truth is used only to score and to pick the oracle sets.
"""

from __future__ import annotations

import os
import sys
from dataclasses import replace

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, detection_errors, episode_name, episode_parser, reference_projections  # noqa: E402

from ctrnetx.data.episode import load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error  # noqa: E402
from ctrnetx.geometry.pnp import solve_pnp  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.geometry.intrinsics import project_with_depth  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.data.episode import find_episodes  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def _add_mm(T, T_true, dream) -> float:
    return 1000 * float(np.mean([add_error(T, T_true, p) for p in dream]))


def budget(path: str, model, model_path, cfg: CalibrationConfig, cache) -> dict:
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    det, _ = cached_detections(model, model_path, ep, path, cfg, cache)
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    q = torch.as_tensor(ep.joints, dtype=torch.float64)
    dream = robot.keypoints(q, "dream").numpy()
    kp3d = robot.keypoints(q, kps.name, shrink=cfg.keypoint_shrink).numpy()
    parts = list(model.cfg.part_names)
    cal = calibrate_from_detections(ep, robot, kps.name, parts, det, cfg)
    row = {"episode": episode_name(path), "batch_mm": _add_mm(cal.T_cam_base, T_true, dream)}
    if cal.T_cam_base is None:
        return row
    T = cal.T_cam_base
    used = cal.used
    centre = kp3d[used].mean(0)
    c_true = T_true[:3, :3] @ centre + T_true[:3, 3]
    ray = c_true / np.linalg.norm(c_true)
    e = (T[:3, :3] @ centre + T[:3, 3]) - c_true
    row["along_ray_mm"] = 1000 * float(e @ ray)
    row["across_ray_mm"] = 1000 * float(np.linalg.norm(e - (e @ ray) * ray))
    row["distance_ratio"] = float(np.linalg.norm(c_true + e) / np.linalg.norm(c_true))
    ref, inside = reference_projections(robot, kps, ep, T_true)
    err = np.linalg.norm(det.uv - ref, axis=-1)
    confident = inside & (det.confidence >= cfg.confidence_threshold)
    row["gross_share"] = float((err[confident] > 20).mean()) if confident.any() else float("nan")
    fine = confident & (err < 10)
    r = solve_pnp(kp3d[fine], det.uv[fine], ep.intrinsics.K, det.confidence[fine], ep.distortion, ransac=False)
    row["fine_only_mm"] = _add_mm(r.T_cam_obj, T_true, dream)
    if "end_effector" in parts:  # its part head says "not visible" everywhere; no re-selection to bring them back
        pp = det.part_prob.copy()
        pp[:, parts.index("end_effector")] = 0.0
        det_no_ee = replace(det, part_prob=pp)
        c2 = calibrate_from_detections(ep, robot, kps.name, parts, det_no_ee, replace(cfg, reselect=False))
        row["no_end_effector_mm"] = _add_mm(c2.T_cam_base, T_true, dream)
    c3 = calibrate_from_detections(ep, robot, kps.name, parts, det, replace(cfg, keypoint_shrink=1.0))
    row["on_mesh_mm"] = _add_mm(c3.T_cam_base, T_true, dream)
    # robot size: span of the projected surface points (fraction of the larger image side)
    surf, z = project_with_depth(T_true, ep.intrinsics.K, robot.keypoints(q, "surface").numpy())
    span = np.array([max(np.ptp(s[:, 0]) / ep.intrinsics.width, np.ptp(s[:, 1]) / ep.intrinsics.height) for s in surf])
    row["size_bins"] = {}
    for lo, hi in ((0, 0.5), (0.5, 0.8), (0.8, 1.2), (1.2, 99)):
        m = confident & ((span >= lo) & (span < hi))[:, None]
        if m.any():
            row["size_bins"][f"{lo}-{hi}"] = (int(m.sum()), float(np.median(err[m])))
    d2 = detection_errors(robot, kps, ep, det, T_true, cfg.confidence_threshold)
    by_part = {}
    for name, v in d2["keypoints"].items():
        by_part.setdefault(kps.parts[kps.names.index(name)], []).append((v["bias_norm_px"], v["spread_px"]))
    row["bias_by_part"] = {p: (float(np.median([b for b, _ in v])), float(np.median([s for _, s in v]))) for p, v in by_part.items()}
    row["median_2d_px"] = d2["median_px"]
    return row


def main() -> None:
    args = episode_parser(__doc__).parse_args()
    model = load_model(args.model).eval()
    cfg = resolve_config(CalibrationConfig(bootstrap=0), model)
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    rows = [budget(p, model, args.model, cfg, args.cache) for p in paths]
    print(f"keypoint_shrink {cfg.keypoint_shrink}; ADD in mm on DREAM's 7 link origins, batch mode\n")
    print("| episode | batch ADD | along ray | across ray | est / true distance | gross (>20 px) share | fine detections only | without end effector | keypoints on the mesh | 2D median px |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    f = lambda r, k, fmt="{:.1f}": fmt.format(r[k]) if k in r else "-"  # noqa: E731
    for r in rows:
        print(f"| {r['episode']} | {f(r, 'batch_mm')} | {f(r, 'along_ray_mm', '{:+.1f}')} | {f(r, 'across_ray_mm')} | {f(r, 'distance_ratio', '{:.3f}')} | "
              f"{f(r, 'gross_share', '{:.0%}')} | {f(r, 'fine_only_mm')} | {f(r, 'no_end_effector_mm')} | {f(r, 'on_mesh_mm')} | {f(r, 'median_2d_px')} |")
    ok = [r for r in rows if "along_ray_mm" in r]
    if len(ok) > 1:
        med = lambda k: float(np.median([r[k] for r in ok if k in r]))  # noqa: E731
        print(f"| **median of {len(ok)}** | {med('batch_mm'):.1f} | {med('along_ray_mm'):+.1f} | {med('across_ray_mm'):.1f} | {med('distance_ratio'):.3f} | {med('gross_share'):.0%} | "
              f"{med('fine_only_mm'):.1f} | {med('no_end_effector_mm'):.1f} | {med('on_mesh_mm'):.1f} | {med('median_2d_px'):.1f} |")
        farther = sum(r["distance_ratio"] > 1 for r in ok)
        print(f"\nestimate farther than the truth in {farther} of {len(ok)} episodes")
    print("\nper part: median over its keypoints of |median offset| (bias) / spread around it, px")
    for r in ok:
        print(f"  {r['episode']}: " + ", ".join(f"{p} {b:.1f} / {s:.1f}" for p, (b, s) in r["bias_by_part"].items()))
    print("\n2D error (median px) by the robot's size in the image (span / image side): count, median")
    for r in ok:
        print(f"  {r['episode']}: " + ", ".join(f"{k}: {n}, {m:.1f}" for k, (n, m) in r["size_bins"].items()))


if __name__ == "__main__":
    main()
