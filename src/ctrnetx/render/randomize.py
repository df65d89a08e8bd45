"""Domain randomisation: appearance, lighting, backgrounds, clutter and image degradations.

Every knob lives in a dataclass with defaults chosen to cover real cameras and labs; `sample_*`
functions draw one setting from a `numpy.random.Generator`, so a seed fixes everything.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field

import cv2
import numpy as np

from ctrnetx.errors import InputError

Range = tuple[float, float]


@dataclass
class AppearanceConfig:
    p_original_colors: float = 0.45  # keep the mesh materials (tinted); else random colours per link
    tint: float = 0.25  # max per-channel tint of the original colours
    p_textured_link: float = 0.15  # chance per link of a procedural texture
    p_hide_tool: float = 0.15  # robot without its gripper
    p_stand_in_tool: float = 0.35  # gripper replaced by random boxes / cylinders (other grippers)
    tool_opening: Range = (0.0, 0.04)  # value of the tool's joints (m), e.g. Panda finger opening
    # chance of a plate mounted on the flange next to whatever tool is there (a calibration board,
    # a bracket, a wrist camera's mount): flat, 4-16 cm, often printed with a board pattern
    # (`board_image`). It hides the hand and the last links in part, as such mounts do. 0: none
    # (and no extra random draw, so a seed gives the scenes it gave before).
    p_tool_attachment: float = 0.0


@dataclass
class LightingConfig:
    ambient: Range = (0.25, 0.85)
    diffuse: Range = (0.1, 0.75)
    specular: Range = (0.0, 0.5)
    color_jitter: float = 0.25
    p_shadow: float = 0.3
    distance: Range = (1.5, 5.0)


@dataclass
class BackgroundConfig:
    photo_dir: str | None = None  # a folder of the user's own photos; used with probability p_photo
    p_photo: float = 0.7
    p_builtin_photo: float = 0.35  # real photos shipped with scikit-image, when no folder is given
    num_textures: int = 24  # procedural texture pool per worker (tables, props, links)


@dataclass
class ClutterConfig:
    p_table: float = 0.75
    table_height_m: Range = (-0.02, 0.0)  # top surface, base frame
    table_tile_m: Range = (0.25, 1.2)  # side of one texture repeat on the table
    num_distractors: tuple[int, int] = (0, 6)
    p_occluder: float = 0.35  # chance that one distractor is put between camera and robot
    size_m: Range = (0.02, 0.15)
    # chance of a mount under the robot's base, as real arms stand on adapter plates, cross-shaped
    # feet, discs or pedestals, often of another colour than the robot (`SampleMaker._base_mount`):
    # a plate or disc 1-4 cm thick and 20-60 cm across, a cross of two bars, or a column down to
    # the floor; a table then lies at the mount's foot. 0: none (and no extra random draw, so a
    # seed gives the scenes it gave before).
    p_base_mount: float = 0.0


@dataclass
class ImageConfig:
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.4
    hue_deg: float = 8.0
    p_blur: float = 0.35
    blur_sigma_px: Range = (0.3, 1.6)
    p_motion_blur: float = 0.1
    noise_std: Range = (0.0, 8.0)
    p_jpeg: float = 0.6
    jpeg_quality: tuple[int, int] = (35, 95)


@dataclass
class CameraConfig:
    hfov_deg: Range = (45.0, 95.0)
    # full views (`scenes.camera_full`): the share of the image the robot's link origins span
    full_fill: Range = (0.35, 0.9)
    aspect_jitter: float = 0.01  # fy / fx - 1
    principal_jitter: float = 0.04  # fraction of the image size
    # partial views (`scenes.camera_partial`): distance from the camera to the point it aims at (m)
    partial_distance_m: Range = (0.35, 1.2)
    # share of partial views aimed at the tool's end, from partial_tool_distance_m: the hand fills
    # the image and the base is small or gone, as with a camera close to the work
    p_partial_aim_tool: float = 0.0
    partial_tool_distance_m: Range = (0.25, 0.5)


@dataclass
class Randomization:
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    background: BackgroundConfig = field(default_factory=BackgroundConfig)
    clutter: ClutterConfig = field(default_factory=ClutterConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def random_color(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour in [0, 1] biased towards the greys, whites and dark tones of robots and labs."""
    kind = rng.random()
    if kind < 0.4:
        g = rng.uniform(0.05, 1.0)
        return np.clip(g + rng.normal(0, 0.04, 3), 0, 1)
    hsv = np.uint8([[[rng.integers(0, 180), rng.integers(30, 255), rng.integers(40, 255)]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0] / 255.0


# ---------------------------------------------------------------------- procedural images
def _smooth_noise(rng: np.random.Generator, h: int, w: int, scale: int) -> np.ndarray:
    """Smooth noise `(h, w, 3)` float32 in about [0, 1]: a coarse random grid, upsampled."""
    small = rng.random((max(2, h // scale), max(2, w // scale), 3)).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _ramp(h: int, w: int, angle: float) -> np.ndarray:
    """`(h, w)` float32 linear ramp `(cos(angle) x + sin(angle) y) / max(h, w)`."""
    x = np.arange(w, dtype=np.float32) * np.float32(np.cos(angle) / max(h, w))
    y = np.arange(h, dtype=np.float32) * np.float32(np.sin(angle) / max(h, w))
    return y[:, None] + x[None, :]


def board_image(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A printed target `(H, W, 3)` uint8 as labs mount on robots: a checkerboard, a grid of
    random binary markers or a grid of dots, dark on a light margin."""
    dark = np.array(random_color(rng) * 0.25 * 255, np.float32)
    light = np.array(255 - random_color(rng) * 40, np.float32)
    img = np.empty((height, width, 3), np.float32)
    img[:] = light
    margin = int(rng.integers(0, max(1, min(width, height) // 8)))
    inner = img[margin : height - margin, margin : width - margin]
    h, w = inner.shape[:2]
    rows, cols = int(rng.integers(3, 10)), int(rng.integers(3, 12))
    gy, gx = np.mgrid[0:h, 0:w]
    cy, cx = gy * rows // max(h, 1), gx * cols // max(w, 1)
    kind = rng.random()
    if kind < 0.5:
        inner[(cy + cx) % 2 == 0] = dark
    elif kind < 0.8:
        bits = rng.random((rows, cols)) < 0.5
        bits[[0, -1], :] = True
        bits[:, [0, -1]] = True
        inner[bits[cy, cx]] = dark
    else:
        fy, fx = (gy * rows / max(h, 1)) % 1 - 0.5, (gx * cols / max(w, 1)) % 1 - 0.5
        inner[fy**2 + fx**2 < rng.uniform(0.04, 0.12)] = dark
    return img.astype(np.uint8)


def procedural_image(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A cluttered random image `(H, W, 3)` uint8: noise layers, gradients, shapes, stripes, lines."""
    h, w = height, width
    base = random_color(rng).astype(np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    kind = rng.random()
    if kind < 0.35:
        for scale in rng.choice([4, 8, 16, 32, 64], size=2, replace=False):
            layer = _smooth_noise(rng, h, w, int(scale))
            layer *= (random_color(rng) * 1.5).astype(np.float32)
            img = cv2.addWeighted(img, 0.55, layer, 0.45, 0.0)
    elif kind < 0.55:
        t = _ramp(h, w, rng.uniform(0, np.pi))[..., None]
        img = img + (random_color(rng).astype(np.float32) - base) * t
    elif kind < 0.7:
        period = rng.integers(4, 40)
        gy, gx = np.mgrid[0:h, 0:w]
        ang = rng.uniform(0, np.pi)
        stripes = ((np.cos(ang) * gx + np.sin(ang) * gy) // period) % 2
        if rng.random() < 0.5:
            stripes = ((gx // period) + (gy // period)) % 2
        img[stripes == 0] = random_color(rng)
    out = cv2.convertScaleAbs(img, alpha=255.0)  # saturating float -> uint8 (values are >= 0)
    for _ in range(int(rng.integers(0, 25))):  # clutter
        color = tuple(int(c) for c in (random_color(rng) * 255))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        s = int(rng.integers(3, max(4, max(h, w) // 3)))
        shape = rng.random()
        if shape < 0.4:
            cv2.rectangle(out, (x, y), (x + s, y + int(s * rng.uniform(0.3, 2))), color, -1)
        elif shape < 0.7:
            cv2.ellipse(out, (x, y), (s // 2, max(1, int(s * rng.uniform(0.2, 1)) // 2)), float(rng.uniform(0, 180)), 0, 360, color, -1)
        elif shape < 0.9:
            cv2.line(out, (x, y), (int(rng.integers(0, w)), int(rng.integers(0, h))), color, int(rng.integers(1, 6)))
        else:
            pts = rng.integers(0, [w, h], size=(int(rng.integers(3, 7)), 2)).astype(np.int32)
            cv2.fillPoly(out, [pts], color)
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 3.0)))
    return out


# Real photographs that ship inside the scikit-image wheel (indoor scenes, textures, objects).
BUILTIN_PHOTO_NAMES = (
    "astronaut.png", "brick.png", "camera.png", "chelsea.png", "coffee.png", "coins.png", "grass.png",
    "gravel.png", "motorcycle_left.png", "motorcycle_right.png", "rocket.jpg", "page.png",
    "clock_motion.png", "text.png", "hubble_deep_field.jpg", "color.png",
)


def builtin_photos() -> list[str]:
    """Paths of the real photos bundled with scikit-image. Raises `InputError` when it is not
    installed (a dependency of ctrnetx), rather than quietly rendering without photo backgrounds."""
    try:
        import skimage
    except ImportError:
        raise InputError("the built-in photo backgrounds need scikit-image (pip install scikit-image); or pass --backgrounds DIR, or set background.p_photo to 0") from None
    folder = os.path.join(os.path.dirname(skimage.__file__), "data")
    return [os.path.join(folder, n) for n in BUILTIN_PHOTO_NAMES if os.path.exists(os.path.join(folder, n))]


def list_photos(folder: str | None) -> list[str]:
    """Image files in a folder (sorted); the built-in photos when `folder` is None."""
    if not folder:
        return builtin_photos()
    exts = (".jpg", ".jpeg", ".png", ".bmp")
    return sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.lower().endswith(exts))


@functools.lru_cache(maxsize=128)
def _read_photo(path: str, max_height: int) -> np.ndarray | None:
    """A photo as BGR uint8, shrunk to at most `max_height` rows (crops never need more), cached."""
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is not None and img.shape[0] > max_height:
        scale = max_height / img.shape[0]
        img = cv2.resize(img, (max(1, round(img.shape[1] * scale)), max_height), interpolation=cv2.INTER_AREA)
    if img is not None:
        img.setflags(write=False)
    return img


def background_image(rng: np.random.Generator, width: int, height: int, photos: list[str], cfg: BackgroundConfig) -> np.ndarray:
    """A background `(H, W, 3)` uint8: a random crop of a user photo, else a procedural image."""
    p = cfg.p_photo if cfg.photo_dir else cfg.p_builtin_photo
    if photos and rng.random() < p:
        # the smallest crop is 0.4 of the photo's height: keep 2.5x the output height for it
        img = _read_photo(photos[int(rng.integers(len(photos)))], int(2.5 * height) + 1)
        if img is not None:
            hue_shift = int(rng.integers(0, 180)) if rng.random() < 0.5 else 0  # recolour: colour casts
            h, w = img.shape[:2]
            s = rng.uniform(0.4, 1.0)
            ch, cw = max(8, int(h * s)), max(8, int(min(w, h * s * width / height)))
            y, x = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, max(1, w - cw + 1)))
            crop = img[y : y + ch, x : x + cw]
            if rng.random() < 0.5:
                crop = crop[:, ::-1]
            out = cv2.resize(np.ascontiguousarray(crop), (width, height), interpolation=cv2.INTER_AREA)
            if hue_shift:
                hsv = cv2.cvtColor(out, cv2.COLOR_BGR2HSV)
                hsv[..., 0] = (hsv[..., 0].astype(np.int16) + hue_shift) % 180
                out = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
            return cv2.cvtColor(out, cv2.COLOR_BGR2RGB)
    # procedural backgrounds are drawn at half resolution: 4x cheaper, and as soft as an
    # out-of-focus background
    small = procedural_image(rng, max(8, width // 2), max(8, height // 2))
    return cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


# ---------------------------------------------------------------------- image degradations
def _colour_jitter(rgb: np.ndarray, rng: np.random.Generator, cfg: ImageConfig) -> np.ndarray:
    """Brightness, contrast about the image mean, saturation and white balance on `(H, W, 3)` uint8.

    All four are linear in the colour, so they are applied as one affine map (saturating to 0-255).
    """
    brightness = 1 + rng.uniform(-cfg.brightness, cfg.brightness)
    contrast = 1 + rng.uniform(-cfg.contrast, cfg.contrast)
    saturation = 1 + rng.uniform(-cfg.saturation, cfg.saturation)
    white_balance = 1 + rng.normal(0, 0.04, 3)
    mean = brightness * float(np.mean(cv2.mean(rgb)[:3]))
    to_grey = np.full((3, 3), 1 / 3)
    S = saturation * np.eye(3) + (1 - saturation) * to_grey
    M = np.zeros((3, 4))
    M[:, :3] = white_balance[:, None] * S * (brightness * contrast)
    M[:, 3] = white_balance * mean * (1 - contrast)
    return cv2.transform(rgb, M)


def degrade_image(rgb: np.ndarray, rng: np.random.Generator, cfg: ImageConfig) -> np.ndarray:
    """Colour jitter, blur, sensor noise and JPEG artefacts on an `(H, W, 3)` uint8 image."""
    img = _colour_jitter(np.ascontiguousarray(rgb), rng, cfg)
    if cfg.hue_deg > 0:
        shift = int(rng.uniform(-cfg.hue_deg, cfg.hue_deg) / 2)
        lut = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, 1)
        lut[:180, 0] = (np.arange(180) + shift) % 180
        img = cv2.cvtColor(cv2.LUT(cv2.cvtColor(img, cv2.COLOR_RGB2HSV), lut[:, None, :]), cv2.COLOR_HSV2RGB)
    if rng.random() < cfg.p_blur:
        img = cv2.GaussianBlur(img, (0, 0), _u(rng, cfg.blur_sigma_px))
    if rng.random() < cfg.p_motion_blur:
        k = int(rng.integers(3, 9))
        kernel = np.zeros((k, k), np.float32)
        kernel[k // 2] = 1.0 / k
        M = cv2.getRotationMatrix2D((k / 2 - 0.5, k / 2 - 0.5), float(rng.uniform(0, 180)), 1.0)
        kernel = cv2.warpAffine(kernel, M, (k, k))
        img = cv2.filter2D(img, -1, kernel / max(kernel.sum(), 1e-6))
    std = _u(rng, cfg.noise_std)  # 0-255 units
    if std > 0:
        noise = np.empty(img.shape, np.int16)
        cv2.setRNGSeed(int(rng.integers(2**31)))  # OpenCV's generator, seeded from ours: same seed, same noise
        cv2.randn(noise, (0.0, 0.0, 0.0), (std, std, std))
        img = cv2.add(img, noise, dtype=cv2.CV_8U)
    if rng.random() < cfg.p_jpeg:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            img = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return img
