"""Can an episode correct its own detector bias? Each 3D keypoint (a point in its link's frame) is
moved so that, under the episode's own batch pose, it explains the episode's detections best; the
detections' 2D error against the reference projections and single-frame poses solved on their own
(`--no-track`) are compared with and without the moved keypoints.

    python bench/episode_keypoint_offsets.py EPISODE... [--model M] [--cache C] [--prior-m 0.05] [--no-single]

The move of keypoint k minimises, over the frames where its detection is confident,
soft-L1 (scale 3 px) of the reprojection error under the batch pose, plus a Gaussian prior of
`--prior-m` metres on the move (weighted as 3 px in every frame). No ground truth is used to fit
it; the reference pose only scores. Not part of the pipeline (docs/detector.md says why).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import numpy as np
import torch
from scipy.optimize import least_squares

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, episode_name, episode_parser, reference_projections  # noqa: E402

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error, summarize_add  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.overrides import apply_overrides  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402

SCALE_PX = 3.0
MIN_FRAMES = 10


def fit_offsets(robot, kps, joints: np.ndarray, K: np.ndarray, uv: np.ndarray, confidence: np.ndarray, T_cam_base: np.ndarray, min_confidence: float, prior_m: float) -> np.ndarray:
    """Moves `(K, 3)` m in each keypoint's link frame (zero where fewer than 10 frames are
    confident). `uv (T, K, 2)` px, `confidence (T, K)`, `joints (T, J)`, `K` 3x3."""
    T_base_link = robot.forward_kinematics(torch.as_tensor(joints, dtype=torch.float64)).numpy()  # (T, L, 4, 4)
    moves = np.zeros((len(kps), 3))
    for k in range(len(kps)):
        ok = confidence[:, k] >= min_confidence
        if ok.sum() < MIN_FRAMES:
            continue
        A = np.einsum("ij,tjk->tik", T_cam_base, T_base_link[ok, robot.link_index(kps.links[k])])  # camera <- link
        target = uv[ok, k]
        weight = np.sqrt(ok.sum()) * SCALE_PX / prior_m

        def residuals(d, A=A, target=target, p0=kps.offsets[k], weight=weight):
            pc = A[:, :3, :3] @ (p0 + d) + A[:, :3, 3]
            proj = (K[:2, :2] @ (pc[:, :2] / pc[:, 2:3]).T).T + K[:2, 2]
            r = (proj - target).ravel() / SCALE_PX
            robust = np.sign(r) * np.sqrt(2 * (np.sqrt(1 + r**2) - 1)) * SCALE_PX  # soft-L1 as a square
            return np.concatenate([robust, weight * d])

        moves[k] = least_squares(residuals, np.zeros(3)).x
    return moves


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--prior-m", type=float, default=0.05, help="prior on each keypoint's move (m)")
    ap.add_argument("--no-single", action="store_true", help="skip the single-frame poses (the slow part)")
    args = ap.parse_args()
    model = load_model(args.model)
    cfg = resolve_config(CalibrationConfig(), model)
    cfg_single = resolve_config(apply_overrides(CalibrationConfig(mode="single", bootstrap=0), {"outline_frame_track": False}), model)
    print("| episode | batch ADD mm | keypoint move median / max mm | 2D median px | 2D p90 px | under 3 px | single AUC | single median ADD mm |")
    print("|---|---|---|---|---|---|---|---|")
    for path in [p for d in args.dirs for p in find_episodes(d)]:
        t0 = time.perf_counter()
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
        det, _ = cached_detections(model, args.model, ep, path, cfg, args.cache)
        set_name = model.cfg.keypoint_set
        kps = robot.keypoint_set(set_name)
        parts = list(model.cfg.part_names)
        batch = calibrate_from_detections(ep, robot, set_name, parts, det, cfg)
        dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
        batch_mm = 1000 * float(np.mean([add_error(batch.T_cam_base, T_true, p) for p in dream]))
        moves = fit_offsets(robot, kps, ep.joints, ep.intrinsics.K, det.uv, det.confidence, batch.T_cam_base, cfg.confidence_threshold, args.prior_m)
        moved = dataclasses.replace(kps, name=set_name + "_moved", offsets=kps.offsets + moves)
        robot.keypoint_set_builders[moved.name] = lambda moved=moved: moved  # the robot is data: one more keypoint set
        cols = {}
        for label, ks in (("as defined", kps), ("moved", moved)):
            ref, inside = reference_projections(robot, ks, ep, T_true)
            ok = inside & (det.confidence >= cfg.confidence_threshold)
            err = np.linalg.norm(det.uv - ref, axis=-1)[ok]
            single = "-", "-"
            if not args.no_single:
                s = calibrate_from_detections(ep, robot, ks.name, parts, det, cfg_single)
                sm = summarize_add([add_error(T, T_true, p) for T, p in zip(s.T_frames, dream)])
                single = f"{100 * sm['auc_add']:.1f}", f"{1000 * sm['median_add_m']:.1f}"
            cols[label] = (f"{np.median(err):.2f}", f"{np.percentile(err, 90):.1f}", f"{np.mean(err < 3):.2f}", *single)
        size = np.linalg.norm(moves, axis=1) * 1000
        a, b = cols["as defined"], cols["moved"]
        print(f"| {episode_name(path)} | {batch_mm:.1f} | {np.median(size):.0f} / {size.max():.0f} | " + " | ".join(f"{x} -> {y}" for x, y in zip(a, b)) + " |", flush=True)
        print(f"  {episode_name(path)}: {time.perf_counter() - t0:.0f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
