"""The calibration defaults against their neighbours: batch AUC / median ADD on episodes with
ground truth for every pair of keypoint confidence threshold and RANSAC / re-selection radius.

    python bench/calibration_grid.py DIR [DIR ...] [--model MODEL] [--cache CACHE]

Use tuning episodes kept apart from the benchmark sets, e.g. `ctrnetx synth tune_ep --regime
episode --num 8 --frames 40 --seed 6001` and the same with `--seed 6002 --settings
bench/domains/shifted.yaml`. ADD on DREAM's 7 link origins, AUC over 0-100 mm; the row with the
defaults is marked.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, episode_parser  # noqa: E402

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.metrics import add_error, summarize_add  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402

CONFIDENCES = (0.05, 0.1, 0.2, 0.3, 0.5)
RADII = (0.02, 0.04, 0.06)  # fraction of the image diagonal


def main() -> None:
    args = episode_parser(__doc__).parse_args()
    episodes = [e for d in args.dirs for e in find_episodes(d)]
    model = load_model(args.model)
    base = resolve_config(CalibrationConfig(bootstrap=0), model)
    loaded = []
    for path in episodes:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        det, _ = cached_detections(model, args.model, ep, path, base, args.cache)
        with open(os.path.join(path, "ground_truth.json")) as f:
            T_true = np.asarray(json.load(f)["T_cam_base"])
        dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
        loaded.append((robot, ep, det, T_true, dream))
    print(f"{len(episodes)} episodes; batch mode; mean AUC over episodes / median of the episodes' mean ADD (mm)")
    print("| confidence | radius | AUC | median ADD mm | |")
    print("|---|---|---|---|---|")
    for conf in CONFIDENCES:
        for radius in RADII:
            cfg = dataclasses.replace(base, confidence_threshold=conf, reprojection_threshold=radius, reselect_min_confidence=conf)
            aucs, adds = [], []
            for robot, ep, det, T_true, dream in loaded:
                cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
                s = summarize_add([add_error(cal.T_cam_base, T_true, p) for p in dream])
                aucs.append(s["auc_add"])
                adds.append(s["mean_add_m"])
            mark = "default" if (conf, radius) == (base.confidence_threshold, base.reprojection_threshold) else ""
            print(f"| {conf:g} | {radius:g} | {100 * np.mean(aucs):.1f} | {1000 * np.median(adds):.1f} | {mark} |")


if __name__ == "__main__":
    main()
