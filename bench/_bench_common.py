"""Helpers shared by the benchmark scripts: cached detections, the 2D error of detections
against the projections of a reference pose, and the network mask against the silhouette there."""

from __future__ import annotations

import hashlib
import json
import os
import time

import cv2
import numpy as np
import torch

from ctrnetx.data.episode import Episode
from ctrnetx.data.relabel import derive_keypoint_labels
from ctrnetx.eval.metrics import mask_iou
from ctrnetx.models.store import default_model_path
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.pipeline.calibrate import CalibrationConfig, run_detection, search_config
from ctrnetx.pipeline.detect import Detections
from ctrnetx.robot.spec import load_robot


def episode_parser(doc: str):
    """The arguments every episode benchmark takes: episode folders (`dirs`), `--model`, `--cache`
    (described by the first paragraph of `doc`). Sets 2 CPU threads."""
    import argparse

    torch.set_num_threads(2)
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+", help="episode folders with ground_truth.json, or folders of them")
    ap.add_argument("--model", default=None, help="keypoint model (default: the built-in one)")
    ap.add_argument("--cache", default=None, help="folder for cached detections")
    return ap


def episode_name(path: str) -> str:
    """`dataset/episode` for episodes inside a dataset folder, else the folder's name."""
    parts = os.path.normpath(os.path.abspath(path)).split(os.sep)
    if len(parts) >= 3 and parts[-2] == "episodes":
        return f"{parts[-3]}/{parts[-1]}"
    return parts[-1]


def _cache_key(model_path: str | None, episode_dir: str, cfg: CalibrationConfig) -> str:
    path = model_path or default_model_path()
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    fields = f"{digest}|{os.path.abspath(episode_dir)}|{cfg.decoder}" + (f"|{cfg.detect_input_scale:g}" if cfg.detect_input_scale != 1.0 else "") + (
        "|scales" + ",".join(f"{x:g}" for x in cfg.detect_scales) if tuple(cfg.detect_scales) != (1.0,) else "") + (
        f"|zoom{cfg.detect_zoom_below:g}" + ("|track" if cfg.detect_track else "") if cfg.detect_zoom_below > 0 else "") + (
        f"|search{cfg.detect_search_below:g}:{cfg.detect_search_zoom:g}" if search_config(cfg) is not None else "")
    return hashlib.sha256(fields.encode()).hexdigest()[:20]


def cached_detections(model, model_path: str | None, episode: Episode, episode_dir: str, cfg: CalibrationConfig, cache: str | None) -> tuple[Detections, float | None]:
    """The episode's detections, from `cache` when there; returns them and the seconds detection
    took (None when read from the cache)."""
    file = os.path.join(cache, _cache_key(model_path, episode_dir, cfg) + ".npz") if cache else None
    if file and os.path.exists(file):
        z = np.load(file)
        window = tuple(int(v) for v in z["search_window"]) if "search_window" in z else None
        return Detections(z["uv"], z["confidence"], z["part_prob"], z["mask_prob"], z["zoomed"] if "zoomed" in z else None, window, z["windows"] if "windows" in z else None), None
    t0 = time.perf_counter()
    det = run_detection(model, episode, cfg, progress=False)
    seconds = time.perf_counter() - t0
    if file:
        os.makedirs(cache, exist_ok=True)
        tmp = file + ".tmp.npz"
        np.savez_compressed(tmp, uv=det.uv, confidence=det.confidence, part_prob=det.part_prob, mask_prob=det.mask_prob, **({"zoomed": det.zoomed} if det.zoomed is not None else {}),
                            **({"search_window": np.array(det.search_window)} if det.search_window is not None else {}),
                            **({"windows": det.windows} if det.windows is not None else {}))
        os.replace(tmp, file)
    return det, seconds


def reference_projections(robot, kps, episode: Episode, T_true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections `(T, K, 2)` px of the keypoint set under the reference pose, and in-frame `(T, K)`."""
    kp3d = robot.keypoints(torch.as_tensor(episode.joints, dtype=torch.float64), kps.name).numpy()
    uv, z = project_with_depth(T_true, episode.intrinsics.K, kp3d)
    w, h = episode.intrinsics.width, episode.intrinsics.height
    inside = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    return uv, inside


def detection_errors(robot, kps, episode: Episode, det: Detections, T_true: np.ndarray, min_confidence: float) -> dict:
    """2D error of confident detections whose reference projection is in the frame: overall median,
    p90, share under 3 px, and per part; per keypoint the median offset (bias) and the spread around it."""
    ref, inside = reference_projections(robot, kps, episode, T_true)
    ok = inside & (det.confidence >= min_confidence)
    diff = det.uv - ref
    err = np.linalg.norm(diff, axis=-1)
    e = err[ok]
    parts = {}
    for part in dict.fromkeys(kps.parts):
        cols = np.array([p == part for p in kps.parts])
        m = ok & cols[None, :]
        parts[part] = {"count": int(m.sum()), "median_px": float(np.median(err[m])) if m.any() else float("nan")}
    per_kp = {}
    for k, name in enumerate(kps.names):
        m = ok[:, k]
        if m.sum() < 3:
            continue
        d = diff[m, k]
        bias = np.median(d, 0)
        per_kp[name] = {"count": int(m.sum()), "bias_px": bias.tolist(), "bias_norm_px": float(np.linalg.norm(bias)), "spread_px": float(np.median(np.linalg.norm(d - bias, axis=1)))}
    return {
        "count": int(ok.sum()),
        "median_px": float(np.median(e)) if len(e) else float("nan"),
        "p90_px": float(np.percentile(e, 90)) if len(e) else float("nan"),
        "under_3px": float((e < 3).mean()) if len(e) else float("nan"),
        "parts": parts,
        "keypoints": per_kp,
    }


def mask_agreement(robot, episode: Episode, det: Detections, T_true: np.ndarray, frames: int = 40, tool_radius_m: float = 0.15) -> dict:
    """IoU of the network's robot mask (`mask_prob > 0.5`, resized to the image) with the robot
    rendered at the reference pose, on up to `frames` evenly spaced frames: median and p10 over the
    frames, and the median with the pixels within `tool_radius_m` of the flange left out (where a
    tool the robot description lacks, such as panda_1's checkerboard plate, may be)."""
    from ctrnetx.pipeline.overlay import render_robot_mask
    from ctrnetx.render.silhouette import tool_zone
    from ctrnetx.render.synthetic import SyntheticRenderer

    intr = episode.intrinsics
    idx = sorted(set(np.linspace(0, len(episode) - 1, min(frames, len(episode))).round().astype(int).tolist()))
    renderer = SyntheticRenderer(robot, robot.urdf.source_path)
    try:
        ref = np.stack([render_robot_mask(renderer, robot, episode.joints[i], intr, T_true) for i in idx])
    finally:
        renderer.close()
    net = np.stack([cv2.resize(det.mask_prob[i].astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_LINEAR) > 0.5 for i in idx])
    q = torch.as_tensor(episode.joints[idx], dtype=torch.float64)
    zone = tool_zone(robot, q, torch.as_tensor(T_true), torch.as_tensor(intr.K), intr.height, intr.width, tool_radius_m).numpy()
    iou = np.array([mask_iou(n, r) for n, r in zip(net, ref)])
    iou_arm = np.array([mask_iou(n & ~z, r & ~z) for n, r, z in zip(net, ref, zone)])
    return {"frames": len(idx), "median_iou": float(np.median(iou)), "p10_iou": float(np.percentile(iou, 10)), "median_iou_without_tool_zone": float(np.median(iou_arm))}


def dataset_robot(meta_path: str, cache: dict):
    """The robot of the synthetic dataset that holds frame `meta_path` (OUT/frames/SSS/NNNNNN.json),
    loaded once per dataset into `cache`."""
    manifest = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(meta_path))), "dataset.json")
    if manifest not in cache:
        with open(manifest) as f:
            cache[manifest] = load_robot(json.load(f)["robot"])
    return cache[manifest]


def frame_labels(robot, meta: dict, seg: np.ndarray, set_name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic frame's labels of `set_name`: the stored ones, else derived from its joints,
    camera and segmentation (`data.relabel`). `uv (K, 2)` px, `in_frame (K,)` (finite and in the
    image), `occluded (K,)`."""
    lab = meta["keypoints"].get(set_name) or derive_keypoint_labels(robot, meta, seg, set_name)
    uv = np.asarray(lab["uv"], dtype=np.float64)
    return uv, np.asarray(lab["in_frame"], bool) & np.all(np.isfinite(uv), axis=1), np.asarray(lab["occluded"], bool)
