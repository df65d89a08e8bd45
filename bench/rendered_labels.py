"""How good are self-training labels taken from the robot rendered at the episode pose? On an
episode with a reference pose: the pseudo-labels of one labelling round (`label_episode` with
`render_weight`), their distance from the reference projections against the detections' distance,
and whether the render at the episode pose shows the same keypoints as the render at the reference;
then the robot-mask targets: the teacher's mask and the robot's silhouette rendered at the episode
pose (`mask_target="rendered"`), each against the silhouette at the reference pose (IoU at the
mask resolution, thresholded at 0.5, median and p10 over the frames).

    python bench/rendered_labels.py EPISODE [--model M] [--cache C] [--blocks 0:200 200:275]

Ground truth is read only to score.
"""

from __future__ import annotations

import numpy as np
import torch

from _bench_common import cached_detections, episode_parser
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import mask_iou
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, resolve_config
from ctrnetx.robot.spec import load_robot
from ctrnetx.train.pseudo_labels import PseudoLabelConfig, label_episode, render_episode, rendered_silhouettes, rendered_visibility


def main() -> None:
    ap = episode_parser(__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", nargs="+", default=[], help="frame ranges A:B to report apart (default: the whole episode)")
    a = ap.parse_args()
    model = load_model(a.model)
    ks, parts = model.cfg.keypoint_set, list(model.cfg.part_names)
    for path in [p for d in a.dirs for p in find_episodes(d)]:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
        det, _ = cached_detections(model, a.model, ep, path, resolve_config(CalibrationConfig(), model), a.cache)
        lab, rec = label_episode(ep, robot, ks, parts, det, PseudoLabelConfig(episodes=[], out="unused", render_weight=1.0, mask_target="rendered"))
        if lab is None:
            print(f"{path}: no labels ({rec.get('skipped')})")
            continue
        kp3d = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), ks).numpy()
        ref, z = project_with_depth(T_ref, ep.intrinsics.K, kp3d, ep.distortion)
        views_ref = render_episode(robot, ep, T_ref)
        shown_ref = rendered_visibility(robot, ks, views_ref, ref, z, PseudoLabelConfig.render_depth_tolerance_m)
        sil_ref = rendered_silhouettes(views_ref, *det.mask_prob.shape[1:]) > 0.5
        iou_teacher = np.array([mask_iou(det.mask_prob[t] > 0.5, sil_ref[t]) for t in range(len(ep))])
        iou_rendered = np.array([mask_iou(lab.mask[t] > 0.5, sil_ref[t]) for t in range(len(ep))])
        labelled = (lab.weight > 0) & lab.in_frame  # both kinds, at the projection under the episode pose
        err_label = np.linalg.norm(lab.uv - ref, axis=-1)
        err_det = np.linalg.norm(det.uv - ref, axis=-1)
        print(f"{path}: pose from {rec['pose']}, labels: {rec['detected']} detected (the detection agrees with the pose), {rec['rendered']} rendered (the render shows a keypoint the detection missed)")
        blocks = [tuple(int(x) for x in b.split(":")) for b in a.blocks] or [(0, len(ep))]
        for lo, hi in blocks:
            sl = slice(lo, hi)
            m = labelled[sl]
            if not m.any():
                print(f"  frames {lo}-{hi - 1}: no labels")
                continue
            agree = float((lab.weight[sl][shown_ref[sl]] > 0).mean()) if shown_ref[sl].any() else float("nan")
            print(f"  frames {lo}-{hi - 1}: {m.sum(1).mean():.1f} labels per frame; label to reference projection median {np.median(err_label[sl][m]):.1f} px "
                  f"(p90 {np.percentile(err_label[sl][m], 90):.1f}), the detections of the same keypoints {np.median(err_det[sl][m]):.1f} px; "
                  f"keypoints the reference render shows that got a label: {100 * agree:.0f} %")
            print(f"  frames {lo}-{hi - 1}: mask targets against the reference silhouette, IoU median / p10: teacher {np.median(iou_teacher[sl]):.2f} / {np.percentile(iou_teacher[sl], 10):.2f}, "
                  f"rendered at the episode pose {np.median(iou_rendered[sl]):.2f} / {np.percentile(iou_rendered[sl], 10):.2f}")


if __name__ == "__main__":
    main()
