"""One synthetic sample: a randomised scene around the robot, rendered and labelled.

Labels per keypoint set: pixel `uv (K, 2)`, camera depth (m), `in_frame` and `occluded` flags.
Labels per part: visible pixels, the pixels the part would cover unoccluded and unclipped
(`total_px`, from a wide low-resolution render), their ratio and a visible / not-visible label.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ctrnetx.data.scenes import (
    JointSamplingConfig,
    camera_full,
    camera_partial,
    sample_intrinsics,
)
from ctrnetx.geometry.intrinsics import Intrinsics, in_image, project_with_depth
from ctrnetx.render.randomize import (
    Randomization,
    background_image,
    degrade_image,
    board_image,
    list_photos,
    procedural_image,
    random_color,
)
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings
from ctrnetx.render.synthetic import (
    Light,
    Rendered,
    RenderSettings,
    SyntheticRenderer,
    composite,
)
from ctrnetx.render.table import Table, draw_table, shadow_on_table
from ctrnetx.robot.model import Robot


@dataclass
class LabelConfig:
    keypoint_sets: tuple[str, ...] = ("ctrnetx", "dream")
    occlusion_tol_m: float = 0.012  # a keypoint is occluded when the surface in front is nearer by more
    part_min_pixels: int = 40  # at 320x240; scaled with the image area
    part_min_fraction: float = 0.04  # of the part's unoccluded, unclipped area
    aux_scale: int = 6  # wide render: focal / aux_scale at half resolution (3x the field of view)
    aux_max_faces: int = 400  # mesh budget of that wide render


@dataclass
class SynthConfig:
    regime: str = "full"
    width: int = 320
    height: int = 240
    frames: int = 30  # per episode (regime "episode")
    p_episode_partial: float = 0.6  # episode cameras: partial-style placement, else full view
    joints: JointSamplingConfig = field(default_factory=JointSamplingConfig)
    labels: LabelConfig = field(default_factory=LabelConfig)
    randomization: Randomization = field(default_factory=Randomization)
    render: RenderSettings = field(default_factory=RenderSettings)


@dataclass
class Scene:
    """Everything fixed within one episode: camera, lighting, background and appearance."""

    intr: Intrinsics
    T_cam_base: np.ndarray
    light: Light
    background: np.ndarray
    tool_mode: str  # "original", "none" or "stand_in"
    tool_opening: float
    stand_in: list = field(default_factory=list)  # [(prop, T_flange_prop, rgba, texture file or None)]
    table: Table | None = None


def _link_pixel_counts(seg: np.ndarray, num_links: int) -> np.ndarray:
    """Pixels per link `(L,)` in a segmentation (see `render.synthetic`; negative values ignored)."""
    counts = np.bincount((seg.ravel().astype(np.int32) + 2), minlength=num_links + 2)
    return counts[2 : num_links + 2]


def _texture_file(image: np.ndarray, cache_dir: str | None) -> str:
    """A PNG of `image (H, W, 3) RGB` that the renderer can load, named by its content in a cache
    folder (`cache_dir/textures`, else under the system temp directory): every generator and
    worker shares one copy and nothing is left behind per run."""
    folder = os.path.join(cache_dir, "textures") if cache_dir else os.path.join(tempfile.gettempdir(), "ctrnetx-texture-cache")
    path = os.path.join(folder, hashlib.sha1(image.tobytes() + str(image.shape).encode()).hexdigest()[:20] + ".png")
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        tmp = f"{path}.{os.getpid()}.png"
        cv2.imwrite(tmp, image[..., ::-1])
        os.replace(tmp, path)
    return path


class SampleMaker:
    """Builds and labels synthetic samples; one per worker process (it owns a pybullet client)."""

    def __init__(self, robot: Robot, cfg: SynthConfig):
        if robot.urdf.source_path is None:
            raise ValueError("synthetic rendering needs a robot loaded from a URDF file")
        self.robot = robot
        self.cfg = cfg
        self.renderer = SyntheticRenderer(robot, robot.urdf.source_path, cfg.render)
        # part areas come from a second, coarse copy of the robot alone: rendering cost follows the
        # triangle count, not the resolution, so a coarse mesh makes this pass cheap
        coarse = RenderSettings(cfg.render.near_m, cfg.render.far_m, cfg.labels.aux_max_faces, cfg.render.cache_dir)
        self.aux_renderer = SyntheticRenderer(robot, robot.urdf.source_path, coarse, num_props=0)
        self.photos = list_photos(cfg.randomization.background.photo_dir)
        tex_rng = np.random.default_rng(12345)
        self.texture_images = [procedural_image(tex_rng, 128, 128) for _ in range(cfg.randomization.background.num_textures)]
        self.textures = [_texture_file(image, cfg.render.cache_dir) for image in self.texture_images]
        board_rng = np.random.default_rng(54321)  # its own stream: the pool above stays as it was
        n_boards = 12 if cfg.randomization.appearance.p_tool_attachment > 0 else 0
        self.board_textures = [_texture_file(board_image(board_rng, 256, 192), cfg.render.cache_dir) for _ in range(n_boards)]
        # coarse meshes, posed per frame, for the robot's shadow on a table
        coarse = SilhouetteSettings(max_faces_per_mesh=cfg.render.coarse_max_faces, cache_dir=cfg.render.cache_dir)
        meshes = RobotMeshes(robot, coarse, [ln for ln in robot.link_names if robot.meshes(ln)])
        self._coarse_vertices = meshes.vertices.numpy()  # (V, 3) in link frames
        self._coarse_vertex_link = meshes.link_of_vertex.numpy()
        links = np.unique(self._coarse_vertex_link)
        tool = {robot.link_index(ln) for ln in robot.tool_links}
        groups = {int(k): np.nonzero(self._coarse_vertex_link == k)[0] for k in links}
        self._shadow_groups = {True: list(groups.values()), False: [g for k, g in groups.items() if k not in tool]}  # with / without the tool
        self._last_fk: tuple | None = None
        self._tool_joints = [j.name for j in robot.urdf.joints if j.type == "prismatic" and j.child in robot.tool_links and j.mimic is None]

    # ------------------------------------------------------------------ scene
    def _link_poses(self, q: np.ndarray, extra: dict[str, float]) -> torch.Tensor:
        """FK `(1, L, 4, 4)` of `q (J,)`; the last result is kept, as camera placement and
        labelling of one frame ask for the same pose."""
        key = (np.asarray(q, dtype=np.float64).tobytes(), tuple(sorted(extra.items())))
        if self._last_fk is None or self._last_fk[0] != key:
            self._last_fk = (key, self.robot.forward_kinematics(torch.as_tensor(q[None], dtype=torch.float64), extra))
        return self._last_fk[1]

    def _tool_extra(self, scene: Scene | None) -> dict[str, float]:
        return {name: scene.tool_opening for name in self._tool_joints} if scene is not None else {}

    def _robot_points(self, q: np.ndarray, scene: Scene | None = None) -> np.ndarray:
        """Link origins `(L, 3)` in the base frame (m)."""
        return self._link_poses(q, self._tool_extra(scene))[0, :, :3, 3].numpy()

    def _place_camera(self, pts: np.ndarray, intr: Intrinsics, rng: np.random.Generator, regime: str) -> np.ndarray:
        """`T_cam_base` for `regime` from link origins `pts (L, 3)`; close-up partial views aim at
        the flange's origin (without a flange, `camera_partial`'s default: the last link's)."""
        if regime == "full":
            return camera_full(pts, intr, rng, self.cfg.randomization.camera.full_fill)
        tool = pts[self.robot.link_index(self.robot.flange_link)] if self.robot.flange_link else None
        return camera_partial(pts, intr, rng, self.cfg.randomization.camera, tool)

    def new_scene(self, rng: np.random.Generator, q_ref: np.ndarray, regime: str) -> Scene:
        cfg, rz = self.cfg, self.cfg.randomization
        intr = sample_intrinsics(rng, cfg.width, cfg.height, rz.camera)
        pts = self._robot_points(q_ref)
        T = self._place_camera(pts, intr, rng, regime)
        lc = rz.lighting
        az, el = rng.uniform(-np.pi, np.pi), rng.uniform(0.2, 1.4)
        light = Light(
            direction=(float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(np.sin(el))),
            color=tuple(float(x) for x in np.clip(1 + rng.uniform(-lc.color_jitter, lc.color_jitter, 3), 0.3, 1.5)),
            distance=float(rng.uniform(*lc.distance)),
            ambient=float(rng.uniform(*lc.ambient)),
            diffuse=float(rng.uniform(*lc.diffuse)),
            specular=float(rng.uniform(*lc.specular)),
            shadow=bool(rng.random() < lc.p_shadow),
        )
        bg = background_image(rng, cfg.width, cfg.height, self.photos, rz.background)
        self._randomise_robot(rng)
        scene = Scene(intr, T, light, bg, "original", float(rng.uniform(*rz.appearance.tool_opening)))
        self._randomise_tool(rng, scene)
        self._place_clutter(rng, scene, pts)
        return scene

    def reframe(self, rng: np.random.Generator, scene: Scene, q_ref: np.ndarray, regime: str) -> Scene:
        """The same scene seen by a newly drawn camera (intrinsics and pose)."""
        intr = sample_intrinsics(rng, self.cfg.width, self.cfg.height, self.cfg.randomization.camera)
        pts = self._robot_points(q_ref, scene)
        T = self._place_camera(pts, intr, rng, regime)
        bg = background_image(rng, self.cfg.width, self.cfg.height, self.photos, self.cfg.randomization.background)
        return Scene(intr, T, scene.light, bg, scene.tool_mode, scene.tool_opening, scene.stand_in, scene.table)

    def _randomise_robot(self, rng: np.random.Generator) -> None:
        ap = self.cfg.randomization.appearance
        r = self.renderer
        original = rng.random() < ap.p_original_colors
        palette = [random_color(rng) for _ in range(3)]
        for link in self.robot.link_names:
            if not self.robot.meshes(link):
                continue
            if original:
                rgba = (*np.clip(1 - rng.uniform(0, ap.tint, 3), 0, 1), 1.0)
            else:  # robots are mostly one or two colours: draw from a small palette
                rgba = (*palette[int(rng.integers(len(palette)))], 1.0)
            tex = self.textures[int(rng.integers(len(self.textures)))] if rng.random() < ap.p_textured_link else None
            r.set_link_appearance(link, rgba=rgba, texture=tex)

    def _randomise_tool(self, rng: np.random.Generator, scene: Scene) -> None:
        ap = self.cfg.randomization.appearance
        if not self.robot.tool_links:
            return
        u = rng.random()
        if u < ap.p_hide_tool:
            scene.tool_mode = "none"
        elif u < ap.p_hide_tool + ap.p_stand_in_tool and self.robot.flange_link:
            scene.tool_mode = "stand_in"
        for link in self.robot.tool_links:
            hidden = scene.tool_mode != "original"
            if hidden:
                self.renderer.set_link_appearance(link, hidden=True)
            self.aux_renderer.set_link_appearance(link, rgba=(1, 1, 1, 1), hidden=hidden)
        if scene.tool_mode == "stand_in":
            color = (*random_color(rng), 1.0)
            body_h = rng.uniform(0.03, 0.09)
            body = (rng.uniform(0.025, 0.06), rng.uniform(0.025, 0.06), body_h / 2)
            finger_len = rng.uniform(0.02, 0.07)
            specs = [(body, np.array([0, 0, body_h / 2]))]
            gap = rng.uniform(0.0, 0.045)
            fw = (rng.uniform(0.006, 0.015), rng.uniform(0.008, 0.02), finger_len / 2)
            for sgn in (-1, 1):
                specs.append((fw, np.array([0, sgn * (gap + fw[0]), body_h + finger_len / 2])))
            for prop, (half, offset) in zip(self.renderer.tool_parts, specs):
                self.renderer.scale_prop(prop, half)
                T = np.eye(4)
                T[:3, 3] = offset
                scene.stand_in.append((prop, T, color if rng.random() < 0.7 else (*random_color(rng), 1.0), None))
        if ap.p_tool_attachment > 0 and self.robot.flange_link and rng.random() < ap.p_tool_attachment:
            scene.stand_in.append(self._tool_plate(rng))

    def _tool_plate(self, rng: np.random.Generator) -> tuple:
        """A plate on the flange (`AppearanceConfig.p_tool_attachment`): 4-16 x 4-14 cm, 3-12 mm
        thick, 0-14 cm out along the flange axis and up to 6 cm off it, turned about the axis at
        random and tilted 0-90 deg from facing along it; printed with a board pattern (half of the
        plates), a procedural texture (a quarter) or plain. Returns a `Scene.stand_in` entry."""
        from scipy.spatial.transform import Rotation

        half = (rng.uniform(0.02, 0.08), rng.uniform(0.02, 0.07), rng.uniform(0.0015, 0.006))
        prop = self.renderer.scale_prop(self.renderer.tool_plate, half)
        T = np.eye(4)
        tilt = np.radians(rng.uniform(0, 90)) * rng.choice([-1.0, 1.0])
        T[:3, :3] = Rotation.from_euler("zx", [rng.uniform(0, 2 * np.pi), tilt]).as_matrix()
        T[:3, 3] = [rng.uniform(-0.06, 0.06), rng.uniform(-0.06, 0.06), rng.uniform(0.0, 0.14)]
        u = rng.random()
        if u < 0.5:
            return prop, T, (1.0, 1.0, 1.0, 1.0), self.board_textures[int(rng.integers(len(self.board_textures)))]
        if u < 0.75:
            return prop, T, (*random_color(rng), 1.0), self.textures[int(rng.integers(len(self.textures)))]
        return prop, T, (*random_color(rng), 1.0), None

    def _base_mount(self, rng: np.random.Generator) -> float:
        """Place a mount under the robot's base (`ClutterConfig.p_base_mount`), its top at the base
        frame's z = 0 and turned about z at random: a plate (40 %) or a disc (20 %) 1-4 cm thick and
        20-60 cm across, a cross of two bars (25 %) or a column 10-25 cm across down to 0.3-0.8 m
        below the base (15 %). White, light grey, aluminium, black or any colour; a procedural
        texture on a fifth. Returns the z (m) of its foot, where a table then lies."""
        from scipy.spatial.transform import Rotation

        r = self.renderer
        plate, bar, disc = r.mount_parts
        u = rng.random()
        if u < 0.85:
            thick = float(rng.uniform(0.01, 0.04))
        else:
            thick = float(rng.uniform(0.3, 0.8))
        yaw = Rotation.from_euler("z", rng.uniform(0, np.pi)).as_matrix()
        shade = rng.random()
        if shade < 0.3:
            rgba = (*np.full(3, rng.uniform(0.85, 1.0)), 1.0)
        elif shade < 0.5:
            rgba = (*np.full(3, rng.uniform(0.55, 0.8)), 1.0)
        elif shade < 0.75:
            rgba = (*np.full(3, rng.uniform(0.03, 0.2)), 1.0)
        else:
            rgba = (*random_color(rng), 1.0)
        tex = self.textures[int(rng.integers(len(self.textures)))] if rng.random() < 0.2 else None
        T = np.eye(4)
        T[:3, :3] = yaw
        T[:3, 3] = [rng.uniform(-0.04, 0.04), rng.uniform(-0.04, 0.04), -thick / 2]
        if u < 0.4:
            r.scale_prop(plate, (rng.uniform(0.1, 0.3), rng.uniform(0.1, 0.3), thick / 2))
            r.place_prop(plate, T, rgba, tex)
        elif u < 0.6 or u >= 0.85:
            radius = rng.uniform(0.1, 0.3) if u < 0.6 else rng.uniform(0.05, 0.125)
            r.scale_prop(disc, (radius, radius, thick / 2))
            r.place_prop(disc, T, rgba, tex)
        else:
            length, width = rng.uniform(0.12, 0.3), rng.uniform(0.025, 0.07)
            r.scale_prop(plate, (length, width, thick / 2))
            r.scale_prop(bar, (width, length, thick / 2))
            r.place_prop(plate, T, rgba, tex)
            r.place_prop(bar, T, rgba, tex)
        return -thick

    def _place_clutter(self, rng: np.random.Generator, scene: Scene, robot_pts: np.ndarray) -> None:
        cl = self.cfg.randomization.clutter
        r = self.renderer
        r.hide_all_props()
        scene.table = None
        foot_z = self._base_mount(rng) if cl.p_base_mount > 0 and rng.random() < cl.p_base_mount else None
        if rng.random() < cl.p_table:
            centre = (float(rng.uniform(-0.3, 0.3)), float(rng.uniform(-0.3, 0.3)))
            height = float(rng.uniform(*cl.table_height_m)) if foot_z is None else foot_z
            tex = self.texture_images[int(rng.integers(len(self.texture_images)))] if rng.random() < 0.6 else None
            colour = tuple(float(c) for c in random_color(rng))
            scene.table = Table(
                height_m=height,
                centre_xy=centre,
                yaw_rad=float(rng.uniform(0, np.pi / 2)),
                colour=colour,
                texture=tex,
                tile_m=float(rng.uniform(*cl.table_tile_m)),
                shininess=float(rng.uniform(4, 64)),
            )
        T_base_cam = np.linalg.inv(scene.T_cam_base)
        eye = T_base_cam[:3, 3]
        n = int(rng.integers(cl.num_distractors[0], cl.num_distractors[1] + 1))
        for k, prop in enumerate(r.props[:n]):
            half = rng.uniform(*cl.size_m, 3) / 2
            r.scale_prop(prop, half)
            T = np.eye(4)
            from scipy.spatial.transform import Rotation

            T[:3, :3] = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
            if k == 0 and rng.random() < cl.p_occluder:
                target = robot_pts[rng.integers(len(robot_pts))]
                T[:3, 3] = eye + rng.uniform(0.3, 0.8) * (target - eye) + rng.normal(0, 0.03, 3)
            else:
                T[:3, 3] = [rng.uniform(-0.2, 1.0), rng.uniform(-0.8, 0.8), rng.uniform(0.0, 0.4)]
            if np.min(np.linalg.norm(robot_pts - T[:3, 3], axis=1)) < 0.08 + half.max():
                continue  # do not put objects inside the robot
            tex = self.textures[int(rng.integers(len(self.textures)))] if rng.random() < 0.4 else None
            r.place_prop(prop, T, (*random_color(rng), 1.0), tex)

    # ------------------------------------------------------------------ one frame
    def render_frame(self, rng: np.random.Generator, scene: Scene, q: np.ndarray) -> dict:
        """Render and label the robot at joints `q (J,)` in `scene`. Returns image, seg and labels."""
        cfg = self.cfg
        extra = self._tool_extra(scene)
        self.renderer.set_joints(q, extra)
        self.aux_renderer.set_joints(q, extra)
        T_base_link = self._link_poses(q, extra)
        if scene.stand_in:
            T_flange = T_base_link[0, self.robot.link_index(self.robot.flange_link)].numpy()
            for prop, T_fp, rgba, texture in scene.stand_in:
                self.renderer.attach_tool_part(prop, T_flange @ T_fp, self.robot.flange_link, rgba, texture)
        total_px = self._part_areas(scene)
        out = self.renderer.render(scene.intr, scene.T_cam_base, scene.light)
        out = composite(out, scene.background)
        if scene.table is not None:
            out = self._draw_table(scene, T_base_link, out)
        rgb = degrade_image(out.rgb, rng, cfg.randomization.image)
        labels = {"keypoints": {}, "parts": {}}
        for set_name in cfg.labels.keypoint_sets:
            labels["keypoints"][set_name] = self._keypoint_labels(set_name, T_base_link, scene, out.depth)
        scale = (cfg.width * cfg.height) / (320 * 240)
        link_px = _link_pixel_counts(out.seg, len(self.robot.link_names))
        for part, links in self.robot.parts.items():
            visible = int(sum(link_px[self.robot.link_index(ln)] for ln in links))
            total = max(float(total_px.get(part, 0.0)), float(visible))
            frac = visible / total if total > 0 else 0.0
            labels["parts"][part] = {
                "visible_px": visible,
                "total_px": round(total, 1),
                "fraction": round(frac, 4),
                "visible": bool(visible >= cfg.labels.part_min_pixels * scale and frac >= cfg.labels.part_min_fraction),
            }
        return {"rgb": rgb, "seg": out.seg, "labels": labels, "extra_joints": extra}

    def _posed_coarse(self, T_base_link: torch.Tensor) -> np.ndarray:
        """Coarse mesh vertices `(V, 3)` in the base frame for link poses `(1, L, 4, 4)`."""
        T = T_base_link[0].numpy()[self._coarse_vertex_link]  # (V, 4, 4)
        return np.einsum("vij,vj->vi", T[:, :3, :3], self._coarse_vertices) + T[:, :3, 3]

    def _draw_table(self, scene: Scene, T_base_link: torch.Tensor, frame: Rendered) -> Rendered:
        shadow = None
        if scene.light.shadow:
            groups = self._shadow_groups[scene.tool_mode == "original"]
            shadow = shadow_on_table(scene.table, scene.light, scene.intr, scene.T_cam_base, self._posed_coarse(T_base_link), groups)
        return draw_table(scene.table, scene.light, scene.intr, scene.T_cam_base, frame, shadow, blur_px=0.4 + scene.intr.width / 320)

    def _part_areas(self, scene: Scene) -> dict[str, float]:
        """Pixels each part would cover with no occluders and no image border (wide render)."""
        lc = self.cfg.labels
        intr = scene.intr
        W, H = max(8, intr.width // 2), max(8, intr.height // 2)
        s = lc.aux_scale
        aux = Intrinsics(intr.fx / s, intr.fy / s, W / 2 - 0.5 + (intr.cx - intr.width / 2 + 0.5) / s, H / 2 - 0.5 + (intr.cy - intr.height / 2 + 0.5) / s, W, H)
        link_px = _link_pixel_counts(self.aux_renderer.render(aux, scene.T_cam_base, rgb=False).seg, len(self.robot.link_names))
        px_area = (intr.fx / aux.fx) * (intr.fy / aux.fy)
        return {part: float(sum(link_px[self.robot.link_index(ln)] for ln in links) * px_area) for part, links in self.robot.parts.items()}

    def _keypoint_labels(self, set_name: str, T_base_link: torch.Tensor, scene: Scene, depth: np.ndarray) -> dict:
        kp = self.robot.keypoints(None, set_name, T_base_link=T_base_link)[0].numpy()
        intr = scene.intr
        uv, z = project_with_depth(scene.T_cam_base, intr.K, kp)
        in_frame = in_image(uv, intr.width, intr.height, z, min_depth=1e-3)
        occluded = np.zeros(len(kp), dtype=bool)
        for i in np.nonzero(in_frame)[0]:
            u = int(np.clip(np.rint(uv[i, 0]), 0, intr.width - 1))
            v = int(np.clip(np.rint(uv[i, 1]), 0, intr.height - 1))
            occluded[i] = depth[v, u] < z[i] - self.cfg.labels.occlusion_tol_m
        uv = np.where(np.isfinite(uv), uv, -1e6)
        return {
            "uv": np.round(uv, 4).tolist(),
            "depth_m": np.round(z, 5).tolist(),
            "xyz_base": np.round(kp, 6).tolist(),
            "in_frame": in_frame.tolist(),
            "occluded": occluded.tolist(),
        }

    def close(self) -> None:
        self.renderer.close()
        self.aux_renderer.close()
