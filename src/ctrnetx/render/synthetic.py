"""Headless synthetic renderer (pybullet TinyRenderer): RGB, per-link segmentation, depth.

The robot base sits at the world origin, so `T_cam_world == T_cam_base`. Segmentation values:
`>= 0` index into `robot.link_names`, `BACKGROUND` (-1) for nothing, `OTHER_OBJECT` (-2) for
tables and distractors. Rendering follows the OpenCV pixel-centre convention (see `gl_camera`).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass

import numpy as np

from ctrnetx.geometry.intrinsics import Intrinsics
from ctrnetx.render.gl_camera import (
    TINY_RENDERER_OFFSET_PX,
    depth_from_buffer,
    gl_projection,
    gl_view,
    to_pybullet,
)
from ctrnetx.render.mesh_cache import decimated_urdf
from ctrnetx.render.pybullet_quiet import pb
from ctrnetx.robot.model import Robot

BACKGROUND = -1
OTHER_OBJECT = -2


@dataclass
class Light:
    """TinyRenderer lighting. `direction` points from the scene towards the light (world frame)."""

    direction: tuple[float, float, float] = (1.0, 1.0, 2.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    distance: float = 3.0
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    shadow: bool = False


@dataclass
class RenderSettings:
    near_m: float = 0.02
    far_m: float = 10.0
    max_faces_per_mesh: int = 1000  # 0 renders the full meshes
    coarse_max_faces: int = 100  # mesh budget of the robot's shadow drawn on a table
    cache_dir: str | None = None
    supersample: int = 1  # render at this many times the resolution and average down (anti-aliasing)


@dataclass
class Rendered:
    """One rendered view. `rgb (H, W, 3)` uint8, `seg (H, W)` int16 (see module doc), `depth (H, W)` m.

    `coverage (H, W)` float32 in [0, 1], when rendered with supersampling: the share of each
    pixel covered by something rendered (fractional on outlines); `rgb` is then the colour of
    what covers it, to be blended over a background with `composite`.
    """

    rgb: np.ndarray
    seg: np.ndarray
    depth: np.ndarray
    coverage: np.ndarray | None = None


def composite(frame: Rendered, background: np.ndarray) -> Rendered:
    """`frame` over `background (H, W, 3)` uint8: by coverage where known, else where `seg` is set."""
    if frame.coverage is None:
        rgb = np.where((frame.seg == BACKGROUND)[..., None], background, frame.rgb)
    else:
        a = frame.coverage[..., None]
        rgb = np.clip(frame.rgb * a + background * (1.0 - a) + 0.5, 0, 255).astype(np.uint8)
    return Rendered(rgb, frame.seg, frame.depth)


def _downsample(big: Rendered, factor: int) -> Rendered:
    """Average a render made at `factor` times the resolution down to the output size.

    Colour: the mean over each pixel's `factor x factor` samples of what was hit; coverage: the
    share of samples that hit something; segmentation: the sample next to the pixel centre
    (a quarter pixel off for even factors); depth: the nearest sample (occlusion tests stay
    conservative).
    """
    H, W = big.seg.shape[0] // factor, big.seg.shape[1] // factor
    hit = np.isfinite(big.depth).astype(np.float32)  # depth is infinite where nothing was hit
    blocks = (H, factor, W, factor)
    coverage = hit.reshape(blocks).mean(axis=(1, 3))
    rgb = None
    if big.rgb is not None:
        colour_sum = (big.rgb.astype(np.float32) * hit[..., None]).reshape(H, factor, W, factor, 3).sum(axis=(1, 3))
        rgb = np.clip(colour_sum / np.maximum(hit.reshape(blocks).sum(axis=(1, 3)), 1.0)[..., None] + 0.5, 0, 255).astype(np.uint8)
    seg = np.ascontiguousarray(big.seg[factor // 2 :: factor, factor // 2 :: factor])
    depth = big.depth.reshape(blocks).min(axis=(1, 3))
    return Rendered(rgb, seg, depth, coverage)


@contextlib.contextmanager
def _quiet_stdout():
    """pybullet's C code prints loader warnings straight to fd 1; silence them."""
    try:
        fd = os.dup(1)
    except OSError:
        yield
        return
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(fd, 1)
            os.close(fd)


@dataclass
class _Prop:
    body: int
    shape: str


class SyntheticRenderer:
    """Owns one pybullet client with the robot and a pool of props (distractors, tool parts).

    Tables are not rendered here but drawn afterwards (`render.table`): they cover many pixels.
    """

    def __init__(self, robot: Robot, urdf_path: str, settings: RenderSettings | None = None, num_props: int = 8):
        self.robot = robot
        self.settings = settings or RenderSettings()
        path = urdf_path
        if self.settings.max_faces_per_mesh > 0:
            path = decimated_urdf(urdf_path, self.settings.cache_dir, self.settings.max_faces_per_mesh)
        self.client = pb.connect(pb.DIRECT)
        with _quiet_stdout():
            self.body = pb.loadURDF(path, useFixedBase=True, flags=pb.URDF_USE_MATERIAL_COLORS_FROM_MTL, physicsClientId=self.client)
        c = self.client
        self._joint_index: dict[str, int] = {}
        self._pb_link_to_ours = {-1: robot.link_index(robot.urdf.root)}
        for i in range(pb.getNumJoints(self.body, physicsClientId=c)):
            info = pb.getJointInfo(self.body, i, physicsClientId=c)
            self._joint_index[info[1].decode()] = i
            self._pb_link_to_ours[i] = robot.link_index(info[12].decode())
        self._ours_to_pb = {v: k for k, v in self._pb_link_to_ours.items()}
        # the meshes' own textures, restored by set_link_appearance (-1 would not undo an override)
        shapes = pb.getVisualShapeData(self.body, flags=pb.VISUAL_SHAPE_DATA_TEXTURE_UNIQUE_IDS, physicsClientId=c)
        self._textures: dict[str, int] = {}
        self._white = self._white_texture()
        self._original_texture = {s[1]: (s[-1] if s[-1] >= 0 else self._white) for s in shapes}
        self._applied_texture = dict(self._original_texture)  # what each link shows now
        self._seg_lut = np.full(len(self._pb_link_to_ours) + 1, BACKGROUND, dtype=np.int16)
        for pb_link, ours in self._pb_link_to_ours.items():
            self._seg_lut[pb_link + 1] = ours
        self.props: list[_Prop] = []
        shapes = ["box", "sphere", "cylinder"]
        for k in range(num_props):
            self.props.append(self._make_prop(shapes[k % 3], (0.05, 0.05, 0.05)))
        # a stand-in gripper (body and two fingers) and a plate mounted beside the tool
        self.tool_parts: list[_Prop] = [self._make_prop(shapes[k % 2 * 2], (0.03, 0.03, 0.03)) for k in range(3)]
        self.tool_plate: _Prop = self._make_prop("box", (0.05, 0.05, 0.003))
        # a mount under the robot's base (a plate, disc, column or a cross of two bars): scenery
        self.mount_parts: list[_Prop] = [self._make_prop("box", (0.1, 0.1, 0.01)), self._make_prop("box", (0.1, 0.03, 0.01)), self._make_prop("cylinder", (0.1, 0.1, 0.01))]
        self._tool_seg: dict[int, int] = {}  # prop body -> robot link index it is rendered as
        self.hide_all_props()

    # ------------------------------------------------------------------ props
    def _make_prop(self, shape: str, size) -> _Prop:
        c = self.client
        if shape == "box":
            vs = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(size), physicsClientId=c)
        elif shape == "sphere":
            vs = pb.createVisualShape(pb.GEOM_SPHERE, radius=size[0], physicsClientId=c)
        else:
            vs = pb.createVisualShape(pb.GEOM_CYLINDER, radius=size[0], length=2 * size[2], physicsClientId=c)
        body = pb.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, basePosition=[0, 0, -100], physicsClientId=c)
        return _Prop(body, shape)

    def hide_all_props(self) -> None:
        for prop in [*self.props, *self.tool_parts, self.tool_plate, *self.mount_parts]:
            self.place_prop(prop, None)
        self._tool_seg.clear()

    def attach_tool_part(self, prop: _Prop, T_world_prop: np.ndarray, link: str, rgba=(0.2, 0.2, 0.2, 1.0), texture: str | None = None) -> None:
        """Show a prop as part of the robot: its pixels are labelled as `link` (a stand-in tool)."""
        self.place_prop(prop, T_world_prop, rgba, texture)
        self._tool_seg[prop.body] = self.robot.link_index(link)

    def place_prop(self, prop: _Prop, T_world_prop: np.ndarray | None, rgba=(0.5, 0.5, 0.5, 1.0), texture: str | None = None) -> None:
        """Move a prop to `T_world_prop` (4x4) with a colour and optional texture file; None hides it."""
        c = self.client
        if T_world_prop is None:
            pb.resetBasePositionAndOrientation(prop.body, [0, 0, -100], [0, 0, 0, 1], physicsClientId=c)
            return
        from scipy.spatial.transform import Rotation

        quat = Rotation.from_matrix(T_world_prop[:3, :3]).as_quat()
        pb.resetBasePositionAndOrientation(prop.body, T_world_prop[:3, 3].tolist(), quat.tolist(), physicsClientId=c)
        tex = self._texture(texture) if texture is not None else self._white
        pb.changeVisualShape(prop.body, -1, rgbaColor=list(rgba), textureUniqueId=tex, physicsClientId=c)

    def _white_texture(self) -> int:
        """A plain white texture: "no texture" that also undoes an earlier texture override."""
        import tempfile

        import cv2

        with tempfile.TemporaryDirectory(prefix="ctrnetx-white-") as folder:  # pybullet reads the file at load
            path = os.path.join(folder, "white.png")
            cv2.imwrite(path, np.full((4, 4, 3), 255, np.uint8))
            return pb.loadTexture(path, physicsClientId=self.client)

    def _texture(self, path: str) -> int:
        if path not in self._textures:
            self._textures[path] = pb.loadTexture(path, physicsClientId=self.client)
        return self._textures[path]

    def scale_prop(self, prop: _Prop, size) -> _Prop:
        """Props have fixed geometry in pybullet; replace it by a new one of the given half-size."""
        pb.removeBody(prop.body, physicsClientId=self.client)
        new = self._make_prop(prop.shape, size)
        prop.body = new.body
        return prop

    # ------------------------------------------------------------------ robot appearance
    def set_link_appearance(self, link: str, rgba=None, texture: str | None = None, hidden: bool = False) -> None:
        """Colour (rgba in [0,1]), texture file or hide one link; `rgba=None` keeps the mesh material."""
        pb_link = self._ours_to_pb[self.robot.link_index(link)]
        kwargs = {}
        if hidden:
            kwargs["rgbaColor"] = [1, 1, 1, 0]
        elif rgba is not None:
            kwargs["rgbaColor"] = list(rgba)
        if not hidden:
            tex = self._texture(texture) if texture is not None else self._original_texture.get(pb_link, self._white)
            if self._applied_texture.get(pb_link) != tex:  # binding copies the texels: skip repeats
                kwargs["textureUniqueId"] = tex
                self._applied_texture[pb_link] = tex
        if kwargs:
            pb.changeVisualShape(self.body, pb_link, physicsClientId=self.client, **kwargs)

    # ------------------------------------------------------------------ render
    def set_joints(self, q: np.ndarray, extra_joints: dict[str, float] | None = None) -> None:
        """Pose the robot: actuated joints `(J,)` plus non-actuated ones (mimic joints set explicitly)."""
        values = dict(self.robot.default_joint_values)
        values.update(extra_joints or {})
        values.update(dict(zip(self.robot.joint_names, np.asarray(q, dtype=np.float64).tolist())))
        for j in self.robot.urdf.joints:
            if j.type == "fixed" or j.name not in self._joint_index:
                continue
            if j.mimic is not None:
                v = j.mimic_multiplier * values.get(j.mimic, 0.0) + j.mimic_offset
            else:
                v = values.get(j.name, 0.0)
            pb.resetJointState(self.body, self._joint_index[j.name], v, physicsClientId=self.client)

    def render(self, intr: Intrinsics, T_cam_base: np.ndarray, light: Light | None = None, rgb: bool = True) -> Rendered:
        """Render the current scene through `intr` from `T_cam_base` (4x4, m); with
        `settings.supersample > 1` at that many times the resolution, averaged down (`coverage` set)."""
        light = light or Light()
        f = int(self.settings.supersample)
        if f > 1:
            return _downsample(self._render_once(intr.resized(intr.width * f, intr.height * f), T_cam_base, light, rgb), f)
        return self._render_once(intr, T_cam_base, light, rgb)

    def _render_once(self, intr: Intrinsics, T_cam_base: np.ndarray, light: Light, rgb: bool) -> Rendered:
        """One TinyRenderer pass."""
        s = self.settings
        view = to_pybullet(gl_view(T_cam_base))
        proj = to_pybullet(gl_projection(intr, s.near_m, s.far_m, TINY_RENDERER_OFFSET_PX))
        flags = pb.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX
        out = pb.getCameraImage(
            intr.width,
            intr.height,
            view,
            proj,
            renderer=pb.ER_TINY_RENDERER,
            flags=flags,
            shadow=int(light.shadow),
            lightDirection=list(light.direction),
            lightColor=list(light.color),
            lightDistance=light.distance,
            lightAmbientCoeff=light.ambient,
            lightDiffuseCoeff=light.diffuse,
            lightSpecularCoeff=light.specular,
            physicsClientId=self.client,
        )
        raw_seg = np.asarray(out[4]).reshape(intr.height, intr.width)
        obj = raw_seg & 0xFFFFFF
        link = (raw_seg >> 24) - 1
        seg = np.full(raw_seg.shape, BACKGROUND, dtype=np.int16)
        robot_px = (obj == self.body) & (raw_seg >= 0)
        seg[robot_px] = self._seg_lut[np.clip(link[robot_px], -1, len(self._seg_lut) - 2) + 1]
        seg[(raw_seg >= 0) & ~robot_px] = OTHER_OBJECT
        for body, link_idx in self._tool_seg.items():
            seg[(obj == body) & (raw_seg >= 0)] = link_idx
        depth = depth_from_buffer(np.asarray(out[3], dtype=np.float64).reshape(intr.height, intr.width), s.near_m, s.far_m)
        depth[raw_seg < 0] = np.inf
        image = np.asarray(out[2], dtype=np.uint8).reshape(intr.height, intr.width, 4)[..., :3] if rgb else None
        return Rendered(image, seg, depth)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            pb.disconnect(self.client)
