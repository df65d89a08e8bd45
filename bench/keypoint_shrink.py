"""Measure where a detector places surface keypoints: batch ADD on tuning episodes when the 3D
keypoints are moved towards their link's mesh centroid by a factor `shrink` (1 = on the mesh),
and the factor with the lowest median ADD. `--write` stores it beside the model
(`MODEL.geometry.json`), where `ctrnetx calibrate` reads it (`CalibrationConfig.keypoint_shrink`).
The best factor is used only when it differs from 1 by more than its spread over the episodes
(1.48 MAD of each episode's best); otherwise 1 (no correction) is written. The factor is about the
keypoints, so the poses here are the keypoint estimates (no outline alignment).

    python bench/keypoint_shrink.py DIR [DIR ...] [--model MODEL] [--cache CACHE] [--write]

DIR holds synthetic episodes with ground truth that are kept apart from the benchmark sets, e.g.
`ctrnetx synth tune_ep --regime episode --num 8 --frames 40 --seed 6001` and the same with
`--seed 6002 --settings bench/domains/shifted.yaml`.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, episode_name  # noqa: E402

from ctrnetx.data.episode import load_episode, robot_ref_of  # noqa: E402
from ctrnetx.data.io import write_json  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error  # noqa: E402
from ctrnetx.models.store import detector_geometry_path, load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections  # noqa: E402
from ctrnetx.data.episode import find_episodes  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402

GRID = tuple(round(x, 2) for x in np.arange(0.0, 1.001, 0.1))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--model", default=None)
    ap.add_argument("--cache", default=None)
    ap.add_argument("--write", action="store_true", help="store the best factor beside the model")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    table = []
    print("episode | " + " | ".join(f"{s:.1f}" for s in GRID) + "   (batch mean ADD mm per shrink factor)")
    for path in paths:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
        det, _ = cached_detections(model, args.model, ep, path, CalibrationConfig(), args.cache)
        dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
        row = []
        for s in GRID:
            cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, CalibrationConfig(bootstrap=0, keypoint_shrink=s, outline=False))
            row.append(float(np.mean([add_error(cal.T_cam_base, T_true, p) for p in dream])))
        table.append(row)
        print(f"{episode_name(path)} | " + " | ".join(f"{1000 * a:.1f}" for a in row))
    a = np.array(table)
    finite = np.where(np.isfinite(a), a, 10.0)  # a failed episode counts as 10 m
    med = np.median(finite, 0)
    print("median | " + " | ".join(f"{1000 * m:.1f}" for m in med))
    print("mean   | " + " | ".join(f"{1000 * m:.1f}" for m in finite.mean(0)))
    best = GRID[int(np.argmin(med))]
    per_episode = np.array(GRID)[np.argmin(finite, 1)]
    spread = float(1.4826 * np.median(np.abs(per_episode - np.median(per_episode))))
    print(f"best keypoint_shrink {best} (median ADD {1000 * med.min():.1f} mm; 1.0 gives {1000 * med[-1]:.1f} mm) on {len(paths)} episodes")
    print(f"best factor per episode: {' '.join(f'{x:.1f}' for x in per_episode)}; spread (1.48 MAD) {spread:.2f} = keypoint_shrink_std")
    # the factor is a constant fitted to our generator: use it only when it differs from 1 (no
    # correction, keypoints on the mesh) by more than its spread over the tuning episodes
    chosen = best if abs(best - 1.0) > spread else 1.0
    print(f"chosen keypoint_shrink {chosen}" + ("" if chosen == best else f" (the best, {best}, is within its spread {spread:.2f} of 1)"))
    if args.write:
        out = detector_geometry_path(args.model)
        write_json(out, {
            "keypoint_shrink": chosen,
            "best_on_tuning_episodes": best,
            "keypoint_shrink_std": round(spread, 3),
            "measured_on": [episode_name(p) for p in paths],
            "median_add_m": {f"{s:.1f}": float(m) for s, m in zip(GRID, med)},
            "command": "python bench/keypoint_shrink.py " + " ".join(os.path.basename(os.path.normpath(d)) for d in args.dirs) + " --write",
        })
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
