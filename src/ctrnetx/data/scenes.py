"""Scene geometry for synthetic data: joint samples, smooth trajectories and camera placement
for the three regimes (`full`, `partial`, `episode`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ctrnetx.geometry.intrinsics import Intrinsics, project_with_depth
from ctrnetx.render.randomize import CameraConfig
from ctrnetx.robot.model import Robot

REGIMES = ("full", "partial", "episode")


@dataclass
class JointSamplingConfig:
    p_near_home: float = 0.5  # Gaussian around the home pose, else uniform within the limits
    home_std_rad: float = 0.7
    limit_margin: float = 0.02  # fraction of each joint's range kept away from the limits
    min_link_gap_m: float = 0.035  # self-collision proxy: surface points of links 3+ apart in the chain
    min_height_m: float = 0.0  # points of links outside the base part stay above the floor


def _limits(robot: Robot, margin: float) -> tuple[np.ndarray, np.ndarray]:
    lim = robot.joint_limits.copy()
    lim = np.where(np.isfinite(lim), lim, np.array([-np.pi, np.pi]))
    span = lim[:, 1] - lim[:, 0]
    return lim[:, 0] + margin * span, lim[:, 1] - margin * span


def _plausible(robot: Robot, q: np.ndarray, cfg: JointSamplingConfig) -> bool:
    kps = robot.keypoint_set("surface")
    pts = robot.keypoints(torch.as_tensor(q[None], dtype=torch.float64), "surface")[0].numpy()
    link_idx = np.array([robot.link_index(ln) for ln in kps.links])
    base_links = set(robot.parts.get("base", (robot.base_link,)))
    upper = np.array([ln not in base_links for ln in kps.links])
    if np.any(pts[upper, 2] < cfg.min_height_m):
        return False
    far_apart = np.abs(link_idx[:, None] - link_idx[None, :]) >= 3
    d = np.linalg.norm(pts[:, None] - pts[None, :], axis=-1)
    return not np.any(d[far_apart] < cfg.min_link_gap_m)


def sample_joints(robot: Robot, rng: np.random.Generator, cfg: JointSamplingConfig, home: np.ndarray | None = None, tries: int = 50) -> np.ndarray:
    """One plausible joint vector `(J,)` inside the limits (rejection-sampled)."""
    lo, hi = _limits(robot, cfg.limit_margin)
    home = np.clip(np.zeros(robot.num_joints) if home is None else home, lo, hi)
    q = home
    for _ in range(tries):
        if rng.random() < cfg.p_near_home:
            q = np.clip(home + rng.normal(0, cfg.home_std_rad, robot.num_joints), lo, hi)
        else:
            q = rng.uniform(lo, hi)
        if _plausible(robot, q, cfg):
            return q
    if _plausible(robot, home, cfg):  # no draw was plausible: the (clipped) home pose
        return home
    raise RuntimeError(f"sample_joints found no plausible joint vector in {tries} draws, and the home pose is not plausible either")


def sample_trajectory(robot: Robot, rng: np.random.Generator, frames: int, cfg: JointSamplingConfig, home: np.ndarray | None = None) -> np.ndarray:
    """A smooth joint trajectory `(T, J)`: plausible waypoints joined by cosine blends."""
    lo, hi = _limits(robot, cfg.limit_margin)
    n_way = max(2, min(6, frames // 15 + 2))
    way = [sample_joints(robot, rng, cfg, home)]
    for _ in range(n_way - 1):  # stay near the previous waypoint, as in a manipulation episode
        local = JointSamplingConfig(**{**cfg.__dict__, "p_near_home": 1.0, "home_std_rad": 0.5})
        way.append(sample_joints(robot, rng, local, way[-1]))
    way = np.stack(way)
    t = np.linspace(0, n_way - 1, frames)
    i = np.minimum(t.astype(int), n_way - 2)
    s = t - i
    s = 0.5 - 0.5 * np.cos(np.pi * s)
    return np.clip(way[i] * (1 - s)[:, None] + way[i + 1] * s[:, None], lo, hi)


def sample_intrinsics(rng: np.random.Generator, width: int, height: int, cfg: CameraConfig) -> Intrinsics:
    hfov = np.radians(rng.uniform(*cfg.hfov_deg))
    fx = width / (2 * np.tan(hfov / 2))
    fy = fx * (1 + rng.uniform(-cfg.aspect_jitter, cfg.aspect_jitter))
    cx = (width - 1) / 2 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter) * width
    cy = (height - 1) / 2 + rng.uniform(-cfg.principal_jitter, cfg.principal_jitter) * height
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), width, height)


def look_at(eye, target, roll_rad: float = 0.0) -> np.ndarray:
    """`T_cam_base` `(4, 4)` of an OpenCV camera at `eye` looking at `target` (`(3,)`, m, base frame).

    The camera's +z points at the target and +y roughly down (base -z); `roll_rad` turns the
    camera about its own z axis.
    """
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.array([z[1], -z[0], 0.0])  # z x up, with up = base +z
    if np.linalg.norm(x) < 1e-9:  # looking straight up or down: z x base +x
        x = np.array([0.0, z[2], -z[1]])
    x /= np.linalg.norm(x)
    y = np.array([z[1] * x[2] - z[2] * x[1], z[2] * x[0] - z[0] * x[2], z[0] * x[1] - z[1] * x[0]])
    c, s = np.cos(roll_rad), np.sin(roll_rad)
    R_base_cam = np.stack([x, y, z], 1) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R_base_cam.T
    T[:3, 3] = -R_base_cam.T @ eye
    return T


def _camera_pose(eye: np.ndarray, target: np.ndarray, rng: np.random.Generator, roll_deg: float) -> np.ndarray:
    return look_at(eye, target, np.radians(rng.normal(0, roll_deg)))


def _project(T_cam_base: np.ndarray, intr: Intrinsics, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return project_with_depth(T_cam_base, intr.K, pts)


def _inside(uv: np.ndarray, z: np.ndarray, intr: Intrinsics, margin: float) -> np.ndarray:
    mx, my = margin * intr.width, margin * intr.height
    return (z > 0.05) & (uv[:, 0] > mx - 0.5) & (uv[:, 0] < intr.width - 0.5 - mx) & (uv[:, 1] > my - 0.5) & (uv[:, 1] < intr.height - 0.5 - my)


def camera_full(robot_points: np.ndarray, intr: Intrinsics, rng: np.random.Generator, fill: tuple[float, float] = (0.35, 0.9)) -> np.ndarray:
    """`T_cam_base` that sees every point of `robot_points (N, 3)` (base frame), DREAM-like.

    The distance is set so that the robot spans a random fraction `fill` of the image.
    """
    centre = 0.5 * (robot_points.min(0) + robot_points.max(0))
    T = None
    for attempt in range(60):
        az = rng.uniform(-np.pi, np.pi)
        el = np.radians(rng.uniform(-5, 50))
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        target = centre + rng.normal(0, 0.05, 3)
        want = rng.uniform(*fill)
        dist = 1.5
        for _ in range(3):  # the projected size scales roughly with 1 / distance
            T = _camera_pose(target + dist * direction, target, rng, 0.0)
            uv, z = _project(T, intr, robot_points)
            if np.any(z <= 0.05):
                dist *= 1.5
                continue
            span = max(np.ptp(uv[:, 0]) / intr.width, np.ptp(uv[:, 1]) / intr.height)
            dist = float(np.clip(dist * span / want, 0.5, 6.0))
        eye = target + dist * direction
        if eye[2] < 0.05:
            continue
        T = _camera_pose(eye, target, rng, 4.0)
        uv, z = _project(T, intr, robot_points)
        if _inside(uv, z, intr, 0.03).all():
            return T
    # no sampled view held every point (e.g. a fill the image cannot give): step back along the
    # last direction until one does, so that a "full" view is always full
    for _ in range(30):
        dist *= 1.25
        T = _camera_pose(target + dist * direction, target, rng, 0.0)
        uv, z = _project(T, intr, robot_points)
        if _inside(uv, z, intr, 0.03).all():
            return T
    raise RuntimeError("camera_full found no camera pose that sees every robot point")


def camera_partial(robot_points: np.ndarray, intr: Intrinsics, rng: np.random.Generator, cfg: CameraConfig | None = None, tool_point: np.ndarray | None = None) -> np.ndarray:
    """A close camera aimed at the workspace, as in manipulation datasets: parts leave the frame.

    `robot_points (N, 3)` link origins (base frame, m); `tool_point (3,)` where the tool is
    mounted (default: the last robot point). With probability `cfg.p_partial_aim_tool` the
    camera aims at the tool from `cfg.partial_tool_distance_m`
    (a close-up of the hand); otherwise at a random robot point, the table in front of the robot
    or, rarely, anywhere near the robot (a few views see no robot at all), from
    `cfg.partial_distance_m`.
    """
    cfg = cfg or CameraConfig()
    for _ in range(60):
        distance = cfg.partial_distance_m
        # (no extra draw without close-ups: the same seed gives the same views as before)
        if cfg.p_partial_aim_tool > 0 and rng.random() < cfg.p_partial_aim_tool:
            target = (robot_points[-1] if tool_point is None else tool_point) + rng.normal(0, 0.04, 3)
            distance = cfg.partial_tool_distance_m
        else:
            r = rng.random()
            if r < 0.45:
                target = robot_points[rng.integers(len(robot_points))] + rng.normal(0, 0.08, 3)
            elif r < 0.9:
                target = np.array([rng.uniform(0.25, 0.85), rng.uniform(-0.5, 0.5), rng.uniform(-0.05, 0.35)])
            else:
                target = robot_points.mean(0) + rng.normal(0, 0.5, 3)
        dist = rng.uniform(*distance)
        az = rng.uniform(-np.pi, np.pi)
        el = np.radians(rng.uniform(5, 75))
        eye = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        if _partial_eye_ok(eye, robot_points):
            return _camera_pose(eye, target, rng, 8.0)
    # no draw was usable: a view from above the front of the workspace, if that is clear
    target = robot_points.mean(0)
    eye = target + np.array([0.9, 0.0, 0.6])
    if _partial_eye_ok(eye, robot_points):
        return _camera_pose(eye, target, rng, 8.0)
    raise RuntimeError("camera_partial found no camera position above the table and clear of the robot")


def _partial_eye_ok(eye: np.ndarray, robot_points: np.ndarray) -> bool:
    """A close camera must sit above the table (z >= 5 cm) and at least 20 cm from the robot."""
    return bool(eye[2] >= 0.05 and np.min(np.linalg.norm(robot_points - eye, axis=1)) >= 0.2)
