"""Photographs calibrated one at a time: every N-th frame of an episode with a reference pose,
cut out as a one-frame episode and calibrated in batch mode and in single mode.

    python bench/one_frame.py DIR [DIR ...] [--every 11] [--model MODEL] [--cache CACHE] [--settings FILE.yaml] [--json OUT.json]

DIR holds episodes with `ground_truth.json` (as for `bench/real.py`). A one-frame episode is what
a user with a single photograph (or a set of photographs, each with its own camera pose) has:
batch mode then aligns one configuration's outline from the keypoint estimate (with the several
starts of `outline.choose_start`), single mode fits the frame's pose to its outline and keypoints
together. Printed: per frame the ADD (mm) of both and the start batch mode chose; per episode and
mode the AUC (0-100 mm, frames without a pose count as failures), median and worst ADD.
Detections come from the whole episode's (cached) run; ground truth is read only to score.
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
from ctrnetx.eval.metrics import add_error, auc_add  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.overrides import apply_overrides, read_settings_file  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.pipeline.detect import Detections  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def one_frame_rows(path: str, model, model_path: str | None, overrides: dict, every: int, cache: str | None) -> list[dict]:
    """One record per sampled frame: its index, the ADD (m, None without a pose) of batch and
    single mode on that frame alone, and batch mode's chosen outline start."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    cfgs = {mode: resolve_config(apply_overrides(CalibrationConfig(mode=mode, bootstrap=0), overrides), model) for mode in ("batch", "single")}
    det, _ = cached_detections(model, model_path, ep, path, cfgs["batch"], cache)
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    rows = []
    for i in range(0, len(ep), every):
        one = dataclasses.replace(ep, image_names=[ep.image_names[i]], joints=ep.joints[i : i + 1])
        det1 = Detections(*(getattr(det, f)[i : i + 1] for f in ("uv", "confidence", "part_prob", "mask_prob")))
        dream = robot.keypoints(torch.as_tensor(one.joints, dtype=torch.float64), "dream").numpy()[0]
        row: dict = {"frame": i}
        for mode, cfg in cfgs.items():
            cal = calibrate_from_detections(one, robot, kps.name, list(model.cfg.part_names), det1, cfg)
            T = cal.T_cam_base if mode == "batch" else cal.T_frames[0]
            row[f"{mode}_add_m"] = None if T is None else float(add_error(T, T_true, dream))
            if mode == "batch":
                row["start"] = cal.summary.get("outline", {}).get("start", "-")
        rows.append(row)
    return rows


def _summary(rows: list[dict], mode: str) -> tuple[float, float, float]:
    """AUC (%), median and worst ADD (mm) of one mode over the rows (no pose: infinite)."""
    a = np.array([np.inf if r[f"{mode}_add_m"] is None else r[f"{mode}_add_m"] for r in rows])
    return 100 * auc_add(a), 1000 * float(np.median(a)), 1000 * float(a.max())


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--every", type=int, default=11, help="take every N-th frame")
    ap.add_argument("--settings", default=None, help="YAML of CalibrationConfig fields")
    ap.add_argument("--json", default=None, help="write the per-frame rows here")
    args = ap.parse_args()
    model = load_model(args.model).eval()
    overrides = read_settings_file(args.settings) if args.settings else {}
    overrides.pop("mode", None)
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    out = {}
    for path in paths:
        name = episode_name(path)
        rows = one_frame_rows(path, model, args.model, overrides, args.every, args.cache)
        out[name] = rows
        mm = lambda x: "-" if x is None else f"{1000 * x:.1f}"  # noqa: E731
        print(f"\n{name}: every {args.every}th frame alone\n| frame | batch ADD mm | batch start | single ADD mm |\n|---|---|---|---|")
        for r in rows:
            print(f"| {r['frame']} | {mm(r['batch_add_m'])} | {r['start']} | {mm(r['single_add_m'])} |")
        for mode in ("batch", "single"):
            auc, med, worst = _summary(rows, mode)
            print(f"{mode}: AUC {auc:.1f}, median ADD {med:.1f} mm, worst {worst:.1f} mm over {len(rows)} frames")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
