"""Audit a dataset's own camera extrinsics against ours (`ctrnetx audit`).

For every episode with `dataset_extrinsics.json` (written by `ctrnetx convert`): calibrate it (or
reuse a matching `calibrate-all` result), then compare the two poses, and how well each explains
the images:
- **keypoints**: the share of the confident detections (those the visibility step selected) that
  lie within the re-selection radius of their projection under the pose. Our estimate was fitted
  to these detections, so this cue favours it; it cannot tell a small error from none.
- **silhouette**: the mean IoU, over evenly spaced frames, of the robot rendered at the pose with
  the network's robot mask: evidence the pose was not fitted to.

Verdict per episode (`AuditConfig` holds the thresholds):
- `agree`: the poses differ by less than `max(floor, sigma_factor x our 1-sigma)` in translation
  and rotation;
- `dataset suspect`: they differ beyond that, ours fits the images clearly better on at least one
  cue and worse on none, and our own verdict is not `doubtful`;
- `ours suspect`: they differ and the dataset's pose fits clearly better on a cue, ours on none;
- `undecided`: they differ and the cues are split or cannot tell them apart, or ours is doubtful.
`audit.csv` holds one row per episode; `report.md` a table and, for every episode that does not
agree, a picture of one frame with both poses side by side.
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import numpy as np
import torch

from ctrnetx.data.conventions import read_dataset_extrinsics
from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.data.io import read_image, write_atomic_bytes, write_csv, write_image
from ctrnetx.errors import InputError
from ctrnetx.eval.metrics import mask_iou, rotation_error_deg, translation_error_m
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_and_detections, calibration_json, keypoint_agreement, resolve_config, zoom_config
from ctrnetx.pipeline.detect import detect_in_window, detect_zoomed, robot_missing
from ctrnetx.pipeline.engines import map_tasks
from ctrnetx.pipeline.many import EpisodeTask, cached_model, cached_robot, episode_tasks, reusable_result, run_key, use_threads

VERDICTS = ("agree", "dataset suspect", "ours suspect", "undecided")
AUDIT_FIELDS = [
    "episode", "verdict", "reason", "translation_diff_mm", "rotation_diff_deg", "our_sigma_mm", "our_verdict",
    "keypoints_agree_dataset", "keypoints_agree_ours", "mask_iou_dataset", "mask_iou_ours", "dataset_source", "picture",
]


@dataclasses.dataclass
class AuditConfig:
    agree_translation_m: float = 0.02  # poses closer than max(this, sigma_factor x our 1-sigma) agree
    agree_rotation_deg: float = 2.0
    sigma_factor: float = 2.0
    margin_keypoints: float = 0.10  # a pose fits "clearly better" by this share of keypoints ...
    margin_iou: float = 0.05  # ... or by this much mean mask IoU
    frames: int = 12  # frames rendered for the silhouette cue


@dataclasses.dataclass(frozen=True)
class Evidence:
    keypoints_agree: float  # share of selected detections within the radius of their projection
    mask_iou: float  # mean IoU of the rendered robot with the network mask over the sampled frames


def silhouette_agreement(renderer, robot, episode, T: np.ndarray, frames: list[int], masks: np.ndarray) -> float:
    """Mean IoU over `frames` of the robot rendered at `T` with the boolean network masks
    `masks (len(frames), H, W)` at image resolution."""
    from ctrnetx.pipeline.overlay import render_robot_mask

    ious = [mask_iou(render_robot_mask(renderer, robot, episode.joints[i], episode.intrinsics, T), m) for i, m in zip(frames, masks)]
    return float(np.mean(ious)) if ious else float("nan")


def decide(diff_t: float, diff_r: float, sigma_t: float, sigma_r: float, ours: Evidence, theirs: Evidence, our_label: str, cfg: AuditConfig) -> tuple[str, str]:
    """`(verdict, reason)` from the pose difference (m, deg), our 1-sigma and both poses' evidence."""
    tol_t = max(cfg.agree_translation_m, cfg.sigma_factor * (sigma_t if np.isfinite(sigma_t) else 0.0))
    tol_r = max(cfg.agree_rotation_deg, cfg.sigma_factor * (sigma_r if np.isfinite(sigma_r) else 0.0))
    diff = f"the poses differ by {1000 * diff_t:.0f} mm / {diff_r:.1f} deg"
    if diff_t <= tol_t and diff_r <= tol_r:
        return "agree", f"{diff}, within {1000 * tol_t:.0f} mm / {tol_r:.1f} deg (our uncertainty)"
    d_kp = ours.keypoints_agree - theirs.keypoints_agree
    d_iou = ours.mask_iou - theirs.mask_iou
    cues = [(d, m) for d, m in ((d_kp, cfg.margin_keypoints), (d_iou, cfg.margin_iou)) if np.isfinite(d)]
    better = any(d > m for d, m in cues)
    worse = any(d < -m for d, m in cues)
    evidence = f"keypoints agreeing {100 * theirs.keypoints_agree:.0f} % (dataset) vs {100 * ours.keypoints_agree:.0f} % (ours), mask IoU {theirs.mask_iou:.2f} vs {ours.mask_iou:.2f}"
    if better and not worse:
        if our_label == "doubtful":
            return "undecided", f"{diff}; ours fits the images better ({evidence}) but our calibration is doubtful"
        return "dataset suspect", f"{diff}, beyond our uncertainty; ours fits the images better ({evidence})"
    if worse and not better:
        return "ours suspect", f"{diff}; the dataset's pose fits the images better ({evidence})"
    return "undecided", f"{diff}; the images do not tell which is right ({evidence})"


def audit_task(task: EpisodeTask, cfg: CalibrationConfig, audit_cfg: AuditConfig, model_path: str | None, results: str | None, key: str, out: str, threads: int | None = None) -> dict:
    """Audit one episode; returns its audit.csv row (bad input: an `error` row with the reason)."""
    use_threads(threads)
    try:
        return _audit_episode(task, cfg, audit_cfg, model_path, results, key, out)
    except InputError as e:
        return _error_row(task, str(e))


def _error_row(task: EpisodeTask, reason: str) -> dict:
    return {"episode": task.rel, "verdict": "error", "reason": reason}


def _audit_episode(task, cfg, audit_cfg, model_path, results, key, out) -> dict:
    theirs = read_dataset_extrinsics(task.episode_dir)
    if theirs is None:
        return _error_row(task, "no dataset_extrinsics.json in the episode")
    robot = cached_robot(robot_ref_of(task.episode_dir))
    episode = load_episode(task.episode_dir, robot.joint_names)
    model = cached_model(model_path, robot.name)
    n = len(episode)
    frames = sorted(set(np.linspace(0, n - 1, min(audit_cfg.frames, n)).round().astype(int).tolist()))
    res = reusable_result(os.path.join(results, task.rel, "calibration.json"), key) if results else None
    if res is None:
        cal, det = calibrate_and_detections(episode, robot, model, cfg, progress=False)
        res = calibration_json(cal, robot, model_path)
        mask_prob = det.mask_prob[frames]
    else:  # reuse the pose; the masks of the sampled frames only need the network
        imgs = [read_image(episode.image_path(i)) for i in frames]
        full = resolve_config(cfg, model)
        zoom = zoom_config(full)
        # both passes per frame: the sampled frames are too far apart for a `RobotTrack`, so a
        # far robot's masks can differ slightly from those calibrate's tracked detection gave
        det = detect_zoomed(model, imgs, full.decoder, full.detect_input_scale, zoom, scales=tuple(full.detect_scales))
        if res.get("search_window") and zoom is not None:  # calibrate found the robot by a search
            missing = [int(j) for j in np.nonzero(robot_missing(det, zoom))[0]]
            if missing:
                detect_in_window(model, [imgs[j] for j in missing], det, missing, tuple(res["search_window"]), zoom.min_keypoints, zoom.min_confidence, full.decoder, full.detect_input_scale, tuple(full.detect_scales))
        mask_prob = det.mask_prob
    if res.get("T_cam_base") is None:
        return {"episode": task.rel, "verdict": "undecided", "reason": f"no pose of ours: {res.get('reason', 'calibration failed')}", "dataset_source": theirs.get("source", "")}
    T_ours = np.asarray(res["T_cam_base"], dtype=np.float64)
    T_theirs = theirs["T_cam_base"]
    intr = episode.intrinsics
    masks = np.stack([cv2.resize(m.astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_LINEAR) > 0.5 for m in mask_prob])
    kps = robot.keypoint_set(res["keypoint_set"])
    kp3d = robot.keypoints(torch.as_tensor(episode.joints, dtype=torch.float64), kps.name, shrink=float(res.get("keypoint_shrink", 1.0))).numpy()
    uv = np.asarray([fr["keypoints"] for fr in res["frames"]], dtype=np.float64)
    selected = np.asarray([fr["selected"] for fr in res["frames"]], dtype=bool)
    radius = float(res.get("reprojection_threshold_px", cfg.reprojection_threshold * np.hypot(intr.width, intr.height)))  # the radius calibrate used
    from ctrnetx.render.synthetic import SyntheticRenderer

    renderer = SyntheticRenderer(robot, robot.urdf.source_path)
    try:
        evidence = {
            name: Evidence(keypoint_agreement(T, kp3d, uv, selected, intr.K, episode.distortion, radius), silhouette_agreement(renderer, robot, episode, T, frames, masks))
            for name, T in (("dataset", T_theirs), ("ours", T_ours))
        }
        unc = res.get("uncertainty", {})
        sigma_t, sigma_r = float(unc.get("sigma_translation_m", np.nan)), float(unc.get("sigma_rotation_deg", np.nan))
        diff_t, diff_r = translation_error_m(T_ours, T_theirs), rotation_error_deg(T_ours[:3, :3], T_theirs[:3, :3])
        our_label = res.get("verdict", {}).get("label", "")
        verdict, reason = decide(diff_t, diff_r, sigma_t, sigma_r, evidence["ours"], evidence["dataset"], our_label, audit_cfg)
        picture = ""
        if verdict != "agree":
            best = frames[int(np.argmax([selected[i].sum() for i in frames]))]
            picture = _side_by_side(renderer, robot, episode, best, T_theirs, T_ours, os.path.join(out, "pictures", task.rel.replace(os.sep, "__") + ".png"))
    finally:
        renderer.close()
    return {
        "episode": task.rel, "verdict": verdict, "reason": reason,
        "translation_diff_mm": f"{1000 * diff_t:.1f}", "rotation_diff_deg": f"{diff_r:.2f}",
        "our_sigma_mm": f"{1000 * sigma_t:.1f}" if np.isfinite(sigma_t) else "", "our_verdict": our_label,
        "keypoints_agree_dataset": f"{evidence['dataset'].keypoints_agree:.3f}", "keypoints_agree_ours": f"{evidence['ours'].keypoints_agree:.3f}",
        "mask_iou_dataset": f"{evidence['dataset'].mask_iou:.3f}", "mask_iou_ours": f"{evidence['ours'].mask_iou:.3f}",
        "dataset_source": theirs.get("source", ""), "picture": picture,
    }


def _side_by_side(renderer, robot, episode, i: int, T_theirs: np.ndarray, T_ours: np.ndarray, path: str) -> str:
    """One frame twice, the robot outlined at the dataset's pose (left, orange) and at ours (right,
    green); written to `path` (PNG)."""
    from ctrnetx.pipeline.overlay import render_robot_mask
    from ctrnetx.render.draw import draw_mask_outline, put_label

    img = read_image(episode.image_path(i))
    panels = []
    for T, color, label in ((T_theirs, (255, 140, 0), "dataset extrinsics"), (T_ours, (0, 255, 0), "ctrnetx")):
        mask = render_robot_mask(renderer, robot, episode.joints[i], episode.intrinsics, T)
        panels.append(put_label(draw_mask_outline(img, mask, color, 2, fill_alpha=0.25), f"{label}, frame {episode.image_names[i]}"))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    write_image(path, np.concatenate(panels, axis=1))
    return path


def audit(root: str, out: str, cfg: CalibrationConfig | None = None, audit_cfg: AuditConfig | None = None, model_path: str | None = None, results: str | None = None, engine: str = "local", address: str | None = None, workers: int | None = None, progress: bool = True, threads: int | None = None) -> dict:
    """Audit every episode under `root` that has dataset extrinsics; writes `out/audit.csv` and
    `out/report.md` (`threads` as in `calibrate_all`). Returns the verdict counts and paths."""
    if engine == "ray" and threads is None:
        threads = 1
    cfg = cfg or CalibrationConfig()
    audit_cfg = audit_cfg or AuditConfig()
    if cfg.mode != "batch":
        raise InputError("the audit compares one pose per episode: use batch mode")
    tasks = [t for t in episode_tasks(root, out) if os.path.exists(os.path.join(t.episode_dir, "dataset_extrinsics.json"))]
    if not tasks:
        raise InputError(f"no episode under {root} has dataset_extrinsics.json; convert the dataset with ctrnetx convert (DROID, ctrnetx-panda) or write one per episode")
    if results and not os.path.isdir(results):
        raise InputError(f"results folder not found: {results}")
    os.makedirs(out, exist_ok=True)
    key = run_key(cfg, model_path)
    rows = {}
    args = (cfg, audit_cfg, model_path, results, key, os.path.abspath(out), threads)
    for t, row in map_tasks(audit_task, tasks, args, engine, address, workers, threads or 1, on_error=_error_row, desc="audit", progress=progress):
        rows[t.rel] = row
    ordered = [rows[t.rel] for t in tasks]
    csv_path = os.path.join(out, "audit.csv")
    write_csv(csv_path, AUDIT_FIELDS, ordered)
    report = os.path.join(out, "report.md")
    write_atomic_bytes(report, _report(ordered, out).encode())
    counts = {v: sum(r["verdict"] == v for r in ordered) for v in (*VERDICTS, "error")}
    return {"episodes": len(ordered), "counts": counts, "csv": csv_path, "report": report}


def _report(rows: list[dict], out: str) -> str:
    lines = ["# Extrinsics audit", "", "| episode | verdict | translation diff mm | rotation diff deg | mask IoU dataset / ours | reason |", "|---|---|---|---|---|---|"]
    for r in rows:
        iou = f"{r.get('mask_iou_dataset', '')} / {r.get('mask_iou_ours', '')}" if r.get("mask_iou_ours") else ""
        lines.append(f"| {r['episode']} | {r['verdict']} | {r.get('translation_diff_mm', '')} | {r.get('rotation_diff_deg', '')} | {iou} | {r.get('reason', '')} |")
    flagged = [r for r in rows if r.get("picture")]
    if flagged:
        lines += ["", "## Episodes that do not agree", "", "Left: the robot at the dataset's extrinsics (orange); right: at ours (green)."]
        for r in flagged:
            lines += ["", f"### {r['episode']}: {r['verdict']}", "", r["reason"], "", f"![{r['episode']}]({os.path.relpath(r['picture'], out)})"]
    return "\n".join(lines) + "\n"
