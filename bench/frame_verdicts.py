"""How well single mode's per-frame cues tell the failed frames from the others, and what a
choice of the `frame_doubtful_*` thresholds flags (re-run it when the model changes: the
confidence cue is the model's own).

    python bench/frame_verdicts.py DIR [DIR ...] [--model MODEL] [--cache CACHE] [--far-mm 100]

DIR holds episodes with `ground_truth.json` (as for `bench/real.py`). Every frame with a pose is
calibrated in single mode with the default settings; its cues are those of its verdict: the mean
confidence of the keypoints its pose rests on, the share of its rendered outline on image edges,
the distance from the other frames' poses (`consensus_m`) and the number of keypoints used. Printed: per cue, the ROC AUC of separating the frames more
than `--far-mm` (ADD) off from the others (1 = perfect, 0.5 = chance) and the cue's median in
both groups; then, for a grid of the two thresholds, the share of frames flagged, of the far
frames flagged and of the others flagged, and the median ADD of the flagged and the unflagged
frames. Ground truth is read only to score.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_common import cached_detections  # noqa: E402

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def frame_cues(path: str, model, model_path: str | None, cfg: CalibrationConfig, cache: str | None) -> list[dict]:
    """One record per frame with a pose: ADD (m) and the cues of its verdict."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    det, _ = cached_detections(model, model_path, ep, path, cfg, cache)
    cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
    dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
    rows = []
    for i, (T, v) in enumerate(zip(cal.T_frames, cal.frame_verdicts)):
        if T is not None:
            rows.append({"add_m": add_error(T, T_true, dream[i]), "confidence": np.nan if v["confidence"] is None else v["confidence"], "edge_share": v.get("edge_share", np.nan), "keypoints": int(cal.used[i].sum()),
                         "consensus_m": v.get("consensus_m", np.nan)})
    return rows


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Probability that a positive scores above a negative (ties count half)."""
    p, n = score[positive], score[~positive]
    if not len(p) or not len(n):
        return float("nan")
    return float((p[:, None] > n[None]).mean() + 0.5 * (p[:, None] == n[None]).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--model", default=None, help="model file (default: the shipped model)")
    ap.add_argument("--cache", default=None, help="folder for cached detections (shared with bench/real.py)")
    ap.add_argument("--far-mm", type=float, default=100.0, help="a frame further off than this (ADD) counts as failed")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    cfg = resolve_config(CalibrationConfig(mode="single", bootstrap=0), model)
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    rows = [r for p in paths for r in frame_cues(p, model, args.model, cfg, args.cache)]
    add = np.array([r["add_m"] for r in rows]) * 1000
    far = add > args.far_mm
    print(f"{len(paths)} episodes, {len(rows)} frames with a pose, {int(far.sum())} more than {args.far_mm:g} mm off\n")
    print("| cue | ROC AUC (higher = good frames) | median, frames within | median, frames beyond |")
    print("|---|---|---|---|")
    for key in ("confidence", "edge_share", "keypoints", "consensus_m"):
        v = np.array([r[key] for r in rows], dtype=float)
        score = -v if key == "consensus_m" else v  # far from the other frames' poses = bad
        print(f"| {key} | {roc_auc(score, ~far):.3f} | {np.nanmedian(v[~far]):.3f} | {np.nanmedian(v[far]) if far.any() else float('nan'):.3f} |")
    conf = np.array([r["confidence"] for r in rows])
    edge = np.nan_to_num(np.array([r["edge_share"] for r in rows]), nan=1.0)
    cons = np.nan_to_num(np.array([r["consensus_m"] for r in rows], dtype=float), nan=0.0)
    med = lambda m: f"{np.median(add[m]):.0f}" if m.any() else "-"  # noqa: E731
    share = lambda a, b: f"{100 * a[b].mean():.0f}%" if b.any() else "-"  # noqa: E731
    print(f"\nthresholds (default: confidence {cfg.frame_doubtful_confidence:g}, edge share {cfg.frame_doubtful_edge_share:g}):")
    print("| confidence below | edge share below | flagged | far frames flagged | others flagged | median ADD mm flagged / unflagged |")
    print("|---|---|---|---|---|---|")
    for c in (0.2, 0.25, 0.3, 0.35):
        for e in (0.5, 0.6, 0.7, 0.8):
            flag = (conf < c) | np.isnan(conf) | (edge < e)  # NaN: the pose rests on no keypoints, always doubtful
            print(f"| {c:g} | {e:g} | {100 * flag.mean():.0f}% | {share(flag, far)} | {share(flag, ~far)} | {med(flag)} / {med(~flag)} |")
    print(f"\nwith the consensus cue (default {1000 * cfg.frame_doubtful_consensus_m:g} mm), alone and beside the default confidence and edge-share thresholds:")
    print("| consensus above mm | cues | flagged | far frames flagged | others flagged | median ADD mm flagged / unflagged |")
    print("|---|---|---|---|---|---|")
    others = (conf < cfg.frame_doubtful_confidence) | np.isnan(conf) | (edge < cfg.frame_doubtful_edge_share)
    for m in (20, 30, 50, 80, 100, 150):
        for name, flag in (("consensus alone", cons > m / 1000), ("all three", (cons > m / 1000) | others)):
            print(f"| {m:g} | {name} | {100 * flag.mean():.0f}% | {share(flag, far)} | {share(flag, ~far)} | {med(flag)} / {med(~flag)} |")


if __name__ == "__main__":
    main()
