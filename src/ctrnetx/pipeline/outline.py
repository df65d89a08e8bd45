"""Outline alignment: refine `T_cam_base` so that the robot's rendered outline lies on image edges.

The keypoint detector's errors on real frames are biased per keypoint, so pooling more frames
cannot average them away. The robot's outline is evidence of another kind: where the robot meets
the background the image has an edge, whatever the detector thinks. Starting from the keypoint
estimate, each round renders the robot (its URDF meshes, posed by FK) in every distinct joint
configuration of the episode (or, where the pose has moved the last render's outline by at most
`rerender_px`, half a pixel, re-projects that render's outline points), samples points along the
outer outline, and looks along each
outline normal for the strongest image edge within a search radius that shrinks from round to
round. The pose is then re-solved on the distances, along the normals, between the projected
outline points and those edges (robust soft-L1 loss: edges of the background, of a foreign tool
or of occluders are outvoted). Only the normal direction is constrained (a point sliding along
an edge costs nothing), so the solve needs outlines of several orientations: an episode provides
them.

In single-frame mode (`align_frames`) one configuration's outline is too little to hold a pose
against clutter: each frame's pose is fitted to its outline and its own keypoints together, and
kept only where clearly more of the outline then lies on edges. A frame may bring several
candidate poses (solved on different keypoints); the one whose outline ends with more of it on
edges is kept.

Everything is geometry and image gradients: nothing here was learnt, so it does not inherit the
detector's sim-to-real gap. Pixel quantities are given at 320 px image width and scaled with the
image.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ctrnetx.data.episode import Episode
from ctrnetx.data.io import read_image
from ctrnetx.errors import InputError
from ctrnetx.geometry.intrinsics import Intrinsics, project_with_depth, rescale_pixels
from ctrnetx.robot.model import Robot

REFERENCE_WIDTH_PX = 320  # the image width the pixel settings below are given at
OUTLINE_INSET_PX = 0.5  # how far inside the robot's boundary the centre of an outline pixel lies


@dataclass
class OutlineConfig:
    rounds: int = 15
    search_start_px: float = 20.0  # edge search radius along the normal in the first round
    search_end_px: float = 3.0  # ... and in the last
    sample_step_px: float = 3.0  # spacing of the outline samples
    loss_scale_px: float = 1.5  # soft-L1 scale of the point-to-edge distance
    min_edge: float = 4.0  # weakest accepted edge: grey-level change per pixel along the normal
    image_blur_px: float = 1.0  # Gaussian blur before the image gradient
    max_frames: int = 40  # distinct joint configurations used, spread over the episode
    ignore_tool: bool = True  # no samples on the tool's outline: real robots carry other tools
    mesh_faces: int = 2000  # face budget per link mesh of the render
    # The episode alignment's last `supersample_rounds` rounds (all when at least `rounds`) take
    # the outline from renders this many times finer than the image (1: the image's pixels),
    # which puts its samples closer to the robot's true boundary; the starts, the keep test and
    # single frames use the image's pixels. Started from the reference pose, the alignment
    # drifts 3.9 mm (median, 16 held-out synthetic episodes) on the image's pixels, 2.8 mm on
    # renders twice as fine, 2.8 mm three times as fine (`bench/outline_drift.py`); the last 5
    # rounds at 2 gave the poses of all 15 at 2 within 0.3 mm but one, for 1-6 s more per
    # episode than the image's pixels (docs/pipeline.md)
    render_supersample: int = 2
    supersample_rounds: int = 5
    # ... and those last rounds measure the point-to-edge distance with this soft-L1 scale instead
    # of loss_scale_px: near the end the matches are close, and a tighter scale lets the edges
    # that disagree with the rest (texture, occluders, shadows) pull less. Started from the
    # reference pose (`bench/outline_drift.py --set fine_loss_scale_px=S`), the 16 tuning
    # episodes drift 3.8 / 3.5 / 3.0 mm (mean; median 2.5 / 2.5 / 2.3) at 1.5 / 1.0 / 0.7 px,
    # 0.7 closer on 8 and further on none; chosen there, then run on the rest (docs/pipeline.md)
    fine_loss_scale_px: float = 0.7
    bootstrap: int = 30  # cluster-bootstrap samples of the final solve for the uncertainty
    # 1-sigma = this factor x the bootstrap spread (frames and links in quadrature): the bootstrap
    # keeps the matches fixed, so it sees noise but not wrong matches or mesh-vs-robot differences.
    # 5 covers the true translation error in 64 % of the 16 tuning episodes (seeds 6001 / 6002;
    # the ratio error / spread there has median 4.7)
    sigma_scale: float = 5.0
    min_edge_share: float = 0.5  # below this share of the outline on edges the result is doubtful
    # The episode alignment is kept only when at least as much of its outline lies on edges as at
    # its start, counting edges within this radius (px) of the outline: the final search radius
    # (search_end_px) would be too lenient, since in a textured scene a pose a few pixels off
    # finds an edge within 3 px about as often as the right one (tune_ep/1 with model v14: 0.928
    # against 0.925 at 3 px, 0.807 against 0.897 at 1 px, the pose 88 mm off against 2.2 mm).
    # Both shares at the start are taken before the rounds (afterwards the cached outlines are the
    # result's, and the start would need new renders).
    keep_within_px: float = 1.0
    # Several starts (`choose_start`): the keypoint estimate with its translation scaled by these
    # factors (depth is the weakest direction of a PnP on a small robot), each aligned briefly.
    # Empty: the keypoint estimate only.
    start_depth_scales: tuple[float, ...] = (0.7, 0.8, 0.9, 1.1, 1.25, 1.4)
    # ... and the keypoint estimate turned by these angles (deg, each with both signs) about the
    # camera's x and y axes through the robot's centre: what a PnP on biased detections of a
    # distant robot confuses with a shift (a turn across the viewing ray; bas-relief ambiguity),
    # and what the outline alignment, a local search, does not undo from much more than a few
    # degrees. Empty: no turned starts.
    start_rotations_deg: tuple[float, ...] = (4.0, 8.0)
    # when another start wins, turn on from it (the same turns) up to this many times while that
    # gains edges by the margin below
    start_climb_steps: int = 2
    start_rounds: int = 6
    start_frames: int = 10
    # another start replaces the keypoint estimate only with this much more of its outline on
    # edges (share) ... and no more than this much less keypoint agreement (share of inliers):
    # in clutter a wrong pose finds edges too, but it does not also explain the detections
    start_min_edge_gain: float = 0.02
    start_max_agreement_loss: float = 0.03
    # the edge shares the starts are compared by count edges within this radius (px) of the
    # outline, as the keep rule does (`keep_within_px`); None: within the final search radius
    start_judge_within_px: float | None = 1.0
    # An outline with at least this share of its samples on edges within `keep_within_px`, over at
    # least `trusted_min_frames` configurations, is trusted over the detections: a start that
    # reaches it needs no keypoint agreement to win, and an episode alignment that ends there is
    # not dropped for contradicting the keypoints (`CalibrationConfig.outline_trusted_edge_share`).
    # Over the briefly aligned starts of 48 episodes with at least 3 configurations (panda_1 and 6
    # windows of it, 31 synthetic tuning and held-out episodes, 10 of `bench pose`; 720 starts)
    # none of the 273 ending more than 100 mm off reached 0.88, and 91 of the 366 ending within
    # 20 mm reached 0.95 (`bench/start_shares.py`; docs/pipeline.md, short recordings). Above 1: never.
    trusted_edge_share: float = 0.95
    trusted_min_frames: int = 3
    # the full alignment from a winner other than the keypoint estimate starts from its briefly
    # aligned pose, with the search radius starting here instead of at search_start_px
    start_search_px: float = 6.0
    # ... and when the keypoint estimate wins, its brief alignment (where it saw fewer
    # configurations than the episode has) is refined so too, beside the full alignment from
    # the estimate itself (search radius from search_start_px), and wins
    # unless that one reprojects more than start_max_agreement_loss more of the detections
    # (both kept only with no fewer edges than the estimate); False: from the estimate only
    keypoint_start_from_brief: bool = True
    # Single frames (`align_frames`): one configuration's outline alone does not hold a pose
    # against clutter, so each frame's pose is fitted to its outline and its keypoints together,
    # in frame_rounds rounds with the search radius shrinking from frame_search_start_px; each
    # keypoint's reprojection counts frame_keypoint_weight times an outline point, its soft-L1
    # scale is frame_keypoint_scale_px. A wider first search (15 px) did better on synthetic
    # tuning episodes and worse on real clutter (docs/pipeline.md, single frames). The fitted pose is kept
    # only with at least frame_min_edge_gain more of its outline on edges than the PnP pose's
    frame_rounds: int = 8
    frame_search_start_px: float = 8.0
    frame_keypoint_weight: float = 1.0
    frame_keypoint_scale_px: float = 3.0
    frame_min_edge_gain: float = 0.02
    # the last frame_fine_rounds of those rounds measure the outline's distances with
    # fine_loss_scale_px instead of loss_scale_px, as the episode alignment's last rounds do
    # (single-frame AUC on panda_1 53.6 -> 55.3, on the 16 tuning episodes 55.7 -> 56.7; docs/pipeline.md)
    frame_fine_rounds: int = 3
    # a frame's fit is kept, and its candidates compared, by the share of the outline with an edge
    # within this radius (px), as the episode alignment's keep rule and start choice count
    # (`keep_within_px`, `start_judge_within_px`): within the final search radius (3 px) a PnP
    # pose a pixel or two off already has most of its outline "on edges", so a fit that brings it
    # onto them gains too little to be kept. None: within the final search radius. The frame's
    # verdict still reads the share within the final radius (its thresholds were chosen on it).
    # Single-frame AUC: 16 tuning episodes 56.7 -> 61.5, 16 held-out 48.0 -> 52.7, panda_1
    # 55.3 -> 55.7 (docs/pipeline.md, single frames)
    frame_judge_within_px: float | None = 1.0
    # the last frame_supersample_rounds of a frame's rounds take its outline from renders
    # `render_supersample` times finer than the image, as the episode alignment's last rounds do
    # (`supersample_rounds`). Off: 3 rounds raised single-frame AUC on synthetic episodes (16
    # tuning 61.5 -> 62.4, 16 held-out 52.7 -> 54.6, `bench pose` full views 78.2 -> 80.0) and
    # lowered it on real footage (panda_1 55.7 -> 55.3, its windows 56.1 -> 55.7; error budget):
    # the synthetic episodes are rendered with the meshes the outline uses, the real robot is not
    frame_supersample_rounds: int = 0
    # A frame whose best fit has less than this share of its outline on edges within
    # frame_judge_within_px is also fitted from each candidate moved to the episode alignment's
    # starts (its translation scaled by start_depth_scales, turned by start_rotations_deg about the
    # camera's x and y axes through the robot's centre), and the fit with the highest judged share
    # wins. A fit can only reach what lies near its start (from the reference pose a frame's fit
    # holds the pose, from 50 mm away it often does not: bench/frame_basins.py). 0: never.
    frame_wide_starts_below: float = 0.0
    # ... and a fit from a moved start replaces the frame's fit only with at least this much more
    # of its outline on edges within frame_judge_within_px: in real clutter a pose a few
    # centimetres off finds almost as many edges (panda_1's frames 178-183: 0.87 against 0.84)
    frame_wide_starts_min_gain: float = 0.05
    # Frames in time order (a fixed camera, or one that moves little from frame to frame): each
    # frame is also fitted from the pose returned for the frame before it, with the keypoints of
    # the frame's best candidate, and that fit wins with frame_track_min_gain more of the judged
    # share, or with at least frame_track_hold_share of it where the frame's own fit puts the
    # robot's centre more than frame_track_jump_m from where the tracked fit puts it (the tracked
    # pose still fits this frame's outline, while a far pose's small outline can find edges
    # everywhere in a close-up). A frame without a PnP pose gets the tracked fit, on its outline
    # alone, where at least frame_track_alone_edge_share of that lies on edges within the final
    # search radius (the share the frame's verdict reads; 0.6 is where it turns doubtful). False:
    # frames independent of each other.
    frame_track: bool = False
    frame_track_min_gain: float = 0.02
    frame_track_hold_share: float = 0.95
    frame_track_jump_m: float = 0.1
    frame_track_alone_edge_share: float = 0.6
    # ... and the tracked fit is skipped where the frame before's pose puts every keypoint of the
    # frame within this many px (times the pixel scale) of where the frame's own best fit puts it:
    # that fit would start where the frame's own fit ended (a robot standing still). 0: never skipped.
    frame_track_skip_within_px: float = 0.5
    # ... and, after the pass forward in time, a pass back: each frame is also fitted from the pose
    # now returned for the frame after it, under the same rules, so that where the track catches
    # on it carries that pose to the frames before as well as after (a forward pass alone leaves
    # the frames before that point with their own fits)
    frame_track_backward: bool = False
    # A configuration is rendered again only when the pose has moved its last outline by more
    # than this (px, the largest displacement of the outline points; 0.5 chosen against 0 and 1 on
    # panda_1 and the tuning and held-out synthetic episodes, docs/pipeline.md): for smaller moves the same
    # surface points still form the outline, so they are re-projected instead (the contour moves
    # over the surface only to second order). 0: render in every round.
    rerender_px: float = 0.5
    # every pixel setting above is multiplied by this; None: the image width / REFERENCE_WIDTH_PX.
    # For a robot the network saw on crops, the crops' width / REFERENCE_WIDTH_PX (calibrate)
    pixel_scale: float | None = None
    # a view wider than this (px: the image, or the crops by pixel_scale) is aligned on images
    # downscaled to it, and the pixel settings with them: rendering outlines of a 1280x960 image
    # took 195 s for panda_1's batch outline, while 640 px gave the same accuracy (docs/benchmarks.md); 0: never
    max_view_width_px: float = 640.0

    def trusts(self, share: float, configurations: int) -> bool:
        """Whether an outline with `share` of its samples on edges near it (within the keep or
        judge radius) over `configurations` joint configurations is trusted over the detections."""
        return configurations >= self.trusted_min_frames and share >= self.trusted_edge_share


def distinct_configurations(joints: np.ndarray, tol_rad: float = 1e-3) -> list[list[int]]:
    """Frames grouped by joint configuration `joints (T, J)` (rad): a group holds frames whose
    joints all lie within `tol_rad` of the group's first frame. Groups in order of first frame."""
    groups: list[list[int]] = []
    firsts: list[np.ndarray] = []
    for i, q in enumerate(np.asarray(joints, dtype=np.float64)):
        for g, q0 in zip(groups, firsts):
            if np.abs(q - q0).max() < tol_rad:
                g.append(i)
                break
        else:
            groups.append([i])
            firsts.append(q)
    return groups


def representative_frames(joints: np.ndarray, max_frames: int) -> list[int]:
    """One frame per distinct configuration (the middle one of its group), at most `max_frames`
    of them, spread evenly over the episode."""
    reps = [g[len(g) // 2] for g in distinct_configurations(joints)]
    if len(reps) > max_frames:
        reps = [reps[int(k)] for k in np.linspace(0, len(reps) - 1, max_frames).round()]
    return reps


def image_gradient(rgb: np.ndarray, blur_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Grey-level gradient `(gx, gy)`, each `(H, W)` float32 in grey levels per pixel."""
    grey = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY).astype(np.float32)
    if blur_px > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur_px)
    return cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3) / 8.0


def outline_samples(seg: np.ndarray, depth: np.ndarray, intr: Intrinsics, T_cam_base: np.ndarray, step_px: float, skip_links: set[int], border_px: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points on the robot's outer outline in a rendered view.

    `seg (H, W)` link indices (< 0: not robot) and `depth (H, W)` m of a render at `T_cam_base`.
    Returns base-frame points `(N, 3)` m (back-projected from the outline pixels), the outward
    image normals `(N, 2)` (unit) there and the link index `(N,)` of each. Outline pixels within
    `border_px` of the image border, and pixels of `skip_links`, are left out.
    """
    mask = (seg >= 0).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    step = max(1, int(round(step_px)))
    pts = [c[::step, 0, :] for c in contours if len(c) >= 4 * step]
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0, int)
    p = np.concatenate(pts)
    u, v = p[:, 0], p[:, 1]
    soft = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 2.0)
    gy, gx = np.gradient(soft)
    n = -np.stack([gx[v, u], gy[v, u]], 1)
    norm = np.linalg.norm(n, axis=1)
    h, w = seg.shape
    b = int(border_px)
    keep = (norm > 1e-4) & np.isfinite(depth[v, u]) & (u >= b) & (v >= b) & (u < w - b) & (v < h - b)
    if skip_links:
        keep &= ~np.isin(seg[v, u], sorted(skip_links))
    u, v, n, z = u[keep], v[keep], n[keep] / norm[keep, None], depth[v[keep], u[keep]]
    cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
    return (cam - T_cam_base[:3, 3]) @ T_cam_base[:3, :3], n, seg[v, u].astype(int)


def nearest_edges(gradient: tuple[np.ndarray, np.ndarray], uv: np.ndarray, normals: np.ndarray, radius_px: float, min_edge: float) -> tuple[np.ndarray, np.ndarray]:
    """For each point `uv (N, 2)`, the strongest edge along its normal `(N, 2)` within
    `radius_px`: the signed offset `(N,)` px along the normal and whether an edge at least
    `min_edge` strong was found `(N,)`. Edge strength is the gradient across the normal,
    tapered by a Gaussian of width `radius_px` so that of two equal edges the nearer wins; the
    offset is refined between the 0.5 px samples by a parabola through the peak."""
    s = np.arange(-radius_px, radius_px + 1e-9, 0.5, dtype=np.float32)
    line = uv[:, None, :].astype(np.float32) + s[None, :, None] * normals[:, None, :].astype(np.float32)
    mx = cv2.remap(gradient[0], line[..., 0], line[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    my = cv2.remap(gradient[1], line[..., 0], line[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    strength = np.abs(mx * normals[:, None, 0] + my * normals[:, None, 1])
    rows = np.arange(len(uv))
    best = np.argmax(strength * np.exp(-0.5 * (s / radius_px) ** 2)[None], axis=1)
    found = strength[rows, best] >= min_edge
    # sub-sample position of the peak: a parabola through the strongest sample and its neighbours
    inner = np.clip(best, 1, len(s) - 2)
    a, b, c = strength[rows, inner - 1], strength[rows, inner], strength[rows, inner + 1]
    curvature = a - 2 * b + c
    shift = np.where((best == inner) & (curvature < -1e-6), 0.5 * (a - c) / np.where(curvature < -1e-6, curvature, -1.0), 0.0)
    return s[best].astype(np.float64) + 0.5 * np.clip(shift, -0.5, 0.5), found


def _largest_shift_px(T_a: np.ndarray, T_b: np.ndarray, K: np.ndarray, points: np.ndarray) -> float:
    """The largest distance (px) between the projections of `points (N, 3)` (base frame, m, N >= 1)
    under poses `T_a` and `T_b (4, 4)` and `K (3, 3)` (pinhole)."""
    return float(np.max(np.linalg.norm(project_with_depth(T_a, K, points)[0] - project_with_depth(T_b, K, points)[0], axis=-1)))


def _apply(x: np.ndarray, T: np.ndarray) -> np.ndarray:
    """A small camera-frame correction `x = (rotation vector, translation m)` applied to `T`."""
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    out = np.eye(4)
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ T[:3, 3] + x[3:]
    return out


@dataclass
class _Matches:
    """One round's correspondences: outline points `(N, 3)` base frame, normals `(N, 2)`, edge
    targets `(N, 2)` px, the frame `(N,)` (position in the frame list) and the link `(N,)` each
    comes from."""

    points: np.ndarray
    normals: np.ndarray
    targets: np.ndarray
    frame: np.ndarray
    link: np.ndarray


def _solve(T: np.ndarray, m: _Matches, K: np.ndarray, scale_px: float, weights: np.ndarray | None = None) -> np.ndarray:
    """The pose, from `T`, that minimises the robust normal distances of `m` (weighted per point)."""
    sw = np.ones(len(m.points)) if weights is None else np.sqrt(weights)

    def residual(x):
        uv, _ = project_with_depth(_apply(x, T), K, m.points)
        return sw * ((uv - m.targets) * m.normals).sum(1)

    return _apply(least_squares(residual, np.zeros(6), loss="soft_l1", f_scale=scale_px, x_scale=np.array([0.01, 0.01, 0.01, 0.01, 0.01, 0.01])).x, T)


def _solve_with_keypoints(T: np.ndarray, m: _Matches, K: np.ndarray, scale_px: float, points: np.ndarray, uv: np.ndarray, keypoint_scale_px: float, keypoint_weight: float) -> np.ndarray:
    """The pose, from `T`, that minimises the robust normal distances of `m` together with the
    robust reprojection errors of the keypoints `points (N, 3)` (base frame, m) against their
    detections `uv (N, 2)` px; each residual is divided by its soft-L1 scale."""
    kw = np.sqrt(keypoint_weight) / keypoint_scale_px

    def residual(x):
        Tx = _apply(x, T)
        outline_uv, _ = project_with_depth(Tx, K, m.points)
        keypoint_uv, _ = project_with_depth(Tx, K, points)
        return np.concatenate([((outline_uv - m.targets) * m.normals).sum(1) / scale_px, kw * (keypoint_uv - uv).ravel()])

    return _apply(least_squares(residual, np.zeros(6), loss="soft_l1", f_scale=1.0, x_scale=np.full(6, 0.01)).x, T)


class OutlineAligner:
    """Renders the robot and matches its outline with image edges; one per robot (owns a renderer)."""

    def __init__(self, robot: Robot, cfg: OutlineConfig | None = None):
        if robot.urdf.source_path is None:
            raise InputError(f"outline alignment renders the robot's meshes; robot '{robot.name}' has no URDF file (calibrate with --no-outline)")
        from ctrnetx.render.synthetic import RenderSettings, SyntheticRenderer

        self.robot = robot
        self.cfg = cfg or OutlineConfig()
        self.renderer = SyntheticRenderer(robot, robot.urdf.source_path, RenderSettings(max_faces_per_mesh=self.cfg.mesh_faces), num_props=0)
        self.skip = {robot.link_index(ln) for ln in robot.tool_links} if self.cfg.ignore_tool else set()
        # per configuration (joints and sampling as bytes): the pose it was last rendered at and
        # that render's outline samples (points, normals, links)
        self._outlines: dict[bytes, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self.renders = 0  # renders so far (outline samples re-projected instead are not counted)

    def close(self) -> None:
        self.renderer.close()

    def pixel_scale(self, intr: Intrinsics) -> float:
        """The factor on the config's pixel settings for images of `intr`."""
        return self.cfg.pixel_scale if self.cfg.pixel_scale is not None else intr.width / REFERENCE_WIDTH_PX

    def outline(self, T: np.ndarray, q: np.ndarray, intr: Intrinsics, step_px: float, supersample: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Outline samples (points `(N, 3)` base frame, normals `(N, 2)`, links `(N,)`; see
        `outline_samples`) of configuration `q (J,)` seen from `T`, rendered `supersample` times
        finer than `intr`: from a new render, or from the last one when `T` moves its outline
        points by at most `rerender_px`."""
        key = np.asarray(q, dtype=np.float64).tobytes() + np.array([step_px, intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, supersample]).tobytes()
        last = self._outlines.get(key)
        if last is not None:
            T_last, X, n, link = last
            if not len(X):
                moved = 0.0 if np.allclose(T, T_last) else np.inf
            else:
                moved = _largest_shift_px(T, T_last, intr.K, X)
            if moved <= self.cfg.rerender_px * self.pixel_scale(intr):
                return X, n, link
        ss = max(1, int(supersample))
        fine = intr.scaled(ss) if ss > 1 else intr
        self.renderer.set_joints(q)
        view = self.renderer.render(fine, T, rgb=False)
        self.renders += 1
        X, n, link = outline_samples(view.seg, view.depth, fine, T, step_px * ss, self.skip, border_px=3 * ss)
        self._outlines[key] = (T.copy(), X, n, link)
        return X, n, link

    def _matches(self, T: np.ndarray, joints: np.ndarray, gradients: list, intr: Intrinsics, radius_px: float, step_px: float, min_edge: float, supersample: int = 1) -> tuple[_Matches, int]:
        """Outline samples of every frame at `T` (rendered `supersample` times finer than `intr`)
        and their edges; also the number of samples."""
        pts, nrm, tgt, frm, lnk = [], [], [], [], []
        total = 0
        for k, (q, grad) in enumerate(zip(joints, gradients)):
            X, n, link = self.outline(T, q, intr, step_px, supersample)
            if not len(X):
                continue
            total += len(X)
            uv, _ = project_with_depth(T, intr.K, X)
            offset, found = nearest_edges(grad, uv, n, radius_px, min_edge)
            pts.append(X[found])
            nrm.append(n[found])
            # outline pixels are the robot's outermost pixels: their centres lie half a pixel
            # (of the render) inside the boundary the image edge marks
            tgt.append(uv[found] + (offset[found, None] - OUTLINE_INSET_PX / max(1, int(supersample))) * n[found])
            frm.append(np.full(int(found.sum()), k))
            lnk.append(link[found])
        if not pts:
            return _Matches(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), np.zeros(0, int)), 0
        return _Matches(*(np.concatenate(a) for a in (pts, nrm, tgt, frm, lnk))), total

    def edge_share(self, T: np.ndarray, joints: np.ndarray, gradients: list, intr: Intrinsics, within_px: float) -> float:
        """Share of the outline samples at `T` that have an edge within `within_px` along the normal."""
        s = self.pixel_scale(intr)
        m, total = self._matches(T, joints, gradients, intr, within_px, self.cfg.sample_step_px * s, self.cfg.min_edge)
        return len(m.points) / total if total else 0.0

    def align(self, T0: np.ndarray, joints: np.ndarray, images: list[np.ndarray], intr: Intrinsics, rounds: int | None = None, uncertainty: bool = True, search_start_px: float | None = None, require_gain: bool = True, fine: bool = True, share_within_px: float | None = None, gain_over: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
        """Refine `T0 (4, 4)` on frames `images` (RGB `(H, W, 3)`, pinhole: undistorted) with
        joints `(F, J)`, in `rounds` rounds with the search radius shrinking from `search_start_px`
        (defaults: the config's); with `fine`, the last `supersample_rounds` on finer renders
        (`render_supersample`) and with the soft-L1 scale `fine_loss_scale_px`. Returns the pose and a record:
        frames, outline samples and how many found an edge, the share of samples on an edge before
        / after, the frame- and link-bootstrap 1-sigma (when `uncertainty`), whether the result
        was kept (with `require_gain` the share of samples with an edge within `keep_within_px`
        must not drop, and the record has it before / after; else only enough edges are needed),
        with `share_within_px` (px at 320 px width) also the share after with an edge that near
        (`edge_share_within_px_after`), seconds. With `gain_over (4, 4)`, the shares before (and
        the keep rule's) are that pose's instead of `T0`'s, and the pose returned when the
        result is not kept."""
        t0 = time.perf_counter()
        c = self.cfg
        rounds = c.rounds if rounds is None else rounds
        start_px = c.search_start_px if search_start_px is None else search_start_px
        s = self.pixel_scale(intr)
        grads = [image_gradient(img, c.image_blur_px * s) for img in images]
        final_px = c.search_end_px * s
        T_ref = T0 if gain_over is None else gain_over
        before = self.edge_share(T_ref, joints, grads, intr, final_px) if require_gain or uncertainty else float("nan")
        keep_px = c.keep_within_px * s
        tight_before = self.edge_share(T_ref, joints, grads, intr, keep_px) if require_gain else float("nan")
        T = T0.copy()
        m = None
        fine_from = rounds - min(rounds, max(0, c.supersample_rounds)) if fine else rounds
        loss_px = c.loss_scale_px * s
        for k in range(rounds):
            radius = (start_px + (c.search_end_px - start_px) * k / max(1, rounds - 1)) * s
            ss = c.render_supersample if k >= fine_from else 1
            m, _ = self._matches(T, joints, grads, intr, radius, c.sample_step_px * s, c.min_edge, ss)
            if len(m.points) < 12:
                break
            loss_px = (c.fine_loss_scale_px if k >= fine_from else c.loss_scale_px) * s
            T = _solve(T, m, intr.K, loss_px)
        after = self.edge_share(T, joints, grads, intr, final_px)
        record = {"frames": len(images), "edge_share_before": round(before, 4), "edge_share_after": round(after, 4), "points": int(len(m.points)) if m is not None else 0}
        gained = True
        if require_gain:
            tight_after = self.edge_share(T, joints, grads, intr, keep_px)
            record["edge_share_within_keep_px_before"], record["edge_share_within_keep_px_after"] = round(tight_before, 4), round(tight_after, 4)
            gained = tight_after >= tight_before
        elif uncertainty:  # a full alignment without the keep rule: its share at the keep radius still says how well it fits
            record["edge_share_within_keep_px_after"] = round(self.edge_share(T, joints, grads, intr, keep_px), 4)
        if share_within_px is not None:
            record["edge_share_within_px_after"] = round(self.edge_share(T, joints, grads, intr, share_within_px * s), 4)
        kept = m is not None and len(m.points) >= 12 and gained
        record["kept"] = bool(kept)
        if kept and uncertainty:
            record.update(self._bootstrap(T, m, intr.K, loss_px))  # resampling the last round's solve
            for unit in ("translation_m", "rotation_deg"):
                spread = [record[k] for k in (f"frame_bootstrap_std_{unit}", f"link_bootstrap_std_{unit}") if k in record]
                if spread:
                    record[f"sigma_{unit}"] = float(c.sigma_scale * np.sqrt(np.sum(np.square(spread))))
        record["seconds"] = round(time.perf_counter() - t0, 2)
        return (T if kept else T_ref), record

    def align_frame(self, T0: np.ndarray, q: np.ndarray, image: np.ndarray, intr: Intrinsics, points: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, dict]:
        """Refine one frame's pose `T0 (4, 4)` on its outline and its keypoints together.

        `q (J,)` joints, `image (H, W, 3)` RGB (pinhole: undistorted), `points (N, 3)` the
        keypoints (base frame, m) the frame's PnP used and their detections `uv (N, 2)` px.
        The last `frame_fine_rounds` rounds use the soft-L1 scale `fine_loss_scale_px`, the last
        `frame_supersample_rounds` renders `render_supersample` times finer than the image.
        Returns the pose and a record: the share of the outline on edges within the final search
        radius at `T0` and after (`edge_share_*`), the same within `frame_judge_within_px`
        (`judged_share_*`), and whether the fit was kept (at least `frame_min_edge_gain` more of
        the judged share; else, or when fewer than 12 outline points find an edge, `T0` itself is
        returned)."""
        c = self.cfg
        s = self.pixel_scale(intr)
        grad = [image_gradient(image, c.image_blur_px * s)]
        final_px = c.search_end_px * s
        judge_px = None if c.frame_judge_within_px is None else c.frame_judge_within_px * s

        def shares(T: np.ndarray) -> tuple[float, float]:
            at_final = self.edge_share(T, q[None], grad, intr, final_px)
            return at_final, (at_final if judge_px is None else self.edge_share(T, q[None], grad, intr, judge_px))

        before, judged_before = shares(T0)
        T = T0.copy()
        fitted = False
        for k in range(c.frame_rounds):
            radius = (c.frame_search_start_px + (c.search_end_px - c.frame_search_start_px) * k / max(1, c.frame_rounds - 1)) * s
            ss = c.render_supersample if k >= c.frame_rounds - c.frame_supersample_rounds else 1
            m, _ = self._matches(T, q[None], grad, intr, radius, c.sample_step_px * s, c.min_edge, ss)
            if len(m.points) < 12:
                break
            loss_px = (c.fine_loss_scale_px if k >= c.frame_rounds - c.frame_fine_rounds else c.loss_scale_px) * s
            T = _solve_with_keypoints(T, m, intr.K, loss_px, points, uv, c.frame_keypoint_scale_px * s, c.frame_keypoint_weight)
            fitted = True
        after, judged_after = shares(T) if fitted else (before, judged_before)
        kept = fitted and judged_after >= judged_before + c.frame_min_edge_gain
        return (T if kept else T0), {"edge_share_before": before, "edge_share_after": after, "judged_share_before": judged_before, "judged_share_after": judged_after, "kept": kept}

    def _bootstrap(self, T: np.ndarray, m: _Matches, K: np.ndarray, scale_px: float) -> dict:
        """Spread (translation m, rotation deg) of the last solve when its correspondences are
        resampled in clusters: by frame, and by link (errors a link's outline shares over the
        episode, e.g. its mesh differing from the real part, move all its samples together)."""
        out = {}
        for name, member in (("frame", m.frame), ("link", m.link)):
            ids, member = np.unique(member, return_inverse=True)
            if self.cfg.bootstrap <= 0 or len(ids) < 3:
                continue
            rng = np.random.default_rng(0)
            ts, rs = [], []
            for _ in range(self.cfg.bootstrap):
                counts = np.bincount(rng.integers(0, len(ids), len(ids)), minlength=len(ids))
                Tb = _solve(T, m, K, scale_px, counts[member].astype(np.float64) + 1e-9)
                ts.append(Tb[:3, 3])
                rs.append(Rotation.from_matrix(Tb[:3, :3] @ T[:3, :3].T).as_rotvec())
            out[f"{name}_bootstrap_std_translation_m"] = float(np.sqrt(np.trace(np.cov(np.array(ts).T))))
            out[f"{name}_bootstrap_std_rotation_deg"] = float(np.degrees(np.sqrt(np.trace(np.cov(np.array(rs).T)))))
        return out


def episode_frames(episode: Episode, frames: list[int], size: tuple[int, int] | None = None) -> list[np.ndarray]:
    """The RGB images of `frames`, undistorted when the episode has lens distortion, resized to
    `size` (w, h) when given."""
    images = []
    dist = episode.distortion
    for i in frames:
        img = read_image(episode.image_path(i))
        if dist is not None and np.any(dist != 0):
            img = cv2.undistort(img, episode.intrinsics.K, dist)
        if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
            img = cv2.resize(img, tuple(size), interpolation=cv2.INTER_AREA)
        images.append(img)
    return images


def working_view(intr: Intrinsics, cfg: OutlineConfig) -> tuple[Intrinsics, OutlineConfig]:
    """The intrinsics and config the alignment works at: the image's, or, where its view (the
    image, or the crops `cfg.pixel_scale` stands for) is wider than `cfg.max_view_width_px`, those
    of the image downscaled to that width, with the pixel settings scaled along."""
    view_w = cfg.pixel_scale * REFERENCE_WIDTH_PX if cfg.pixel_scale is not None else float(intr.width)
    if cfg.max_view_width_px <= 0 or view_w <= cfg.max_view_width_px:
        return intr, cfg
    s = cfg.max_view_width_px / view_w
    work = intr.resized(max(1, round(intr.width * s)), max(1, round(intr.height * s)))
    return work, replace(cfg, pixel_scale=view_w * (work.width / intr.width) / REFERENCE_WIDTH_PX)


def robot_centre(robot: Robot, joints: np.ndarray) -> np.ndarray:
    """Mean position `(3,)` (base frame, m) of the robot's link origins over configurations `joints (F, J)`."""
    import torch

    T = robot.forward_kinematics(torch.as_tensor(np.asarray(joints), dtype=torch.float64)).numpy()  # (F, L, 4, 4)
    return T[..., :3, 3].reshape(-1, 3).mean(0)


def start_poses(T0: np.ndarray, centre_base: np.ndarray, depth_scales, rotations_deg) -> list[tuple[dict, np.ndarray]]:
    """Starts for the alignment (`choose_start`): `T0 (4, 4)` itself, its translation scaled by
    each of `depth_scales`, and it turned by each of `rotations_deg` (both signs) about the
    camera's x and y axes through the robot's centre `centre_base (3,)` (base frame). Each start
    is `(description, pose)`; the description names it and gives the change."""
    out = [({"start": "keypoints", "depth_scale": 1.0}, T0.copy())]
    for f in depth_scales:
        T = T0.copy()
        T[:3, 3] *= f
        out.append(({"start": f"depth x{f:g}", "depth_scale": f}, T))
    c = T0[:3, :3] @ centre_base + T0[:3, 3]  # the robot's centre in the camera frame
    for a in rotations_deg:
        for axis, name in ((0, "x"), (1, "y")):
            for sign in (1.0, -1.0):
                R = Rotation.from_rotvec(np.radians(sign * a) * np.eye(3)[axis]).as_matrix()
                T = T0.copy()
                T[:3, :3] = R @ T0[:3, :3]
                T[:3, 3] = R @ (T0[:3, 3] - c) + c
                out.append(({"start": f"turned {sign * a:+g} deg about camera {name}", "rotation_deg": sign * a, "axis": name}, T))
    return out


def choose_start(aligner: OutlineAligner, T0: np.ndarray, joints: np.ndarray, images: list[np.ndarray], intr: Intrinsics, keypoint_agreement: Callable[[np.ndarray], float], extra_starts: list[tuple[dict, np.ndarray]] = ()) -> tuple[list[dict], np.ndarray]:
    """Where to start the alignment: the keypoint estimate `T0 (4, 4)` or, when it is clearly
    worse, one of its variants (`start_poses`: scaled in depth by `OutlineConfig.start_depth_scales`,
    turned by `start_rotations_deg`).

    Each start is aligned briefly (`start_rounds`) on `images` / `joints (F, J)` (a few
    configurations). A start other than `T0` wins only when its outline lies on edges clearly
    more often than `T0`'s (`start_min_edge_gain`; edges within `start_judge_within_px` of the
    outline, recorded as `edge_share_within_judge_px`) while it explains the detections about as
    well (`keypoint_agreement(T)`: share of the selected detections it reprojects near, at most
    `start_max_agreement_loss` less) or its share reaches `trusted_edge_share` over at least
    `trusted_min_frames` configurations, or it is an extra start marked `judged_by_edges` (a
    photograph's own fit, which weighs the detections itself); among those, the highest share wins. When the keypoint
    estimate's share is within that margin of 1, no other start can win and the others are
    skipped (their records say so). When another start wins, the turns are tried again from its
    briefly aligned pose, up to `start_climb_steps` times, while one gains `start_min_edge_gain`
    over the current winner (with the same agreement rule); those records are named
    "WINNER, then TURN". Returns one
    record per start (the keypoint estimate first; `chosen` marks the winner) and the winner's
    briefly aligned pose (when the keypoint estimate wins, its full alignment starts from `T0`
    and, with `keypoint_start_from_brief`, from this pose too: `align_outline`)."""
    c = aligner.cfg
    centre = robot_centre(aligner.robot, joints)

    def scored(desc: dict, T: np.ndarray) -> tuple[dict, np.ndarray]:
        """The start `T` aligned briefly, and its record."""
        Ta, rec = aligner.align(T, joints, images, intr, rounds=c.start_rounds, uncertainty=False, require_gain=False, fine=False, share_within_px=c.start_judge_within_px)
        r = {**desc, "edge_share": rec["edge_share_after"], "keypoint_agreement": round(float(keypoint_agreement(Ta)), 4), "chosen": False}
        if c.start_judge_within_px is not None:
            r["edge_share_within_judge_px"] = rec["edge_share_within_px_after"]
        return r, Ta

    judge = "edge_share" if c.start_judge_within_px is None else "edge_share_within_judge_px"

    def beats(r: dict, top: dict) -> bool:
        """More of the outline on edges than `top` by the margin, and the detections explained
        about as well as by the keypoint estimate (unless trusted or `judged_by_edges`)."""
        agrees = r["keypoint_agreement"] >= records[0]["keypoint_agreement"] - c.start_max_agreement_loss
        trusted = c.start_judge_within_px is not None and c.trusts(r[judge], len(joints))
        return r[judge] >= top[judge] + c.start_min_edge_gain and (agrees or trusted or bool(r.get("judged_by_edges")))

    records, poses = [], []
    for desc, T in start_poses(T0, centre, c.start_depth_scales, c.start_rotations_deg) + list(extra_starts):
        if records and records[0][judge] + c.start_min_edge_gain > 1.0:
            # no other start can beat the keypoint estimate by the margin: a share is at most 1
            records.append({**desc, "skipped": "the keypoint estimate's outline already lies on edges", "chosen": False})
            poses.append(None)
            continue
        r, Ta = scored(desc, T)
        records.append(r)
        poses.append(Ta)
    eligible = [k for k, r in enumerate(records[1:], 1) if "skipped" not in r and beats(r, records[0])]
    best = max(eligible, key=lambda k: records[k][judge]) if eligible else 0
    for _ in range(c.start_climb_steps if best and c.start_rotations_deg else 0):
        # another start won: turn on from it while that still gains edges (a local search over
        # the same turns, each judged against the keypoint estimate's agreement as above)
        top = records[best]
        first = len(records)
        for desc, T in start_poses(poses[best], centre, (), c.start_rotations_deg)[1:]:
            r, Ta = scored({**desc, "start": f"{top['start']}, then {desc['start']}"}, T)
            records.append(r)
            poses.append(Ta)
        ok = [k for k in range(first, len(records)) if beats(records[k], top)]
        if not ok:
            break
        best = max(ok, key=lambda k: records[k][judge])
    records[best]["chosen"] = True
    return records, poses[best]


def align_outline(episode: Episode, robot: Robot, T0: np.ndarray, cfg: OutlineConfig | None = None, keypoint_agreement: Callable[[np.ndarray], float] | None = None, extra_starts: list[tuple[dict, np.ndarray]] = ()) -> tuple[np.ndarray, dict]:
    """Refine the episode pose `T0 (4, 4)` on its distinct configurations (see module doc).

    With `keypoint_agreement` (pose -> share of the selected detections it reprojects near) and
    `cfg.start_depth_scales`, the start is chosen first (`choose_start`); the record then lists
    the starts under "starts", and says where the full alignment started
    ("full_alignment_from"; with both of a winning keypoint estimate's, their agreements under
    "full_alignment_agreement")."""
    cfg = cfg or OutlineConfig()
    t0 = time.perf_counter()
    frames = representative_frames(episode.joints, cfg.max_frames)
    intr, cfg = working_view(episode.intrinsics, cfg)
    size = None if intr is episode.intrinsics else (intr.width, intr.height)  # images as they are, or downscaled
    aligner = OutlineAligner(robot, cfg)
    try:
        starts = None
        other_start = False
        if keypoint_agreement is not None and (cfg.start_depth_scales or cfg.start_rotations_deg):
            few = representative_frames(episode.joints, cfg.start_frames)
            starts, T_start = choose_start(aligner, T0, episode.joints[few], episode_frames(episode, few, size), intr, keypoint_agreement, extra_starts)
            other_start = not starts[0]["chosen"]
        images = episode_frames(episode, frames, size)
        if other_start:
            # the winner was already aligned briefly: refine it on all configurations, in a
            # narrower search
            T, record = aligner.align(T_start, episode.joints[frames], images, intr, search_start_px=cfg.start_search_px, require_gain=False)
        if not other_start or not record["kept"]:
            if other_start:
                # too few edges near the chosen start over all configurations: the keypoint estimate's turn
                for r in starts:
                    r["chosen"] = r is starts[0]
            T, record = aligner.align(T0, episode.joints[frames], images, intr)
            record["full_alignment_from"] = "keypoint estimate"
            if starts is not None and not other_start and cfg.keypoint_start_from_brief and len(few) < len(frames):
                # the keypoint estimate won and was aligned briefly too, on fewer configurations:
                # refine that as well, in the narrower search, and keep it unless the alignment
                # from the estimate itself explains clearly more of the detections (a wider search
                # on many configurations can stop short of the outline's optimum; a brief alignment
                # on a few can end in a wrong basin, which the detections then contradict)
                T_b, rec_b = aligner.align(T_start, episode.joints[frames], images, intr, search_start_px=cfg.start_search_px, gain_over=T0)
                agreement = {"keypoint estimate": round(float(keypoint_agreement(T)), 4), "brief alignment of the start": round(float(keypoint_agreement(T_b)), 4)}
                if rec_b["kept"] and (not record["kept"] or agreement["keypoint estimate"] <= agreement["brief alignment of the start"] + cfg.start_max_agreement_loss):
                    T, record = T_b, rec_b
                    record["full_alignment_from"] = "brief alignment of the start"
                record["full_alignment_agreement"] = agreement
        else:
            record["full_alignment_from"] = "brief alignment of the start"
        if starts is not None:
            record["starts"] = starts
            record["start"] = next(r["start"] for r in starts if r["chosen"])
        record["renders"] = aligner.renders
        record["pixel_scale"] = aligner.pixel_scale(intr)
        record["render_supersample"], record["supersample_rounds"] = cfg.render_supersample, cfg.supersample_rounds  # the finer renders of the last rounds
        record["fine_loss_scale_px"] = cfg.fine_loss_scale_px  # ... and their soft-L1 scale
        record["image_size"] = [intr.width, intr.height]  # where the alignment worked
        record["seconds"] = round(time.perf_counter() - t0, 2)
    finally:
        aligner.close()
    return T, record


def _returned_share(rec: dict, kind: str) -> float:
    """The share of an `OutlineAligner.align_frame` record (`kind` "judged" or "edge") at the pose
    it returned: after the fit where it was kept, else at its start."""
    return float(rec[f"{kind}_share_after"] if rec["kept"] else rec[f"{kind}_share_before"])


def _same_start(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray, K: np.ndarray, within_px: float) -> bool:
    """Whether poses `T_a` and `T_b (4, 4)` project every point of `points (K, 3)` (base frame, m)
    within `within_px` of each other under `K (3, 3)` (pinhole; the fit's working view); never
    for `within_px` <= 0."""
    return within_px > 0 and _largest_shift_px(T_a, T_b, K, points) <= within_px


TRACKED_LABEL = "tracked outline"  # `align_frames`: a frame without candidates posed from a neighbouring frame's pose, on its outline alone


def align_frames(episode: Episode, robot: Robot, candidates: list[list[tuple[str, np.ndarray, np.ndarray]]], points: np.ndarray, uv: np.ndarray, cfg: OutlineConfig | None = None, progress: bool = False) -> tuple[list[int | None], list[np.ndarray | None], dict, list[float | None]]:
    """Single-frame mode: refine each frame's candidate poses on its own outline and the keypoints
    each rests on (`OutlineAligner.align_frame`), and keep the candidate with most of its outline
    on image edges within `cfg.frame_judge_within_px` (the first on a tie). With
    `cfg.frame_wide_starts_below`, a frame whose best fit has less than that share is also fitted
    from each candidate moved to the episode alignment's starts (`start_poses`); such a fit wins with
    `cfg.frame_wide_starts_min_gain` more of the share than the frame's best fit (a fit that does not
    gain over its own moved start returns that start, as `align_frame` does). With
    `cfg.frame_track` (frames in time order), each frame is also fitted from the pose returned for
    the frame before it (see `OutlineConfig.frame_track`; not where that pose lies within
    `cfg.frame_track_skip_within_px` of the frame's own fit), and a frame without candidates after
    the first with one gets that fit, on its outline alone, where at least
    `cfg.frame_track_alone_edge_share` of it lies on edges (its chosen index stays None). With
    `cfg.frame_track_backward` a second pass, in reverse time order, fits each frame from the pose
    returned for the frame after it under the same rules.

    `candidates[i]`: frame i's candidates `(label, T (4, 4), used (K,))`, a pose and the keypoints
    its PnP used; empty where PnP gave none. `points (T, K, 3)` keypoints in the base frame (m),
    `uv (T, K, 2)` detections (px). Returns per frame the index of the chosen candidate and its
    pose (None without candidates), a record (frames with a pose, frames whose fit was kept, the
    median share of the outline on edges within the final search radius before / after (kept
    frames), the judge radius, how often each label won, candidates fitted (a frame stops at a
    candidate with all of its outline on edges within the judge radius: none after it could win),
    renders, seconds; `chosen` counts the frames posed without candidates as `TRACKED_LABEL`;
    `wide_starts`: the frames fitted from the moved starts and those a moved start won, when on;
    `track`: the frames fitted from the frame before's pose, those it won, of those the frames
    without candidates, the frames not fitted from it since it lay at their own fit, the
    indices of the frames whose returned pose is a tracked fit (`won_frames`) and the frame each
    started from (`won_from`), and the same counts for the pass back under `backward`, when on) and each frame's share of the outline on edges within the final
    search radius at its returned pose (what the frame's verdict reads)."""
    from tqdm import tqdm

    cfg = cfg or OutlineConfig()
    t0 = time.perf_counter()
    n = len(candidates)
    chosen: list[int | None] = [None] * n
    out: list[np.ndarray | None] = [None] * n
    first = next((i for i, c in enumerate(candidates) if c), n)
    todo = [i for i, c in enumerate(candidates) if c or (cfg.frame_track and i > first)]
    dist = episode.distortion
    if dist is not None and np.any(dist != 0):
        # the images are undistorted before their edges are used: so are the detections
        K = episode.intrinsics.K
        uv = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), K, dist, P=K).reshape(uv.shape)
    intr, cfg = working_view(episode.intrinsics, cfg)
    size = None if intr is episode.intrinsics else (intr.width, intr.height)  # images as they are, or downscaled
    if size is not None:
        uv = rescale_pixels(uv, intr.width / episode.intrinsics.width, intr.height / episode.intrinsics.height)
    records: dict[int, dict] = {}  # per frame with a pose, the record of its returned fit
    best: list[tuple | None] = [None] * n  # per frame with a pose: (judged share or None without candidates, candidate index or None, T, record, edge share)
    sources: dict[int, int] = {}  # frame -> the frame whose pose its returned fit started from (the track's wins)
    counts = {"fits": 0, "widened": 0, "moved_wins": 0}
    forward = {"frames": 0, "won": 0, "without_pnp_pose": 0, "skipped_at_own_fit": 0}
    backward = {"frames": 0, "won": 0, "without_pnp_pose": 0, "skipped_at_own_fit": 0}
    aligner = OutlineAligner(robot, cfg)

    def fit(T0: np.ndarray, i: int, image: np.ndarray, used: np.ndarray | None) -> tuple[np.ndarray, dict]:
        counts["fits"] += 1
        pts, obs = (points[i][:0], uv[i][:0]) if used is None else (points[i][used], uv[i][used])
        return aligner.align_frame(T0, episode.joints[i], image, intr, pts, obs)

    def track_from(T_near: np.ndarray, near: int, i: int, image: np.ndarray, stats: dict) -> None:
        """Fit frame i from the pose of frame `near` (the one before it, or after it on the way
        back) and keep that fit where the track's rules say it wins over frame i's pose so far."""
        current = best[i]
        if current is None or current[1] is None:  # no PnP pose: the outline alone
            T, rec = fit(T_near, i, image, None)
            stats["frames"] += 1
            share = _returned_share(rec, "edge")
            if share >= cfg.frame_track_alone_edge_share and (current is None or share >= current[4] + cfg.frame_track_min_gain):
                best[i], records[i], sources[i] = (None, None, T, rec, share), rec, near
                stats["won"] += 1
                stats["without_pnp_pose"] += 1
            return
        judged0, j, T0, _, _ = current
        if _same_start(T_near, T0, points[i], intr.K, cfg.frame_track_skip_within_px * aligner.pixel_scale(intr)):
            stats["skipped_at_own_fit"] += 1  # the fit would start where the frame's own fit ended
            return
        T, rec = fit(T_near, i, image, candidates[i][j][2])
        stats["frames"] += 1
        judged = _returned_share(rec, "judged")
        centre = robot_centre(robot, episode.joints[i][None])
        jump = float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3] - T0[:3, :3] @ centre - T0[:3, 3]))
        if judged >= judged0 + cfg.frame_track_min_gain or (judged >= cfg.frame_track_hold_share and jump > cfg.frame_track_jump_m):
            best[i], records[i], sources[i] = (judged, j, T, rec, _returned_share(rec, "edge")), rec, near
            stats["won"] += 1

    try:
        previous: int | None = None  # the last frame with a pose
        for i in tqdm(todo, desc="outline", unit="frame", disable=None if progress else True):
            image = episode_frames(episode, [i], size)[0]
            if not candidates[i]:  # only with the track: no PnP pose, the frame before's pose on this outline
                track_from(best[previous][2], previous, i, image, forward)
                previous = i if best[i] is not None else previous
                continue
            own = None
            for j, (label, T0, used) in enumerate(candidates[i]):
                T, rec = fit(T0, i, image, used)
                judged = _returned_share(rec, "judged")
                if own is None or judged > own[0]:
                    own = (judged, j, T, rec, _returned_share(rec, "edge"))
                if judged >= 1.0:
                    break  # no later candidate can have more of its outline on edges (ties keep the first)
            if own[0] < cfg.frame_wide_starts_below:
                moved = False
                needed = own[0] + cfg.frame_wide_starts_min_gain
                centre = robot_centre(robot, episode.joints[i][None])
                for j, (label, T0, used) in enumerate(candidates[i]):
                    for _, T_start in start_poses(T0, centre, cfg.start_depth_scales, cfg.start_rotations_deg)[1:]:
                        T, rec = fit(T_start, i, image, used)
                        judged = _returned_share(rec, "judged")
                        if judged >= needed and judged > own[0]:
                            own = (judged, j, T, rec, _returned_share(rec, "edge"))
                            moved = True
                counts["widened"] += 1
                counts["moved_wins"] += int(moved)
            best[i], records[i] = own, own[3]
            if cfg.frame_track and previous is not None:
                track_from(best[previous][2], previous, i, image, forward)
            previous = i
        if cfg.frame_track and cfg.frame_track_backward:
            # the way back: each frame also fitted from the pose now returned for the frame after
            # it, so that a frame where the track catches on carries its pose to the frames before
            # it as well as to those after it
            following: int | None = None
            for i in tqdm(range(n - 1, -1, -1), desc="outline, back", unit="frame", disable=None if progress else True):
                if following is not None:
                    image = episode_frames(episode, [i], size)[0]
                    track_from(best[following][2], following, i, image, backward)
                if best[i] is not None:
                    following = i
    finally:
        aligner.close()
    wins: dict[str, int] = {}
    shares: list[float | None] = [None] * n
    for i, b in enumerate(best):
        if b is None:
            continue
        _, chosen[i], out[i], _, shares[i] = b
        label = TRACKED_LABEL if chosen[i] is None else candidates[i][chosen[i]][0]
        wins[label] = wins.get(label, 0) + 1
    kept = [r for r in records.values() if r["kept"]]
    summary = {"frames_with_pose": sum(T is not None for T in out), "frames_kept": len(kept), "min_edge_gain": cfg.frame_min_edge_gain, "judge_within_px": cfg.frame_judge_within_px, "chosen": wins, "candidates_fitted": counts["fits"], "renders": aligner.renders}
    if cfg.frame_wide_starts_below > 0:
        summary["wide_starts"] = {"below_judged_share": cfg.frame_wide_starts_below, "min_gain": cfg.frame_wide_starts_min_gain, "frames": counts["widened"], "won": counts["moved_wins"]}
    if cfg.frame_track:
        won = sorted(sources)
        summary["track"] = {"min_gain": cfg.frame_track_min_gain, "hold_share": cfg.frame_track_hold_share, "jump_m": cfg.frame_track_jump_m, "alone_edge_share": cfg.frame_track_alone_edge_share,
                            "skip_within_px": cfg.frame_track_skip_within_px, **forward, "won_frames": won, "won_from": [sources[i] for i in won]}
        if cfg.frame_track_backward:
            summary["track"]["backward"] = backward
    if kept:
        summary["edge_share_before"] = round(float(np.median([r["edge_share_before"] for r in kept])), 4)
        summary["edge_share_after"] = round(float(np.median([r["edge_share_after"] for r in kept])), 4)
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return chosen, out, summary, shares
