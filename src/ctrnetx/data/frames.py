"""Read synthetic frame datasets (see `synth_writer`) as training samples for the keypoint network.

Each sample is resized to the network input size; keypoint pixels follow the resize exactly
(pixel-centre convention) and any augmentation. A keypoint set the dataset was not generated with
is labelled on the fly from the stored joints, camera and segmentation (`data.relabel`).
"""

from __future__ import annotations

import glob
import json
import os

import cv2
import numpy as np
import torch

from ctrnetx.data.augment import AugmentConfig, augment_sample
from ctrnetx.data.episode import resolved_robot_ref
from ctrnetx.data.io import read_image, read_mask
from ctrnetx.data.relabel import derive_keypoint_labels
from ctrnetx.errors import InputError
from ctrnetx.geometry.intrinsics import in_image, rescale_pixels
from ctrnetx.robot.model import Robot
from ctrnetx.robot.spec import load_robot


def list_frames(folders: list[str]) -> list[str]:
    """Metadata files (`*.json`) of all complete frames in the given dataset folders (sorted)."""
    out = []
    for folder in folders:
        if not os.path.exists(os.path.join(folder, "dataset.json")):
            raise InputError(f"{folder} is not a synthetic dataset (no dataset.json); make one with `ctrnetx synth`")
        out.extend(sorted(glob.glob(os.path.join(folder, "frames", "*", "[0-9]*.json"))))
        for ep in sorted(glob.glob(os.path.join(folder, "episodes", "episode_*[0-9]"))):
            out.append(os.path.join(ep, "ground_truth.json"))
    return out


def resize_uv(uv: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Pixel coordinates after resizing an image by (sx, sy), pixel centres at integers."""
    return rescale_pixels(uv, sx, sy)


class FrameDataset(torch.utils.data.Dataset):
    """Items: image `(3, H, W)` float [0,1], uv `(K, 2)` input px, weight/in-frame/visible `(K,)`
    (`in_frame` = where the target has a peak: with `occluded_target="none"` hidden points get none),
    mask `(1, H, W)` float, parts `(P,)` float (visible labels)."""

    def __init__(self, meta_files: list[str], keypoint_set: str, part_names: list[str], input_size: tuple[int, int], augment: AugmentConfig | None = None, seed: int = 0, occluded_weight: float = 0.3, occluded_target: str = "peak"):
        if occluded_target not in ("peak", "none"):
            raise ValueError(f"occluded_target must be 'peak' or 'none', got {occluded_target!r}")
        self.occluded_target = occluded_target
        self.items = [m for m in meta_files if not m.endswith("ground_truth.json")]
        self.keypoint_set = keypoint_set
        self.part_names = part_names
        self.width, self.height = input_size
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.occluded_weight = occluded_weight
        self._robots: dict[str, Robot] = {}

    def _robot_of(self, meta_path: str) -> Robot:
        """The robot of the dataset that holds `meta_path` (OUT/frames/SSS/NNNNNN.json)."""
        manifest = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(meta_path))), "dataset.json")
        if manifest not in self._robots:
            with open(manifest) as f:
                self._robots[manifest] = load_robot(resolved_robot_ref(json.load(f)["robot"], os.path.dirname(manifest)))
        return self._robots[manifest]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        meta_path = self.items[i]
        with open(meta_path) as f:
            meta = json.load(f)
        stem = meta_path[: -len(".json")]
        rgb = read_image(stem + ".jpg")
        seg = read_mask(stem + "_seg.png")
        mask = ((seg > 0) & (seg < 255)).astype(np.float32)
        kp = meta["keypoints"].get(self.keypoint_set)
        if kp is None:
            kp = derive_keypoint_labels(self._robot_of(meta_path), meta, seg, self.keypoint_set)
        uv = np.asarray(kp["uv"], dtype=np.float64)
        in_frame = np.asarray(kp["in_frame"], dtype=bool)
        occluded = np.asarray(kp["occluded"], dtype=bool)
        h, w = rgb.shape[:2]
        sx, sy = self.width / w, self.height / h
        if (w, h) != (self.width, self.height):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
            mask = cv2.resize(mask, (self.width, self.height), interpolation=cv2.INTER_AREA)
            uv = resize_uv(uv, sx, sy)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, i])
            rgb, mask, uv = augment_sample(rng, rgb, mask, uv, self.augment)
        inside = in_image(uv, self.width, self.height)
        in_frame = in_frame & inside
        visible = in_frame & ~occluded
        weight = np.where(visible, 1.0, np.where(in_frame, self.occluded_weight, 1.0))  # out of frame: learn "no peak"
        target = visible if self.occluded_target == "none" else in_frame  # hidden points: a peak, or learn "no peak"
        parts = np.array([float(meta["parts"].get(p, {}).get("visible", False)) for p in self.part_names], dtype=np.float32)
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0,
            "uv": torch.from_numpy(np.nan_to_num(uv, nan=-1e4, posinf=-1e4, neginf=-1e4)).float(),
            "in_frame": torch.from_numpy(target),
            "visible": torch.from_numpy(visible),
            "weight": torch.from_numpy(weight).float(),
            "mask": torch.from_numpy(mask)[None],
            "parts": torch.from_numpy(parts),
            "scale": torch.tensor([sx, sy], dtype=torch.float32),
        }
