"""Score calibration on episodes with a reference pose (real footage such as `realdev/panda_1`, or
synthetic episodes): batch and single-frame AUC / mean / median ADD, rotation and translation
error, the 2D error of the detections against the reference projections (median, p90, per part),
and whether the reported 1-sigma translation covers the true error.

    python bench/real.py DIR [DIR ...] [--model MODEL] [--cache CACHE] [--settings FILE.yaml] [--json OUT.json]

DIR holds episode folders (or is one) with `ground_truth.json`, e.g. from
`ctrnetx convert realdev/panda_1 --format ctrnetx-panda --out EP`. ADD is on DREAM's 7 link
origins, AUC over 0-100 mm with failed frames counted (DREAM protocol). `--cache` keeps each
episode's detections (keyed by model file and episode) so that re-runs score calibration changes
in seconds. Ground truth is read only to score.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, detection_errors, episode_name, mask_agreement  # noqa: E402

from ctrnetx.data.episode import load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.eval.metrics import add_error, pose_errors, summarize_add  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.overrides import apply_overrides, read_settings_file  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, combine_poses, resolve_config  # noqa: E402
from ctrnetx.data.episode import find_episodes  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402

# CtRNet-X paper, Panda partial-view dataset (robot in view / in and out of view)
PAPER_ROWS = [
    ("paper CtRNet-X, in view", 70.8, 38.0, 60.3, 59.0),
    ("paper CtRNet-X, in and out", 79.7, 22.0, 59.8, 56.0),
]


def score_episode(path: str, model, model_path: str | None, cfg_batch: CalibrationConfig, cfg_single: CalibrationConfig, cache: str | None) -> dict:
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    t0 = time.perf_counter()
    det, det_seconds = cached_detections(model, model_path, ep, path, cfg_batch, cache)
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    dream = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dream").numpy()
    row: dict = {"episode": episode_name(path), "frames": len(ep), "detect_s": det_seconds}
    t1 = time.perf_counter()
    batch = calibrate_from_detections(ep, robot, kps.name, list(model.cfg.part_names), det, cfg_batch)
    row["batch_solve_s"] = time.perf_counter() - t1
    adds = [add_error(batch.T_cam_base, T_true, p) for p in dream]
    row["batch"] = {**summarize_add(adds), **pose_errors(batch.T_cam_base, T_true)}
    unc = batch.summary.get("uncertainty", {})
    sigma = unc.get("sigma_translation_m", float("nan"))
    boot = unc.get("std_translation_m", float("nan"))
    row["batch"]["reported_sigma_translation_m"] = sigma
    row["batch"]["bootstrap_sigma_translation_m"] = boot
    row["batch"]["sigma_covers_error"] = bool(np.isfinite(sigma) and row["batch"]["translation_m"] <= sigma)
    row["batch"]["verdict"] = batch.summary.get("verdict", {}).get("label", "-")
    row["batch"]["outline_start"] = batch.summary.get("outline", {}).get("start", "-")
    outline = batch.summary.get("outline")
    if outline is not None:
        # the outline against the keypoint estimate it started from: the keypoints each pose
        # explains, and each pose's ADD (the dropped fit's too)
        fitted = outline.get("T_cam_base_outline", batch.T_cam_base.tolist() if outline["kept"] else None)
        row["batch"]["outline_check"] = {
            "kept": bool(outline["kept"]), "contradicts_keypoints": bool(outline.get("contradicts_keypoints", False)),
            "agreement_before": outline["keypoint_agreement_before"], "agreement_after": outline["keypoint_agreement_after"],
            "keypoint_estimate_add_m": float(np.mean([add_error(np.array(outline["T_cam_base_keypoints"]), T_true, p) for p in dream])),
            "outline_add_m": float(np.mean([add_error(np.array(fitted), T_true, p) for p in dream])) if fitted is not None else float("nan"),
        }
    single = calibrate_from_detections(ep, robot, kps.name, list(model.cfg.part_names), det, cfg_single)
    s_adds = [add_error(T, T_true, p) for T, p in zip(single.T_frames, dream)]
    row["single"] = summarize_add(s_adds)
    row["single_verdicts"] = verdict_scores(np.asarray(s_adds), single.frame_verdicts)
    row["single_verdicts"]["combined_add_m"] = float(np.mean([add_error(single.T_cam_base, T_true, p) for p in dream]))
    posed = [T for T in single.T_frames if T is not None]
    T_all = combine_poses(posed) if posed else None
    row["single_verdicts"]["combined_all_add_m"] = float(np.mean([add_error(T_all, T_true, p) for p in dream]))
    row["detections_2d"] = detection_errors(robot, kps, ep, det, T_true, cfg_batch.confidence_threshold)
    row["mask"] = mask_agreement(robot, ep, det, T_true)
    row["seconds"] = time.perf_counter() - t0
    return row


def verdict_scores(adds: np.ndarray, verdicts: list[dict | None], far_m: float = 0.1) -> dict:
    """How the per-frame verdicts of single mode sort its frames: the share called doubtful, the
    median ADD (m) of the usable and the doubtful ones, and the share of the frames more than
    `far_m` off that are doubtful and of the others that are (frames without a pose left out)."""
    posed = np.array([v is not None for v in verdicts])
    doubt = np.array([v is not None and v["label"] == "doubtful" for v in verdicts])
    far = posed & (adds > far_m)
    near = posed & ~far
    med = lambda m: float(np.median(adds[m])) if m.any() else float("nan")  # noqa: E731
    share = lambda a, b: float(a[b].mean()) if b.any() else float("nan")  # noqa: E731
    return {"frames_with_pose": int(posed.sum()), "doubtful_share": share(doubt, posed), "median_add_usable_m": med(posed & ~doubt), "median_add_doubtful_m": med(doubt),
            "far_flagged": share(doubt, far), "near_flagged": share(doubt, near)}


def _mm(x: float) -> str:
    return f"{1000 * x:.1f}" if np.isfinite(x) else "inf"


def print_tables(rows: list[dict]) -> None:
    print("\n| episode | batch AUC | batch mean / median ADD mm | rot deg | trans mm | 1-sigma mm (reported / Jacobian) | covered | verdict | outline start | single AUC | single mean / median ADD mm | single success |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        b, s = r["batch"], r["single"]
        print(
            f"| {r['episode']} | {100 * b['auc_add']:.1f} | {_mm(b['mean_add_m'])} / {_mm(b['median_add_m'])} | {b['rotation_deg']:.2f} | {_mm(b['translation_m'])} | "
            f"{_mm(b['reported_sigma_translation_m'])} / {_mm(b['bootstrap_sigma_translation_m'])} | {'yes' if b['sigma_covers_error'] else 'no'} | {b['verdict']} | {b.get('outline_start', '-')} | "
            f"{100 * s['auc_add']:.1f} | {_mm(s['mean_add_m'])} / {_mm(s['median_add_m'])} | {100 * s['success_rate']:.0f}% |"
        )
    if len(rows) > 1:
        cov = np.mean([r["batch"]["sigma_covers_error"] for r in rows])
        med = lambda key, mode="batch": np.median([r[mode][key] for r in rows])  # noqa: E731
        print(f"| **all {len(rows)}: mean AUC, median over episodes** | {np.mean([100 * r['batch']['auc_add'] for r in rows]):.1f} | {_mm(med('mean_add_m'))} / {_mm(med('median_add_m'))} | "
              f"{med('rotation_deg'):.2f} | {_mm(med('translation_m'))} | - | {100 * cov:.0f}% | - | - | "
              f"{np.mean([100 * r['single']['auc_add'] for r in rows]):.1f} | {_mm(med('mean_add_m', 'single'))} / {_mm(med('median_add_m', 'single'))} | - |")
    for name, auc_b, add_b, auc_s, add_s in PAPER_ROWS:
        print(f"| {name} | {auc_b} | {add_b} / - | - | - | - | - | - | - | {auc_s} | {add_s} / - | - |")
    print("\n2D error of confident in-frame detections against the reference projections (px):")
    print("and the network's robot mask against the robot rendered at the reference pose (IoU over up to 40 frames; 'arm': pixels within 0.15 m of the flange left out):")
    print("| episode | keypoints | median | p90 | under 3 px | " + " | ".join(rows[0]["detections_2d"]["parts"]) + " | mask IoU median / p10 | arm mask IoU |")
    print("|---|---|---|---|---|" + "---|" * len(rows[0]["detections_2d"]["parts"]) + "---|---|")
    for r in rows:
        d, m = r["detections_2d"], r["mask"]
        print(f"| {r['episode']} | {d['count']} | {d['median_px']:.1f} | {d['p90_px']:.1f} | {100 * d['under_3px']:.0f}% | " + " | ".join(f"{v['median_px']:.1f}" for v in d["parts"].values())
              + f" | {m['median_iou']:.2f} / {m['p10_iou']:.2f} | {m['median_iou_without_tool_zone']:.2f} |")
    if len(rows) > 1:
        med = lambda key: float(np.median([r["mask"][key] for r in rows]))  # noqa: E731
        print(f"| **all {len(rows)}: median over episodes** | - | {np.median([r['detections_2d']['median_px'] for r in rows]):.1f} | - | - | " + " | ".join("-" for _ in rows[0]["detections_2d"]["parts"])
              + f" | {med('median_iou'):.2f} / {med('p10_iou'):.2f} | {med('median_iou_without_tool_zone'):.2f} |")
    print("\nsingle mode, per-frame verdicts (frames with a pose): share doubtful, median ADD of usable / doubtful frames, share of the frames > 100 mm off flagged and of the others, ADD of the episode pose pooled from the usable frames (from all frames with a pose):")
    print("| episode | frames with a pose | doubtful | median ADD usable / doubtful mm | > 100 mm off flagged | others flagged | pooled pose ADD mm (all frames) |")
    print("|---|---|---|---|---|---|---|")
    pct = lambda x: f"{100 * x:.0f}%" if np.isfinite(x) else "-"  # noqa: E731
    for r in rows:
        v = r["single_verdicts"]
        print(f"| {r['episode']} | {v['frames_with_pose']} | {pct(v['doubtful_share'])} | {_mm(v['median_add_usable_m'])} / {_mm(v['median_add_doubtful_m'])} | {pct(v['far_flagged'])} | {pct(v['near_flagged'])} | {_mm(v['combined_add_m'])} ({_mm(v['combined_all_add_m'])}) |")
    if len(rows) > 1:
        vs = [r["single_verdicts"] for r in rows]
        m = lambda k: float(np.nanmedian([v[k] for v in vs]))  # noqa: E731
        print(f"| **all {len(rows)}: median over episodes** | - | {pct(m('doubtful_share'))} | {_mm(m('median_add_usable_m'))} / {_mm(m('median_add_doubtful_m'))} | {pct(m('far_flagged'))} | {pct(m('near_flagged'))} | {_mm(m('combined_add_m'))} ({_mm(m('combined_all_add_m'))}) |")
    checked = [r for r in rows if "outline_check" in r["batch"]]
    if checked:
        print("\nbatch: the outline alignment against the keypoint estimate it started from (share of the keypoints that estimate rests on each pose explains; mean ADD of each pose, the outline's also where it was dropped):")
        print("| episode | agreement keypoint estimate / outline pose | loss | outline | ADD keypoint estimate / outline pose mm |")
        print("|---|---|---|---|---|")
        for r in checked:
            c = r["batch"]["outline_check"]
            state = "dropped: contradicts the keypoints" if c["contradicts_keypoints"] else ("kept" if c["kept"] else "not kept")
            print(f"| {r['episode']} | {100 * c['agreement_before']:.1f} / {100 * c['agreement_after']:.1f} % | {c['agreement_before'] - c['agreement_after']:.3f} | {state} | {_mm(c['keypoint_estimate_add_m'])} / {_mm(c['outline_add_m'])} |")
    t = [r["detect_s"] for r in rows if r["detect_s"] is not None]
    print(f"\nbatch solve {np.mean([r['batch_solve_s'] for r in rows]):.2f} s per episode" + (f"; detection {np.mean(t):.1f} s per episode (not cached)" if t else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--model", default=None, help="model file (default: the shipped model)")
    ap.add_argument("--cache", default=None, help="folder for cached detections")
    ap.add_argument("--settings", default=None, help="YAML of CalibrationConfig fields")
    ap.add_argument("--json", default=None, help="write the per-episode rows here")
    ap.add_argument("--max-episodes", type=int, default=0)
    ap.add_argument("--compare", default=None, help="a --json file of an earlier run: count the episodes whose batch ADD this run lowers")
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model).eval()
    overrides = read_settings_file(args.settings) if args.settings else {}
    cfg_batch = resolve_config(apply_overrides(CalibrationConfig(mode="batch"), overrides), model)
    cfg_single = resolve_config(apply_overrides(CalibrationConfig(mode="single", bootstrap=0), {k: v for k, v in overrides.items() if k != "mode"}), model)
    print(f"keypoint_shrink {cfg_batch.keypoint_shrink}")
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    if args.max_episodes:
        paths = paths[: args.max_episodes]
    rows = [score_episode(p, model, args.model, cfg_batch, cfg_single, args.cache) for p in paths]
    print_tables(rows)
    if args.compare:
        with open(args.compare) as f:
            before = {r["episode"]: r for r in json.load(f)}
        pairs = [(before[r["episode"]]["batch"]["mean_add_m"], r["batch"]["mean_add_m"]) for r in rows if r["episode"] in before]
        print(f"\nagainst {args.compare}: batch mean ADD lower on {sum(b < a for a, b in pairs)} of {len(pairs)} episodes, higher on {sum(b > a for a, b in pairs)}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
