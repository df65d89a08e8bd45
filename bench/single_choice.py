"""How much of single mode's error is its choice and how much its evidence: per frame, the ADD of
every pose single mode considers (each candidate's PnP pose and its outline fit, kept or not)
against the pose it returns, and the AUC a perfect choice among them would reach.

    python bench/single_choice.py EPISODE [--model M] [--cache C] [--frames 0:200]

Ground truth is read only to score.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from _bench_common import cached_detections, episode_parser
from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error, auc_add
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, _frame_candidates, calibrate_from_detections, outline_pixel_scale, resolve_config
from ctrnetx.pipeline.outline import OutlineAligner, OutlineConfig, episode_frames, working_view
from ctrnetx.robot.spec import load_robot


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--frames", default=None, help="frame range A:B (default: all)")
    a = ap.parse_args()
    model = load_model(a.model)
    cfg = dataclasses.replace(resolve_config(CalibrationConfig(), model), mode="single")
    for path in a.dirs:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        if ep.distortion is not None and np.any(ep.distortion != 0):
            raise SystemExit(f"{path}: distorted images are not handled here")
        T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
        det, _ = cached_detections(model, a.model, ep, path, cfg, a.cache)
        cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
        q = torch.as_tensor(ep.joints, dtype=torch.float64)
        dream = robot.keypoints(q, "dream").numpy()
        kps = robot.keypoint_set(model.cfg.keypoint_set)
        kp3d = robot.keypoints(q, kps.name, shrink=1.0 if cfg.keypoint_shrink is None else float(cfg.keypoint_shrink)).numpy()  # as single mode's
        intr0 = ep.intrinsics
        cands = _frame_candidates(robot, kps, kp3d, det, cal.visibility.keypoint_ok, intr0.K, None, intr0.width, intr0.height,
                                  cal.summary["reprojection_threshold_px"], cfg, [None] * len(ep))
        view_px = det.view_diagonal(intr0.width, intr0.height, cfg.confidence_threshold)
        ocfg = OutlineConfig(ignore_tool=cfg.outline_ignore_tool, rerender_px=cfg.outline_rerender_px, pixel_scale=outline_pixel_scale(view_px, intr0.width, intr0.height))
        intr, ocfg = working_view(intr0, ocfg)
        if intr is not intr0:
            raise SystemExit(f"{path}: images larger than the outline's working view are not handled here")
        aligner = OutlineAligner(robot, dataclasses.replace(ocfg, frame_min_edge_gain=-1.0))  # every fit returned, kept or not
        idx = range(*map(int, a.frames.split(":"))) if a.frames else range(len(ep))
        returned, best, by_kind = [], [], {}
        try:
            for i in idx:
                returned.append(add_error(cal.T_frames[i], T_ref, dream[i]) if cal.T_frames[i] is not None else np.inf)
                image = episode_frames(ep, [i], None)[0]
                options = {}
                for label, T0, used in cands[i]:
                    T, _ = aligner.align_frame(T0, ep.joints[i], image, intr, kp3d[i][used], det.uv[i][used])
                    options[f"{label}, PnP"] = add_error(T0, T_ref, dream[i])
                    options[f"{label}, outline fit"] = add_error(T, T_ref, dream[i])
                best.append(min(options.values(), default=np.inf))
                for k, v in options.items():
                    by_kind.setdefault(k, []).append(v)
        finally:
            aligner.close()
        n = len(returned)
        print(f"{path}: {n} frames")
        print(f"  single mode's poses: AUC {100 * auc_add(returned):.1f}, median ADD {1000 * np.median(returned):.1f} mm")
        print(f"  the best of its candidates per frame: AUC {100 * auc_add(best):.1f}, median ADD {1000 * np.median(best):.1f} mm")
        for k, v in by_kind.items():
            v = v + [np.inf] * (n - len(v))  # frames without that candidate count as failures
            print(f"  always '{k}': AUC {100 * auc_add(v):.1f}, median ADD {1000 * np.median(v):.1f} mm ({len(by_kind[k])} frames have it)")


if __name__ == "__main__":
    main()
