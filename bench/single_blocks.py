"""Single-frame accuracy of an episode by blocks of frames: the default single-mode calibration
(the same poses `bench/real.py` scores), its AUC of ADD and median ADD per frame range.

    python bench/single_blocks.py EPISODE [--model M] [--cache C] [--blocks 0:200 200:275] [--settings FILE.yaml] [--save ADDS.npy]

Useful where one part of an episode differs from the rest (panda_1's last 75 frames are
close-ups of the wrist). Ground truth is read only to score.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from _bench_common import cached_detections, episode_parser
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error, auc_add
from ctrnetx.models.store import load_model
from ctrnetx.overrides import apply_overrides, read_settings_file
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config
from ctrnetx.robot.spec import load_robot


def main() -> None:
    ap = episode_parser(__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", nargs="+", default=[], help="frame ranges A:B (default: the whole episode)")
    ap.add_argument("--settings", default=None, help="YAML of CalibrationConfig fields")
    ap.add_argument("--save", default=None, help="write the per-frame ADD (m, inf without a pose) of the last episode here (.npy)")
    a = ap.parse_args()
    model = load_model(a.model)
    cfg = resolve_config(apply_overrides(CalibrationConfig(), read_settings_file(a.settings) if a.settings else {}), model)
    for path in [p for d in a.dirs for p in find_episodes(d)]:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
        det, _ = cached_detections(model, a.model, ep, path, cfg, a.cache)
        cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, dataclasses.replace(cfg, mode="single"))
        dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
        adds = np.array([add_error(T, T_ref, dream[f]) for f, T in enumerate(cal.T_frames)])
        print(path)
        for lo, hi in [tuple(int(x) for x in b.split(":")) for b in a.blocks] + [(0, len(ep))]:
            block = adds[lo:hi]
            print(f"  frames {lo}-{hi - 1}: single AUC {100 * auc_add(block):5.1f}, median ADD {1000 * np.median(block):7.1f} mm, a pose for {int(np.isfinite(block).sum())} of {len(block)}")
        if a.save:
            np.save(a.save, adds)


if __name__ == "__main__":
    main()
