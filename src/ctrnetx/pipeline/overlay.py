"""Overlays to judge a calibration by eye: the robot silhouette rendered at the estimated
`T_cam_base` outlined over each frame, detected keypoints (filled = used, hollow = not used)
and their projections under the estimate (small crosses). PNGs for a few frames, an MP4 for all."""

from __future__ import annotations

import os

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.episode import Episode
from ctrnetx.data.io import read_image, write_image
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.render.draw import draw_keypoints, draw_mask_outline, part_color, put_label
from ctrnetx.render.synthetic import SyntheticRenderer
from ctrnetx.robot.model import Robot


def render_robot_mask(renderer: SyntheticRenderer, robot: Robot, q: np.ndarray, intr, T_cam_base: np.ndarray) -> np.ndarray:
    """Boolean robot mask `(H, W)` rendered at joints `q (J,)` from `T_cam_base`."""
    renderer.set_joints(q)
    return renderer.render(intr, T_cam_base, rgb=False).seg >= 0


OUTLINE_COLOR = (0, 255, 0)
DOUBTFUL_COLOR = (255, 60, 0)  # single mode: a frame pose whose verdict is doubtful


def overlay_frame(img: np.ndarray, mask: np.ndarray | None, uv: np.ndarray, used: np.ndarray, proj: np.ndarray | None, colors, label: str, outline_color=OUTLINE_COLOR) -> np.ndarray:
    """One overlay: the robot's silhouette `mask (H, W)` outlined (None: no pose, none drawn), the
    detections `uv (K, 2)` (filled where `used`), the projections `proj (K, 2)` as crosses, a label."""
    out = draw_mask_outline(img, mask, outline_color, 2, fill_alpha=0.25) if mask is not None else img.copy()
    if proj is None:
        proj = np.zeros((0, 2))
    out = draw_keypoints(out, uv, colors, hollow=~used, radius=3)
    for u, v in proj:
        if np.isfinite(u) and np.isfinite(v):
            cv2.drawMarker(out, (int(round(u)), int(round(v))), (255, 255, 255), cv2.MARKER_CROSS, 6, 1)
    return put_label(out, label)


def write_overlays(episode: Episode, robot: Robot, cal, out_dir: str, count: int = 12, video: bool = True, progress: bool = True) -> dict:
    """Write `overlays/NNNNN.png` for `count` evenly spaced frames and `overlay.mp4` for all frames.

    Batch mode draws the episode pose on every frame. Single mode draws each frame's own pose,
    outlined green when its verdict is usable and red when doubtful; a frame without one gets no
    outline and the reason in its label."""
    if robot.urdf.source_path is None:
        return {"pngs": [], "skipped": f"robot '{robot.name}' was not loaded from a URDF file, so its meshes cannot be rendered"}
    T = cal.T_cam_base
    intr = episode.intrinsics
    renderer = SyntheticRenderer(robot, robot.urdf.source_path)
    kps = robot.keypoint_set(cal.summary["keypoint_set"])
    part_names = list(robot.part_names)
    colors = [part_color(part_names.index(p)) if p in part_names else (255, 255, 255) for p in kps.parts]
    shrink = float(cal.summary.get("keypoint_shrink", 1.0))  # the 3D points the estimate was fitted to
    kp3d = robot.keypoints(torch.as_tensor(episode.joints, dtype=torch.float64), kps.name, shrink=shrink).numpy()
    n = len(episode)
    pick = set(np.linspace(0, n - 1, min(count, n)).round().astype(int).tolist()) if count > 0 else set()
    frames = range(n) if video else sorted(pick)
    os.makedirs(os.path.join(out_dir, "overlays"), exist_ok=True)
    writer, tmp_video, pngs = None, os.path.join(out_dir, "overlay.tmp.mp4"), []
    for i in tqdm(frames, desc="overlays", unit="frame", disable=None if progress else True):
        img = read_image(episode.image_path(i))
        T_i, color, note = T, OUTLINE_COLOR, ""
        if cal.T_frames is not None:
            T_i = cal.T_frames[i]
            verdict = cal.frame_verdicts[i] if cal.frame_verdicts else None
            if T_i is None:
                note = f"; no pose: {cal.reasons[i]}"
            elif verdict is not None:
                note = f"; frame pose {verdict['label']}"
                color = DOUBTFUL_COLOR if verdict["label"] == "doubtful" else OUTLINE_COLOR
        mask = render_robot_mask(renderer, robot, episode.joints[i], intr, T_i) if T_i is not None else None
        proj = project_with_depth(T_i, intr.K, kp3d[i], episode.distortion)[0] if T_i is not None else None
        used = cal.used[i]
        vis = [p for j, p in enumerate(cal.visibility.part_names) if cal.visibility.part_visible[i, j]]
        label = f"{cal.image_names[i]}: {used.sum()}/{len(used)} keypoints used; parts seen: {' '.join(vis) if vis else 'none'}{note}"
        out = overlay_frame(img, mask, cal.uv[i], used, proj, colors, label, color)
        if i in pick:
            path = os.path.join(out_dir, "overlays", f"{i:05d}.png")
            write_image(path, out)
            pngs.append(path)
        if video and n > 1:
            if writer is None:
                writer = cv2.VideoWriter(tmp_video, cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (out.shape[1], out.shape[0]))
            writer.write(out[..., ::-1])
    renderer.close()
    result = {"pngs": pngs}
    if writer is not None:
        writer.release()
        final = os.path.join(out_dir, "overlay.mp4")
        os.replace(tmp_video, final)
        result["video"] = final
    return result
