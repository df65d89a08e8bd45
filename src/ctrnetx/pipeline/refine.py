"""Render-and-compare refinement of `T_cam_base` (`ctrnetx calibrate --refine`).

Starting from the PnP estimate, a left-multiplied SE(3) correction is optimised (Adam) so that the
differentiable silhouettes of the robot, posed by FK for a few frames of the episode, match the
keypoint network's predicted robot masks. `ignore_tool` leaves the tool out (see
`render.silhouette.tool_zone`). With `keypoint_weight > 0` and the PnP's keypoints, a robust
reprojection term over all frames keeps the pose close to what the keypoints say, so that masks
that are off in places do not drag a good estimate away.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ctrnetx.geometry.intrinsics import Intrinsics, project_points
from ctrnetx.geometry.se3 import axis_angle_to_matrix, make_transform
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings, arm_links, render_silhouette, silhouette_loss, tool_zone
from ctrnetx.robot.model import Robot


@dataclass
class RefineConfig:
    frames: int = 8
    iterations: int = 100  # 40 left large errors half corrected (shifted-domain validation episodes, README)
    lr: float = 3e-3
    min_mask_px: int = 20  # frames whose predicted mask is smaller are skipped
    # render without the tool and do not penalise mask pixels near the flange; measured worse than
    # rendering the URDF's hand, even on episodes with other tools (README), so off by default
    ignore_tool: bool = False
    keypoint_weight: float = 0.002  # weight of the keypoint reprojection term (needs the keypoints); chosen on validation episodes
    keypoint_scale: float = 0.01  # Cauchy scale of that term, fraction of the image diagonal
    coarse_iterations: int = 0  # steps at half the mask resolution first; 60 was marginally better for 28 % more time (README)


def soft_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a + b - a * b).sum().clamp_min(1e-9))


def keypoint_term(T: torch.Tensor, kp3d: torch.Tensor, uv: torch.Tensor, w: torch.Tensor, K: torch.Tensor, scale_px: float) -> torch.Tensor:
    """Weighted mean Cauchy loss `log(1 + (r / scale)^2)` of the reprojection errors `r` (px) of
    keypoints `kp3d (N, 3)` (base frame) detected at `uv (N, 2)` with weights `w (N,)`, at pose `T`."""
    p = kp3d @ T[:3, :3].T + T[:3, 3]
    p = torch.cat([p[:, :2], p[:, 2:].clamp_min(1e-3)], -1)  # behind the camera: far off, finite
    r2 = ((project_points(p, K) - uv) ** 2).sum(-1) / scale_px**2
    return (w * torch.log1p(r2)).sum() / w.sum().clamp_min(1e-9)


def refine_pose(
    robot: Robot, T0: np.ndarray, joints: np.ndarray, masks: np.ndarray, intr: Intrinsics, cfg: RefineConfig | None = None, meshes: RobotMeshes | None = None, keypoints: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, dict]:
    """Refine `T0 (4, 4)` against predicted masks `(T, h, w)` in [0, 1] of frames with `joints (T, J)`.

    `intr` are the intrinsics of the full image; masks may be smaller (any uniform scale).
    `keypoints` = (3D keypoints `(N, 3)` in the base frame, detections `(N, 2)` in image px,
    weights `(N,)`): the PnP's inliers, used when `cfg.keypoint_weight > 0`.
    Returns the refined pose and a record (frames used, soft IoU before / after, seconds).
    """
    cfg = cfg or RefineConfig()
    t0 = time.perf_counter()
    area = masks.reshape(len(masks), -1).sum(1)
    cand = np.flatnonzero(area > cfg.min_mask_px)
    if len(cand) == 0:
        return T0, {"frames": 0, "skipped": "no frame has a predicted robot mask"}
    pick = cand[np.linspace(0, len(cand) - 1, min(cfg.frames, len(cand))).round().astype(int)]
    h, w = masks.shape[1:]
    K = torch.tensor(intr.resized(w, h).K, dtype=torch.float32)
    target = torch.tensor(masks[pick], dtype=torch.float32)
    q = torch.tensor(joints[pick], dtype=torch.float32)
    meshes = meshes or RobotMeshes(robot, SilhouetteSettings(), links=arm_links(robot) if cfg.ignore_tool else None)
    T0_t = torch.tensor(T0, dtype=torch.float32)
    use_kp = cfg.keypoint_weight > 0 and keypoints is not None and len(keypoints[0]) > 0
    if use_kp:
        kp3d, kp_uv, kp_w = (torch.tensor(a, dtype=torch.float32) for a in keypoints)
        K_full = torch.tensor(intr.K, dtype=torch.float32)
        scale_px = cfg.keypoint_scale * float(np.hypot(intr.width, intr.height))
    delta = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=cfg.lr)

    def pose() -> torch.Tensor:
        D = make_transform(axis_angle_to_matrix(delta[:3]), delta[3:])
        return D @ T0_t

    with torch.no_grad():
        before = soft_iou(render_silhouette(robot, meshes, q, T0_t, K, h, w), target)
    best = T0_t.clone()
    for iterations, factor in ((cfg.coarse_iterations, 2), (cfg.iterations, 1)):
        if iterations <= 0:
            continue
        hs, ws = h // factor, w // factor
        K_s = torch.tensor(intr.resized(ws, hs).K, dtype=torch.float32)
        target_s = torch.nn.functional.adaptive_avg_pool2d(target[:, None], (hs, ws))[:, 0] if factor > 1 else target
        best_loss = float("inf")  # losses of different resolutions do not compare
        for _ in range(iterations):
            T = pose()
            sil = render_silhouette(robot, meshes, q, T, K_s, hs, ws)
            zone = tool_zone(robot, q, T.detach(), K_s, hs, ws) if cfg.ignore_tool else None
            loss = silhouette_loss(sil, target_s, zone)
            if use_kp:
                loss = loss + cfg.keypoint_weight * keypoint_term(T, kp3d, kp_uv, kp_w, K_full, scale_px)
            if loss.item() < best_loss:
                best_loss, best = loss.item(), pose().detach().clone()
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        after = soft_iou(render_silhouette(robot, meshes, q, best, K, h, w), target)
    T = best.double().numpy()
    return T, {"frames": int(len(pick)), "soft_iou_before": round(before, 4), "soft_iou_after": round(after, 4), "seconds": round(time.perf_counter() - t0, 2)}
