"""Would a second stage that looks again at each keypoint on a small crop at full resolution be
more precise than the keypoint network alone? A feasibility probe, not part of the pipeline.

    python bench/crop_refiner.py --train D [--train D ...] --heldout D [--heldout D ...] [--episode EP] [--minutes 20] [--model M] [--crop 32] [--channels 16] [--save F]

For every visible keypoint whose first-stage detection (the shipped network, DARK) is confident
(>= the pipeline's threshold) and lies within `crop / 2 - 4` px of its label, a `crop` x `crop`
px window of the stored image (320x240 for `ctrnetx synth` frames) is cut around the detection,
with the first stage's heatmap of that keypoint resampled to it as a fourth channel. A small
network (two resolutions, keypoint identity as a per-channel bias at both, a spatial soft-argmax) is trained for `--minutes` on 2 CPU threads to predict where in the window the label
lies; training windows are re-centred by up to 4 px at random. On the held-out frames' windows
it prints the first stage's error and the refined one (median, p90, PCK@3) per part. The windows
are those where the first stage was already within reach: what it measures is fine precision,
not gross errors.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import dataset_robot, episode_name, frame_labels, reference_projections  # noqa: E402

from ctrnetx.codecs.heatmap import HeatmapCodec  # noqa: E402
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.data.frames import list_frames
from ctrnetx.data.io import read_image, read_mask
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.models.inference import inference_model
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig
from ctrnetx.pipeline.detect import network_input_size, prepare
from ctrnetx.geometry.intrinsics import rescale_pixels
from ctrnetx.robot.spec import load_robot

JITTER_PX = 4
BATCH = 16
STEP_BATCH = 128


def dataset_batches(model, folders: list[str]):
    """Batches of synthetic frames: `(images, labels (B, K, 2) px, usable (B, K))`, usable =
    the label is visible (in the frame, not hidden)."""
    files = [f for f in list_frames(folders) if not f.endswith("ground_truth.json")]
    robots: dict = {}
    for start in range(0, len(files), BATCH):
        chunk = files[start: start + BATCH]
        images, labels, usable = [], [], []
        for f in chunk:
            with open(f) as fh:
                meta = json.load(fh)
            images.append(read_image(f[: -len(".json")] + ".jpg"))
            robot = dataset_robot(f, robots)
            uv, in_frame, occluded = frame_labels(robot, meta, read_mask(f[: -len(".json")] + "_seg.png"), model.cfg.keypoint_set)
            labels.append(uv)
            usable.append(in_frame & ~occluded)
        print(f"  {start + len(chunk)} / {len(files)} frames", file=sys.stderr, end="\r")
        yield images, np.stack(labels), np.stack(usable)
    print(file=sys.stderr)


def episode_batches(model, path: str):
    """Batches of an episode's frames with the reference pose's projections as labels; usable =
    the projection is in the frame (hidden points included: a real frame has no depth test)."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    ref, inside = reference_projections(robot, robot.keypoint_set(model.cfg.keypoint_set), ep, T_true)
    for start in range(0, len(ep), BATCH):
        idx = range(start, min(len(ep), start + BATCH))
        yield [read_image(ep.image_path(i)) for i in idx], ref[start: idx.stop], inside[start: idx.stop]


def collect_windows(model, batches, crop: int, min_confidence: float) -> dict:
    """Windows around confident first-stage detections whose label is usable and within reach:
    `patch (N, 4, crop + 2J, crop + 2J)` in 0-255 (RGB and the first stage's heatmap of the
    keypoint; J = JITTER_PX, a margin for re-centring), `target (N, 2)` label minus window
    centre px, `first (N, 2)` detection minus window centre px, `keypoint (N,)` index."""
    cfg = model.cfg
    codec = HeatmapCodec(cfg.stride, cfg.sigma_px)
    half = crop // 2 + JITTER_PX
    reach = crop / 2 - JITTER_PX
    out = {"patch": [], "target": [], "first": [], "keypoint": []}
    net = inference_model(model)
    for images, labels, usable in batches:
        h, w = images[0].shape[:2]
        size = network_input_size(model, w, h)
        with torch.no_grad():
            hm = net(prepare(images, size)).heatmaps.float()
        uv, conf = codec.decode(hm, "dark")
        uv = rescale_pixels(uv.numpy().astype(np.float64), w / size[0], h / size[1])
        conf = conf.numpy()
        hm_img = F.interpolate(hm, size=(h, w), mode="bilinear", align_corners=False).clamp(0, 1).numpy()  # (B, K, h, w)
        for j in range(len(images)):
            padded = cv2.copyMakeBorder(images[j], half, half, half, half, cv2.BORDER_REPLICATE)
            for k in np.nonzero(usable[j] & (conf[j] >= min_confidence))[0]:
                if np.max(np.abs(uv[j, k] - labels[j, k])) > reach:
                    continue
                cu, cv_ = int(round(uv[j, k, 0])), int(round(uv[j, k, 1]))
                if not (0 <= cu < w and 0 <= cv_ < h):
                    continue
                rgb = padded[cv_: cv_ + 2 * half, cu: cu + 2 * half]
                heat = np.zeros((2 * half, 2 * half), np.float32)
                y0, x0 = cv_ - half, cu - half
                ys, xs = slice(max(0, y0), min(h, y0 + 2 * half)), slice(max(0, x0), min(w, x0 + 2 * half))
                heat[ys.start - y0: ys.stop - y0, xs.start - x0: xs.stop - x0] = hm_img[j, k, ys, xs]
                out["patch"].append(np.concatenate([rgb.astype(np.float32), 255 * heat[..., None]], axis=2).transpose(2, 0, 1))
                out["target"].append(labels[j, k] - (cu, cv_))
                out["first"].append(uv[j, k] - (cu, cv_))
                out["keypoint"].append(k)
    return {"patch": torch.from_numpy(np.stack(out["patch"])), "target": torch.tensor(np.array(out["target"]), dtype=torch.float32),
            "first": torch.tensor(np.array(out["first"]), dtype=torch.float32), "keypoint": torch.tensor(out["keypoint"])}


class CropRefiner(nn.Module):
    """`(B, 4, S, S)` windows (RGB + first-stage heatmap, 0-255) and keypoint indices `(B,)` ->
    offsets `(B, 2)` px from the window's centre (a spatial soft-argmax over the keypoint's map)."""

    def __init__(self, num_keypoints: int, c: int = 16):
        super().__init__()
        self.c1 = nn.Sequential(nn.Conv2d(4, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True), nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True))
        self.c2 = nn.Sequential(nn.Conv2d(c, 2 * c, 3, padding=1), nn.BatchNorm2d(2 * c), nn.ReLU(inplace=True), nn.Conv2d(2 * c, 2 * c, 3, padding=1), nn.BatchNorm2d(2 * c), nn.ReLU(inplace=True))
        self.c3 = nn.Sequential(nn.Conv2d(2 * c, 2 * c, 3, padding=1), nn.BatchNorm2d(2 * c), nn.ReLU(inplace=True))
        self.identity = nn.Embedding(num_keypoints, c)
        self.identity_deep = nn.Embedding(num_keypoints, 2 * c)
        self.head = nn.Sequential(nn.Conv2d(3 * c, c, 1), nn.ReLU(inplace=True), nn.Conv2d(c, 1, 3, padding=1))
        self.log_beta = nn.Parameter(torch.tensor(0.0))

    def forward(self, patch: torch.Tensor, keypoint: torch.Tensor) -> torch.Tensor:
        x = patch / 255.0
        f1 = self.c1(x) + self.identity(keypoint)[:, :, None, None]
        f2 = self.c2(F.max_pool2d(f1, 2)) + self.identity_deep(keypoint)[:, :, None, None]
        f3 = F.interpolate(self.c3(F.max_pool2d(f2, 2)), size=f2.shape[-2:], mode="bilinear", align_corners=False) + f2
        up = F.interpolate(f3, size=f1.shape[-2:], mode="bilinear", align_corners=False)
        maps = self.head(torch.cat([f1, up], 1))
        logits = maps[:, 0] * self.log_beta.exp()  # (B, S, S)
        s = logits.shape[-1]
        p = torch.softmax(logits.flatten(1), 1).view_as(logits)
        grid = torch.arange(s, dtype=torch.float32) - (s - 1) / 2
        return torch.stack([(p.sum(1) * grid).sum(1), (p.sum(2) * grid).sum(1)], 1)


def cut(patch: torch.Tensor, crop: int, shift: torch.Tensor) -> torch.Tensor:
    """`crop` x `crop` windows from the padded ones, moved by integer `shift (B, 2)` px."""
    m = (patch.shape[-1] - crop) // 2
    idx = torch.arange(crop)
    cols = (m + shift[:, 0:1] + idx[None]).clamp(0, patch.shape[-1] - 1)  # (B, crop)
    rows = (m + shift[:, 1:2] + idx[None]).clamp(0, patch.shape[-2] - 1)
    b = torch.arange(len(patch))[:, None, None]
    return patch.permute(0, 2, 3, 1)[b, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


def stats(err: np.ndarray) -> str:
    return f"{np.median(err):.2f} | {np.percentile(err, 90):.2f} | {np.mean(err < 3):.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--train", action="append", required=True)
    ap.add_argument("--heldout", action="append", required=True)
    ap.add_argument("--model", default=None)
    ap.add_argument("--minutes", type=float, default=20.0)
    ap.add_argument("--crop", type=int, default=32)
    ap.add_argument("--channels", type=int, default=16, help="channels at full resolution (twice that below)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episode", action="append", default=[], help="episodes with ground_truth.json to score on too (their reference projections as labels)")
    ap.add_argument("--save", default=None, help="write the trained refiner here (safetensors)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    torch.manual_seed(args.seed)
    model = load_model(args.model)
    thr = CalibrationConfig().confidence_threshold
    t0 = time.perf_counter()
    train = collect_windows(model, dataset_batches(model, args.train), args.crop, thr)
    held = {"held-out frames": collect_windows(model, dataset_batches(model, args.heldout), args.crop, thr)}
    for path in [p for d in args.episode for p in find_episodes(d)]:
        held[episode_name(path)] = collect_windows(model, episode_batches(model, path), args.crop, thr)
    print(f"windows: {len(train['target'])} training, " + ", ".join(f"{len(v['target'])} {k}" for k, v in held.items()) + f" ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    net = CropRefiner(model.cfg.num_keypoints, args.channels)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    rng = np.random.default_rng(args.seed)
    t1, step = time.perf_counter(), 0
    budget = 60 * args.minutes
    while time.perf_counter() - t1 < budget:
        lr = 2e-3 * 0.5 * (1 + np.cos(np.pi * min(1.0, (time.perf_counter() - t1) / budget)))
        for g in opt.param_groups:
            g["lr"] = lr
        i = torch.from_numpy(rng.integers(0, len(train["target"]), STEP_BATCH))
        shift = torch.from_numpy(rng.integers(-JITTER_PX, JITTER_PX + 1, (STEP_BATCH, 2)))
        pred = net(cut(train["patch"][i], args.crop, shift), train["keypoint"][i])
        loss = F.smooth_l1_loss(pred, train["target"][i] - shift.float())
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 200 == 0:
            print(f"  step {step}, loss {loss.item():.3f}, {time.perf_counter() - t1:.0f} s", file=sys.stderr)
    net.eval()
    if args.save:
        save_file(net.state_dict(), args.save)
    names = model.cfg.keypoint_names
    parts = {"base": ("base_", "link1_"), "arm": ("link2_", "link3_", "link4_", "link5_"), "end effector": ("link6_", "link7_")}
    print(f"crop {args.crop} px, {args.channels} channels, {step} steps of {STEP_BATCH} in {args.minutes:g} min, {len(train['target'])} training windows\n")
    print("| windows | count | first stage: median / p90 px / PCK@3 | refined: median / p90 px / PCK@3 |")
    print("|---|---|---|---|")
    for name, h in held.items():
        with torch.no_grad():
            zero = torch.zeros(len(h["target"]), 2, dtype=torch.long)
            pred = torch.cat([net(cut(h["patch"][s: s + 512], args.crop, zero[s: s + 512]), h["keypoint"][s: s + 512]) for s in range(0, len(zero), 512)])
        first = (h["first"] - h["target"]).norm(dim=1).numpy()
        refined = (pred - h["target"]).norm(dim=1).numpy()
        print(f"| {name}, all | {len(first)} | {stats(first)} | {stats(refined)} |")
        kp = h["keypoint"].numpy()
        for part, prefixes in parts.items():
            m = np.array([names[k].startswith(prefixes) for k in kp])
            if m.any():
                print(f"| {name}, {part} | {int(m.sum())} | {stats(first[m])} | {stats(refined[m])} |")

if __name__ == "__main__":
    main()
