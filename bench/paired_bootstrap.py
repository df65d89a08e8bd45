"""How often one keypoint model calibrates an episode better than another, when the episode's
distinct joint configurations are resampled: a paired bootstrap of the batch ADD, for episodes
(like panda_1) with few distinct configurations, where one number hides how much luck is in it.

    python bench/paired_bootstrap.py EP --model A.safetensors --model B.safetensors [--samples 60] [--cache CACHE]

`--model default` is the built-in model; the first model is the baseline. Frames whose joints
agree to 1e-3 rad form one configuration; each sample draws configurations with replacement and
calibrates every model on the same frames (batch mode, no uncertainty bootstrap). ADD: the mean
over the sample's frames on DREAM's 7 link origins.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections  # noqa: E402

from ctrnetx.data.episode import load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.metrics import add_error  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.pipeline.detect import Detections  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("episode")
    ap.add_argument("--model", action="append", required=True)
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--cache", default=None)
    args = ap.parse_args()
    torch.set_num_threads(2)
    robot = load_robot(robot_ref_of(args.episode))
    ep = load_episode(args.episode, robot.joint_names)
    with open(os.path.join(args.episode, "ground_truth.json")) as f:
        T_true = np.asarray(json.load(f)["T_cam_base"])
    _, group = np.unique(np.round(ep.joints, 3), axis=0, return_inverse=True)
    group = group.ravel()
    n_groups = int(group.max()) + 1
    dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
    runs = {}
    for name in args.model:
        path = None if name == "default" else name
        model = load_model(path, robot.name)
        cfg = resolve_config(CalibrationConfig(bootstrap=0), model)
        det, _ = cached_detections(model, path, ep, args.episode, cfg, args.cache)
        runs[name] = (model, cfg, det)
    rng = np.random.default_rng(0)
    add = {name: [] for name in runs}
    for _ in range(args.samples):
        idx = np.concatenate([np.nonzero(group == g)[0] for g in rng.integers(0, n_groups, n_groups)])
        sub = dataclasses.replace(ep, image_names=[ep.image_names[i] for i in idx], joints=ep.joints[idx])
        for name, (model, cfg, det) in runs.items():
            d = Detections(det.uv[idx], det.confidence[idx], det.part_prob[idx], det.mask_prob[idx])
            cal = calibrate_from_detections(sub, robot, model.cfg.keypoint_set, list(model.cfg.part_names), d, cfg)
            add[name].append(np.inf if cal.T_cam_base is None else 1000 * float(np.mean([add_error(cal.T_cam_base, T_true, p) for p in dream[idx]])))
    base = args.model[0]
    print(f"{args.episode}: {len(ep)} frames, {n_groups} distinct configurations, {args.samples} samples")
    print("| model | median batch ADD mm | 25-75 % | better than the first model |")
    print("|---|---|---|---|")
    for name, values in add.items():
        v = np.asarray(values)
        q1, q3 = np.percentile(v, [25, 75])
        share = "-" if name == base else f"{100 * np.mean(v < np.asarray(add[base])):.0f} % of samples"
        print(f"| {name} | {np.median(v):.1f} | {q1:.1f}-{q3:.1f} | {share} |")


if __name__ == "__main__":
    main()
