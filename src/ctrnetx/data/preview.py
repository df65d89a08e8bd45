"""A preview grid of synthetic samples: keypoints coloured by part (hollow = occluded) and the
robot mask outlined, with the visible parts written on each tile."""

from __future__ import annotations

import glob
import json
import os

import numpy as np

from ctrnetx.data.io import read_image, read_mask, write_image
from ctrnetx.render.draw import (
    draw_keypoints,
    draw_mask_outline,
    image_grid,
    part_color,
    put_label,
)


def _tile(img: np.ndarray, robot_mask: np.ndarray, meta: dict, set_name: str, part_names: list[str]) -> np.ndarray:
    out = draw_mask_outline(img, robot_mask, (255, 255, 0))
    kp = meta["keypoints"][set_name]
    parts = meta.get("keypoint_parts") or []
    colors = [part_color(part_names.index(p)) if p in part_names else (255, 255, 255) for p in parts] or [(255, 0, 0)] * len(kp["uv"])
    uv = np.asarray(kp["uv"], dtype=np.float64)
    uv[~np.asarray(kp["in_frame"])] = np.nan
    out = draw_keypoints(out, uv, colors, hollow=np.asarray(kp["occluded"]))
    vis = [p for p, d in meta["parts"].items() if d["visible"]]
    return put_label(out, "visible: " + (", ".join(vis) if vis else "none"))


def write_preview(dataset: str, out_path: str, count: int = 16, set_name: str = "ctrnetx") -> str:
    """Draw the first `count` samples of a synthetic dataset into one PNG grid; returns its path."""
    with open(os.path.join(dataset, "dataset.json")) as f:
        manifest = json.load(f)
    part_names = list(manifest["parts"])
    kp_parts = manifest["keypoint_sets"][set_name]["parts"]
    tiles = []
    if manifest["regime"] == "episode":
        for ep in sorted(glob.glob(os.path.join(dataset, "episodes", "episode_*[0-9]"))):
            with open(os.path.join(ep, "ground_truth.json")) as f:
                gt = json.load(f)
            step = max(1, len(gt["frames"]) // 4)
            for fr in gt["frames"][::step][:4]:
                stem = os.path.splitext(fr["image"])[0]
                tiles.append(_tile(read_image(os.path.join(ep, "images", fr["image"])), read_mask(os.path.join(ep, "masks", stem + ".png")) > 0, {**fr, "keypoint_parts": kp_parts}, set_name, part_names))
            if len(tiles) >= count:
                break
    else:
        for meta_path in sorted(glob.glob(os.path.join(dataset, "frames", "*", "*.json")))[:count]:
            with open(meta_path) as f:
                meta = json.load(f)
            stem = meta_path[: -len(".json")]
            seg = read_mask(stem + "_seg.png")
            tiles.append(_tile(read_image(stem + ".jpg"), (seg > 0) & (seg < 255), {**meta, "keypoint_parts": kp_parts}, set_name, part_names))
    write_image(out_path, image_grid(tiles[:count], cols=4))
    return out_path
