"""`ctrnetx bench pose`: fixed-seed benchmark episodes and the paper's comparison in one table.

Sets (generated once into the cache folder, same seeds every time):
- `full`: cameras that see the whole robot (DREAM-like);
- `partial`: close cameras, parts leave the frame; scored separately as `partial-in-view`
  (every frame shows some part) and `partial-in-out` (the robot leaves the view at times).

Variants run on the same detections where they can:
- `ctrnet-style`: soft-argmax decoding, single frame, no visibility (the CtRNet pipeline);
- `ctrnetx-single`, `ctrnetx-batch`: DARK, part visibility, single frame or pooled (CtRNet-X);
- `ctrnetx-single+outline`: ours in single mode, each frame's pose fitted to its outline and
  keypoints together (the default of single mode);
- `ctrnetx-batch+reselect`: ours, re-selecting keypoints from the first estimate;
- `ctrnetx-batch+reselect+outline`: ours, then the outline alignment (the default of batch mode);
- `oracle`: batch PnP on ground-truth 2D keypoints with 1.5 px noise (the floor of the method).
"""

from __future__ import annotations

import dataclasses
import glob
import os
import time

import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.episode import load_episode
from ctrnetx.data.io import read_mask
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error, summarize_add
from ctrnetx.eval.report import markdown_table
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import (
    CalibrationConfig,
    calibrate_from_detections,
    resolve_config,
    run_detection,
)
from ctrnetx.pipeline.detect import Detections
from ctrnetx.robot.spec import load_robot

VARIANTS = {
    "ctrnet-style": dict(decoder="soft_argmax", mode="single", visibility="none", reselect=False, outline=False),
    "ctrnetx-single": dict(decoder="dark", mode="single", visibility="builtin", reselect=False, outline=False),
    "ctrnetx-single+outline": dict(decoder="dark", mode="single", visibility="builtin", reselect=False, outline=True),
    "ctrnetx-batch": dict(decoder="dark", mode="batch", visibility="builtin", reselect=False, outline=False),
    "ctrnetx-batch+reselect": dict(decoder="dark", mode="batch", visibility="builtin", reselect=True, outline=False),
    "ctrnetx-batch+reselect+outline": dict(decoder="dark", mode="batch", visibility="builtin", reselect=True, outline=True),
}


def make_sets(cache: str, episodes: int, frames: int, width: int = 320, height: int = 240) -> dict[str, str]:
    out = {}
    for name, p_partial, seed in (("full", 0.0, 1001), ("partial", 1.0, 1002)):
        folder = os.path.join(cache, f"{name}_{episodes}x{frames}_{width}x{height}")
        cfg = dataclasses.replace(config_from_options("episode", width, height, frames), p_episode_partial=p_partial)
        generate(SynthJob(folder, episodes, seed=seed, workers=2), cfg, progress=False)
        out[name] = folder
    return out


def _oracle(ep, gt, robot, kp_set, noise_px, rng) -> Detections:
    T = np.asarray(gt["T_cam_base"])
    pts = robot.keypoints(torch.as_tensor(ep.joints), kp_set).numpy()
    uv, z = project_with_depth(T, ep.intrinsics.K, pts, ep.distortion)
    if kp_set in gt["frames"][0]["keypoints"]:
        vis = np.array([[i and not o for i, o in zip(fr["keypoints"][kp_set]["in_frame"], fr["keypoints"][kp_set]["occluded"])] for fr in gt["frames"]])
    else:  # a set the episode was not labelled with: in frame and on the robot mask (2 px)
        vis = np.zeros(uv.shape[:2], dtype=bool)
        w, h = ep.intrinsics.width, ep.intrinsics.height
        for t in range(len(ep)):
            mask = read_mask(os.path.join(ep.root, "masks", f"{t:05d}.png")) > 0
            for k, (u, v) in enumerate(np.round(uv[t]).astype(int)):
                if z[t, k] > 0 and 0 <= u < w and 0 <= v < h:
                    vis[t, k] = mask[max(0, v - 2) : v + 3, max(0, u - 2) : u + 3].any()
    return Detections(uv + rng.normal(0, noise_px, uv.shape), np.where(vis, 1.0, 0.0), np.ones((len(ep), len(robot.part_names))), np.zeros((len(ep), 1, 1)))


def run_bench(cache: str, episodes: int = 6, frames: int = 30, model_path: str | None = None, progress: bool = True, threads: int = 2) -> dict:
    """Accuracy per set and variant, and ms / frame (detection plus the variant's PnP) measured
    within each set on `threads` CPU threads."""
    sets = make_sets(cache, episodes, frames)
    torch.set_num_threads(threads)  # fixed, so that ms / frame compares across machines with more cores
    robot = load_robot("panda")
    model = load_model(model_path)
    kp_set = model.cfg.keypoint_set
    results: dict[str, dict[str, list]] = {}
    timing: dict[str, list[float]] = {}
    rng = np.random.default_rng(0)
    for set_name, folder in sets.items():
        eps = sorted(glob.glob(os.path.join(folder, "episodes", "episode_*[0-9]")))
        for ep_dir in tqdm(eps, desc=f"bench {set_name}", disable=None if progress else True):
            ep = load_episode(ep_dir, robot.joint_names)
            gt = load_ground_truth(ep_dir)
            T_true = np.asarray(gt["T_cam_base"])
            group = set_name
            if set_name == "partial":
                in_view = all(any(p["visible"] for p in fr["parts"].values()) for fr in gt["frames"])
                group = "partial-in-view" if in_view else "partial-in-out"
            eval_pts = robot.keypoints(torch.as_tensor(ep.joints), "dream").numpy()
            dets = {}
            for dec in ("soft_argmax", "dark"):
                t0 = time.perf_counter()
                dets[dec] = run_detection(model, ep, CalibrationConfig(decoder=dec), progress=False)
                timing.setdefault((group, f"detect-{dec}"), []).append((time.perf_counter() - t0) / len(ep))
            runs = {name: (dets[v["decoder"]], resolve_config(CalibrationConfig(bootstrap=0, **v), model)) for name, v in VARIANTS.items()}
            runs["oracle"] = (_oracle(ep, gt, robot, kp_set, 1.5, rng), CalibrationConfig(mode="batch", visibility="none", bootstrap=0, confidence_threshold=0.5, keypoint_shrink=1.0, outline=False))
            for name, (det, cfg) in runs.items():
                t0 = time.perf_counter()
                cal = calibrate_from_detections(ep, robot, kp_set, list(model.cfg.part_names), det, cfg)
                timing.setdefault((group, name), []).append((time.perf_counter() - t0) / len(ep))
                for i in range(len(ep)):
                    T = cal.T_cam_base if cfg.mode == "batch" else cal.T_frames[i]
                    results.setdefault(group, {}).setdefault(name, []).append(add_error(T, T_true, eval_pts[i]))
    table = []
    for group, by_variant in results.items():
        for name, adds in by_variant.items():
            s = summarize_add(adds)
            det_ms = 0.0 if name == "oracle" else 1000 * np.mean(timing[(group, f"detect-{VARIANTS[name]['decoder']}")])
            table.append({
                "set": group, "variant": name, "frames": s["frames"], "auc": f"{s['auc_add'] * 100:.1f}",
                "mean_add": f"{s['mean_add_m'] * 1000:.1f}", "median_add": f"{s['median_add_m'] * 1000:.1f}",
                "success": f"{s['success_rate'] * 100:.0f}%", "ms_per_frame": f"{det_ms + 1000 * np.mean(timing[(group, name)]):.1f}",
            })
    return {"sets": sets, "rows": table}


def format_table(rows: list[dict]) -> str:
    return markdown_table(rows, [("set", "set"), ("variant", "variant"), ("frames", "frames"), ("auc", "AUC ADD"), ("mean_add", "mean ADD mm"), ("median_add", "median ADD mm"), ("success", "success"), ("ms_per_frame", "ms / frame")])


__all__ = ["format_table", "run_bench"]
