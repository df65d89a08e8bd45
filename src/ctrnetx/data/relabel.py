"""Keypoint labels for a keypoint set that a synthetic dataset was not generated with.

A stored frame keeps its joints, `K`, `T_cam_base` and per-link segmentation, which is enough to
label any other keypoint set of the same robot: pixel = projection of the FK keypoint (exact, as at
generation time); `in_frame` from the image bounds; `occluded` when the point's surface faces away
from the camera (it sits on the far side of its own link: `Robot.keypoint_normals`) or when its link
covers no pixel within `window_px` of it in the segmentation (another link or object hides it).
Depth is not stored, so a point hidden by another part of its own link that faces the camera
still counts as unoccluded.
"""

from __future__ import annotations

import numpy as np
import torch

from ctrnetx.geometry.intrinsics import in_image, project_points
from ctrnetx.geometry.se3 import transform_points
from ctrnetx.robot.model import Robot


def derive_keypoint_labels(robot: Robot, meta: dict, seg_png: np.ndarray, set_name: str, window_px: int = 2, back_facing_cos: float = 0.2) -> dict:
    """Labels of `set_name` for one stored frame, in the layout of the stored ones.

    `meta`: the frame's JSON (joints, extra_joints, K, width, height, T_cam_base); `seg_png`:
    its `(H, W)` uint8 segmentation (0 background, 255 other objects, 1 + link index). A surface
    point counts as facing away when the cosine between its normal and the viewing ray exceeds
    `back_facing_cos` (0.2; grazing points stay visible). Against the generator's depth test
    (`python bench/label_agreement.py`, 150 held-out frames each of seeds 99 full / 98 partial):
    88.0 / 89.0 % of in-frame keypoints agree, against 67.3 / 75.7 % from the segmentation alone.
    Returns `{"uv": (K, 2) px, "depth_m": (K,), "in_frame": (K,), "occluded": (K,)}` as lists.
    """
    q = torch.tensor([meta["joints"]], dtype=torch.float64)
    T_base_link = robot.forward_kinematics(q, meta.get("extra_joints") or None)  # (1, L, 4, 4)
    xyz = robot.keypoints(q, set_name, T_base_link=T_base_link)  # (1, K, 3) base frame
    T = torch.tensor(meta["T_cam_base"], dtype=torch.float64)
    p_cam = transform_points(T, xyz[0])
    K = torch.tensor(meta["K"], dtype=torch.float64)
    uv = project_points(p_cam, K).numpy()
    z = p_cam[:, 2].numpy()
    w, h = int(meta["width"]), int(meta["height"])
    in_frame = in_image(uv, w, h, z, min_depth=1e-3)
    kps = robot.keypoint_set(set_name)
    normals = robot.keypoint_normals(set_name)  # (K, 3) link frame, NaN off the surface
    R_base_link = T_base_link[0, [robot.link_index(ln) for ln in kps.links], :3, :3].numpy()
    n_cam = np.einsum("ij,kjl,kl->ki", T[:3, :3].numpy(), R_base_link, np.nan_to_num(normals))
    ray = p_cam.numpy() / np.linalg.norm(p_cam.numpy(), axis=1, keepdims=True)
    back_facing = np.isfinite(normals[:, 0]) & ((n_cam * ray).sum(1) > back_facing_cos)
    occluded = back_facing.copy()
    for i in np.nonzero(in_frame)[0]:
        u, v = int(round(uv[i, 0])), int(round(uv[i, 1]))
        patch = seg_png[max(0, v - window_px): v + window_px + 1, max(0, u - window_px): u + window_px + 1]
        occluded[i] |= not np.any(patch == 1 + robot.link_index(kps.links[i]))
    return {"uv": uv.tolist(), "depth_m": z.tolist(), "in_frame": in_frame.tolist(), "occluded": occluded.tolist()}
