"""`ctrnetx evaluate`: calibrate every episode with ground truth in a folder and report ADD / AUC,
rotation and translation errors, per frame and overall, with plots and a gallery."""

from __future__ import annotations

import os
import shutil
import sys

import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error, pose_errors, summarize_add
from ctrnetx.eval.report import plot_add_curves, write_per_frame_csv, write_report
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate
from ctrnetx.pipeline.overlay import write_overlays
from ctrnetx.robot.spec import load_robot


def gallery_picks(scored: list, count: int) -> list[tuple[str, object]]:
    """`(tag, item)` for a gallery from items sorted best first: up to `count` "best" from the
    better half and up to `count` "worst" from the rest, worst first; no item is in both."""
    k = min(count, (len(scored) + 1) // 2)
    return [("best", s) for s in scored[:k]] + [("worst", s) for s in scored[k:][::-1][:count]]


def evaluate(data: str, out: str, modes: list[str], model_path: str | None = None, keypoint_set: str = "dream", visibility: str = "builtin", gallery: int = 3, progress: bool = True) -> dict:
    episodes = find_episodes(data)
    os.makedirs(out, exist_ok=True)
    rows, per_mode_add, per_mode_rot, per_mode_trans, scored = [], {m: [] for m in modes}, {m: [] for m in modes}, {m: [] for m in modes}, []
    model = None
    for ep_dir in tqdm(episodes, desc="evaluate", unit="episode", disable=None if progress else True):
        robot = load_robot(robot_ref_of(ep_dir))
        ep = load_episode(ep_dir, robot.joint_names)
        gt = load_ground_truth(ep_dir)
        T_true = np.asarray(gt["T_cam_base"])
        if model is None:
            model = load_model(model_path, robot.name)
        pts = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), keypoint_set).numpy()
        name = os.path.relpath(ep_dir, data) if ep_dir != data else os.path.basename(ep_dir)
        for mode in modes:
            cal = calibrate(ep, robot, model, CalibrationConfig(mode=mode, visibility=visibility, bootstrap=0), progress=False)
            for i, image in enumerate(cal.image_names):
                T = cal.T_cam_base if mode == "batch" else cal.T_frames[i]
                add = add_error(T, T_true, pts[i])
                pe = pose_errors(T, T_true)
                rows.append({
                    "episode": name, "image": image, "mode": mode, "success": T is not None, "add_m": add,
                    "rotation_deg": pe["rotation_deg"], "translation_m": pe["translation_m"], "keypoints_used": int(cal.used[i].sum()),
                    "visible_parts": "+".join(p for p, d in gt["frames"][i]["parts"].items() if d["visible"]) if "frames" in gt else "",
                })
                per_mode_add[mode].append(add)
                per_mode_rot[mode].append(pe["rotation_deg"])
                per_mode_trans[mode].append(pe["translation_m"])
            if cal.T_cam_base is not None:
                scored.append((add_error(cal.T_cam_base, T_true, pts.mean(0)), mode, ep_dir, ep, robot, cal))
    metrics = {"data": data, "episodes": len(episodes), "keypoint_set": keypoint_set, "modes": {}}
    for mode in modes:
        s = summarize_add(per_mode_add[mode])
        rot = np.asarray(per_mode_rot[mode])
        tr = np.asarray(per_mode_trans[mode])
        s["median_rotation_deg"] = float(np.median(rot[np.isfinite(rot)])) if np.isfinite(rot).any() else float("inf")
        s["median_translation_m"] = float(np.median(tr[np.isfinite(tr)])) if np.isfinite(tr).any() else float("inf")
        metrics["modes"][mode] = s
    write_per_frame_csv(os.path.join(out, "per_frame.csv"), rows)
    plot_add_curves(os.path.join(out, "add_curve.png"), {m: np.asarray(v) for m, v in per_mode_add.items()})
    pictures = []
    scored.sort(key=lambda x: x[0])
    picks = gallery_picks(scored, gallery)
    seen = set()
    for tag, (add, mode, ep_dir, ep, robot, cal) in picks:
        key = (ep_dir, mode)
        if key in seen:
            continue
        seen.add(key)
        sub = os.path.join(out, "gallery", f"{tag}_{len(seen):02d}")
        shutil.rmtree(sub, ignore_errors=True)
        res = write_overlays(ep, robot, cal, sub, count=1, video=False, progress=False)
        if res.get("pngs"):
            pictures.append((f"{tag}: {os.path.basename(ep_dir)} ({mode}), ADD {add * 1000:.1f} mm", os.path.relpath(res["pngs"][0], out)))
    command = "ctrnetx " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("ctrnetx") else f"ctrnetx evaluate {data} --out {out}"
    report = write_report(out, f"ctrnetx evaluation: {os.path.basename(os.path.abspath(data))}", metrics, command, pictures)
    metrics["report"] = report
    return metrics
