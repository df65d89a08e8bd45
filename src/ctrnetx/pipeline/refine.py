"""Render-and-compare refinement of `T_cam_base` (`ctrnetx calibrate --refine`).

Starting from the PnP estimate, a left-multiplied SE(3) correction is optimised (Adam) so that the
differentiable silhouettes of the robot, posed by FK for a few frames of the episode, match the
keypoint network's predicted robot masks. `ignore_tool` leaves the tool out (see
`render.silhouette.tool_zone`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ctrnetx.geometry.intrinsics import Intrinsics
from ctrnetx.geometry.se3 import axis_angle_to_matrix, make_transform
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings, arm_links, render_silhouette, silhouette_loss, tool_zone
from ctrnetx.robot.model import Robot


@dataclass
class RefineConfig:
    frames: int = 8
    iterations: int = 40
    lr: float = 3e-3
    min_mask_px: int = 20  # frames whose predicted mask is smaller are skipped
    # render without the tool and do not penalise mask pixels near the flange; measured worse than
    # rendering the URDF's hand, even on episodes with other tools (README), so off by default
    ignore_tool: bool = False


def soft_iou(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a + b - a * b).sum().clamp_min(1e-9))


def refine_pose(robot: Robot, T0: np.ndarray, joints: np.ndarray, masks: np.ndarray, intr: Intrinsics, cfg: RefineConfig | None = None, meshes: RobotMeshes | None = None) -> tuple[np.ndarray, dict]:
    """Refine `T0 (4, 4)` against predicted masks `(T, h, w)` in [0, 1] of frames with `joints (T, J)`.

    `intr` are the intrinsics of the full image; masks may be smaller (any uniform scale).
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
    delta = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=cfg.lr)

    def pose() -> torch.Tensor:
        D = make_transform(axis_angle_to_matrix(delta[:3]), delta[3:])
        return D @ T0_t

    with torch.no_grad():
        before = soft_iou(render_silhouette(robot, meshes, q, T0_t, K, h, w), target)
    best, best_loss = T0_t.clone(), float("inf")
    for _ in range(cfg.iterations):
        T = pose()
        sil = render_silhouette(robot, meshes, q, T, K, h, w)
        zone = tool_zone(robot, q, T.detach(), K, h, w) if cfg.ignore_tool else None
        loss = silhouette_loss(sil, target, zone)
        if loss.item() < best_loss:
            best_loss, best = loss.item(), pose().detach().clone()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = soft_iou(render_silhouette(robot, meshes, q, best, K, h, w), target)
    T = best.double().numpy()
    return T, {"frames": int(len(pick)), "soft_iou_before": round(before, 4), "soft_iou_after": round(after, 4), "seconds": round(time.perf_counter() - t0, 2)}
