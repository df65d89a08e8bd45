"""Pre-training the keypoint network on synthetic frames (`ctrnetx train keypoints`).

Loss per frame: heatmap MSE (visible keypoints weight 1; occluded in-frame ones `occluded_weight`,
with an all-zero target by default (`occluded_target="none"`: a hidden point is not guessed) or
the Gaussian one (`"peak"`); out-of-frame ones weight 1 with an all-zero target, so they learn
"no peak"), binary cross-entropy on the robot mask and on the part-visibility labels.

Writes to OUT: `config.json` (resolved settings), `checkpoint.pt` (model, optimiser, step; for
resume), `model.safetensors` (latest weights) and `best.safetensors` (best validation), and
`metrics.jsonl`. Re-running the same command resumes from `checkpoint.pt`.

With `ema_decay > 0` the run also keeps an exponential moving average of the weights and
BatchNorm statistics (`WeightAverage`), validates it beside the trained weights and writes it to
`ema.safetensors`; `best.safetensors` is then whichever of the two validated best (its metadata
says which). The average is a model soup along the run's own path: the earlier shipped models
that transferred best to real frames were averages of two runs.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.data.augment import AugmentConfig
from ctrnetx.data.frames import FrameDataset, list_frames
from ctrnetx.errors import InputError
from ctrnetx.models.keypoint_net import KeypointNet, KeypointNetConfig
from ctrnetx.models.store import load_model, save_model
from ctrnetx.robot.spec import load_robot
from ctrnetx.train.run_folder import RunFolder


@dataclass
class TrainKeypointsConfig:
    data: list[str]
    out: str
    robot: str = "panda"
    keypoint_set: str = "ctrnetx"
    input_width: int = 256
    input_height: int = 192
    sigma_px: float = 8.0  # 2 heatmap cells, as in DARK
    batch_size: int = 8
    steps: int = 4000
    lr: float = 1.5e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 150
    heatmap_weight: float = 100.0
    mask_weight: float = 0.5
    part_weight: float = 0.2
    occluded_weight: float = 0.3
    occluded_target: str = "none"  # hidden in-frame keypoints: "none" teaches no peak there (v3 on), "peak" a peak (v1, v2)
    val_frames: int = 300
    val_every: int = 500
    checkpoint_every: int = 100
    pretrained: bool = True
    init: str | None = None  # start from this model's weights (keypoints matched by name)
    # train the decoder and heads only: the backbone's weights and BatchNorm statistics stay as
    # initialised (for continuing a model on new renders without moving its image features)
    freeze_backbone: bool = False
    bf16: bool = False  # bf16 autocast; measured slower than fp32 for depthwise convolutions on AVX2 CPUs
    loader_workers: int = 1
    # decay per step of the weight average (0: none); 0.999 averages about the last 1,000 steps
    ema_decay: float = 0.0
    seed: int = 0
    augment: AugmentConfig = field(default_factory=AugmentConfig)


class WeightAverage:
    """Exponential moving average of a network's floating-point parameters and buffers:
    `avg <- decay * avg + (1 - decay) * current` after every step; integer buffers (BatchNorm's
    batch counts) are copied. `model` is a copy of the network that holds the average."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay  # in (0, 1); `train_keypoints` checks the setting before the run starts
        self.model = copy.deepcopy(model)
        for p in self.model.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        own = self.model.state_dict()
        for name, value in model.state_dict().items():
            if value.is_floating_point():
                own[name].lerp_(value.detach(), 1.0 - self.decay)
            else:
                own[name].copy_(value)


def collate_frames(batch: list[dict]) -> dict:
    """Stack `FrameDataset`-style items into one batch (a dict of tensors with a leading batch axis)."""
    return {k: torch.stack([b[k] for b in batch]) for k in batch[0]}


def _train_mode(model: KeypointNet) -> None:
    """Training mode, except a frozen backbone (no parameter with a gradient), which keeps its
    BatchNorm statistics."""
    model.train()
    if not any(p.requires_grad for p in model.backbone.parameters()):
        model.backbone.eval()


def keypoint_loss(out, batch: dict, codec: HeatmapCodec, cfg: TrainKeypointsConfig) -> tuple[torch.Tensor, dict]:
    """Weighted heatmap MSE plus BCE on the robot mask and the parts (targets may be soft) for a
    `FrameDataset`-style batch; `cfg` gives `heatmap_weight`, `mask_weight`, `part_weight`."""
    hm = out.heatmaps.float()
    h, w = hm.shape[-2:]
    target = codec.encode(batch["uv"], batch["in_frame"], (w, h))
    per_kp = ((hm - target) ** 2).mean((-2, -1))  # (B, K)
    l_hm = (per_kp * batch["weight"]).sum(1).mean() * cfg.heatmap_weight
    mask_t = F.interpolate(batch["mask"], size=(h, w), mode="area")
    l_mask = F.binary_cross_entropy_with_logits(out.mask_logits.float(), mask_t)
    l_part = F.binary_cross_entropy_with_logits(out.part_logits.float(), batch["parts"])
    total = l_hm + cfg.mask_weight * l_mask + cfg.part_weight * l_part
    return total, {"heatmap": l_hm.item(), "mask": l_mask.item(), "part": l_part.item()}


@torch.no_grad()
def validate(model: KeypointNet, loader, codec: HeatmapCodec) -> dict:
    """Median pixel error and PCK@2/5 px (original-image pixels) on visible keypoints, per decoder;
    mask IoU and part accuracy."""
    model.eval()
    errs = {m: [] for m in ("argmax", "soft_argmax", "dark")}
    inter = union = 0.0
    part_ok, part_n = 0.0, 0
    for batch in loader:
        out = model(batch["image"].contiguous(memory_format=torch.channels_last))
        vis = batch["visible"]
        scale = batch["scale"][:, None, :]
        for m in errs:
            uv, _ = codec.decode(out.heatmaps, m)
            e = ((uv - batch["uv"]) / scale).norm(dim=-1)
            errs[m].append(e[vis])
        h, w = out.mask_logits.shape[-2:]
        mt = F.interpolate(batch["mask"], size=(h, w), mode="area") > 0.5
        mp = out.mask_logits > 0
        inter += (mt & mp).sum().item()
        union += (mt | mp).sum().item()
        part_ok += ((out.part_logits > 0).float() == batch["parts"]).float().sum().item()
        part_n += batch["parts"].numel()
    _train_mode(model)
    res = {}
    for m, lst in errs.items():
        e = torch.cat(lst) if lst else torch.zeros(0)
        res[m] = {
            "median_px": float(e.median()) if len(e) else float("nan"),
            "mean_px": float(e.mean()) if len(e) else float("nan"),
            "pck2": float((e < 2).float().mean()) if len(e) else float("nan"),
            "pck5": float((e < 5).float().mean()) if len(e) else float("nan"),
            "n": int(len(e)),
        }
    res["mask_iou"] = inter / max(union, 1.0)
    res["part_accuracy"] = part_ok / max(part_n, 1)
    return res


def apply_gradients(model: torch.nn.Module, opt: torch.optim.Optimizer, loss: torch.Tensor, max_norm: float = 5.0) -> None:
    """One optimiser step on `loss`, gradients clipped to `max_norm` (global L2)."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm)
    opt.step()


def _lr(step: int, cfg: TrainKeypointsConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    t = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def _config_dict(cfg: TrainKeypointsConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def train_keypoints(cfg: TrainKeypointsConfig, progress: bool = True) -> dict:
    """Train (or resume) and return the last validation metrics."""
    if cfg.ema_decay and not 0.0 < cfg.ema_decay < 1.0:
        raise InputError(f"--ema-decay must lie between 0 and 1 (0.999 averages about the last 1,000 steps; 0 turns it off), got {cfg.ema_decay}")
    if not cfg.sigma_px > 0:
        raise InputError(f"--sigma-px is the width of the heatmap targets in network input pixels and must be positive (8 is two heatmap cells), got {cfg.sigma_px}")
    torch.manual_seed(cfg.seed)
    robot = load_robot(cfg.robot)
    kps = robot.keypoint_set(cfg.keypoint_set)
    files = list_frames(cfg.data)
    files = [f for f in files if not f.endswith("ground_truth.json")]
    if len(files) < 20:
        raise InputError(f"only {len(files)} frames found in {cfg.data}; generate more with `ctrnetx synth`")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(files))
    n_val = min(cfg.val_frames, len(files) // 10)
    val_files = [files[i] for i in order[:n_val]]
    train_files = [files[i] for i in order[n_val:]]
    net_cfg = KeypointNetConfig(
        robot=cfg.robot, keypoint_set=cfg.keypoint_set, keypoint_names=list(kps.names), part_names=list(robot.part_names),
        input_width=cfg.input_width, input_height=cfg.input_height, sigma_px=cfg.sigma_px,
    )
    codec = HeatmapCodec(net_cfg.stride, cfg.sigma_px)
    run = RunFolder(cfg.out)
    run.claim(_config_dict(cfg), may_change=("steps",), what="run", defaults=_config_dict(TrainKeypointsConfig(cfg.data, cfg.out)))
    model = KeypointNet(net_cfg, pretrained=cfg.pretrained).to(memory_format=torch.channels_last)
    if cfg.freeze_backbone:
        if not (cfg.init or cfg.pretrained):
            raise InputError("--freeze-backbone keeps the backbone as initialised: give --init MODEL or leave out --random-init")
        for p in model.backbone.parameters():
            p.requires_grad_(False)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, best = 0, float("inf")
    if cfg.init and not run.has_checkpoint():
        copied = init_from_model(model, load_model(cfg.init))
        tqdm.write(f"initialised from {cfg.init}: {copied} of {len(kps)} keypoint heatmaps copied by name, the rest new")
    ck = run.load()
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, best = int(ck["step"]), float(ck["best"])
    average = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay else None
    if average is not None and ck is not None and "ema" in ck:
        average.model.load_state_dict(ck["ema"])

    def checkpoint() -> dict:
        state = {"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "best": best}
        if average is not None:
            state["ema"] = average.model.state_dict()
        return state

    train_ds = FrameDataset(train_files, cfg.keypoint_set, net_cfg.part_names, (cfg.input_width, cfg.input_height), cfg.augment, cfg.seed, cfg.occluded_weight, cfg.occluded_target)
    val_ds = FrameDataset(val_files, cfg.keypoint_set, net_cfg.part_names, (cfg.input_width, cfg.input_height), None)
    val_loader = torch.utils.data.DataLoader(val_ds, batch_size=16, collate_fn=collate_frames)
    metrics_path = run.metrics_path
    bar = tqdm(total=cfg.steps, initial=step, desc="train keypoints", unit="step", disable=not progress)
    last_val: dict = {}
    t0 = time.time()
    _train_mode(model)
    while step < cfg.steps:
        train_ds.epoch = step // max(1, len(train_ds) // cfg.batch_size)
        gen = torch.Generator().manual_seed(cfg.seed * 1000 + train_ds.epoch)
        loader = torch.utils.data.DataLoader(
            train_ds, batch_size=cfg.batch_size, shuffle=True, generator=gen, drop_last=True, collate_fn=collate_frames,
            num_workers=cfg.loader_workers, persistent_workers=False,
        )
        skip = step % max(1, len(train_ds) // cfg.batch_size)
        for b_idx, batch in enumerate(loader):
            if b_idx < skip:
                continue
            if step >= cfg.steps:
                break
            for g in opt.param_groups:
                g["lr"] = _lr(step, cfg)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                out = model(batch["image"].contiguous(memory_format=torch.channels_last))
            loss, parts = keypoint_loss(out, batch, codec, cfg)
            apply_gradients(model, opt, loss)
            if average is not None:
                average.update(model)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}", hm=f"{parts['heatmap']:.4f}")
            if step % cfg.checkpoint_every == 0 or step == cfg.steps:
                run.save(checkpoint())
                save_model(model, os.path.join(cfg.out, "model.safetensors"), {"step": step})
                if average is not None:
                    save_model(average.model, os.path.join(cfg.out, "ema.safetensors"), {"step": step, "ema_decay": cfg.ema_decay})
            if step % cfg.val_every == 0 or step == cfg.steps:
                last_val = validate(model, val_loader, codec)
                rec = {"step": step, "loss": loss.item(), **parts, "val": last_val, "elapsed_s": round(time.time() - t0, 1)}
                candidates = [("trained", model, last_val)]
                if average is not None:
                    rec["val_ema"] = validate(average.model, val_loader, codec)
                    candidates.append(("ema", average.model, rec["val_ema"]))
                with open(metrics_path, "a") as f:
                    f.write(json.dumps(rec) + "\n")
                which, net, val = min(candidates, key=lambda c: c[2]["dark"]["median_px"])
                if val["dark"]["median_px"] < best:
                    best = val["dark"]["median_px"]
                    save_model(net, os.path.join(cfg.out, "best.safetensors"), {"step": step, "val": val, "weights": which})
                run.save(checkpoint())
                for name, _, v in candidates:
                    bar.write(f"step {step} ({name}): DARK median {v['dark']['median_px']:.2f} px, PCK@5 {v['dark']['pck5']:.3f}, mask IoU {v['mask_iou']:.3f}, parts {v['part_accuracy']:.3f}")
    bar.close()
    return last_val


def init_from_model(model: KeypointNet, source: KeypointNet) -> int:
    """Copy every same-shaped weight of `source` into `model`; heatmap channels are matched by
    keypoint name, so a model can grow its keypoint set. Returns the number of copied channels."""
    src = source.state_dict()
    own = model.state_dict()
    for name, tensor in src.items():
        if name in own and own[name].shape == tensor.shape and not name.startswith("heatmap_head."):
            own[name] = tensor.clone()
    src_names = list(source.cfg.keypoint_names)
    copied = 0
    for k, kp_name in enumerate(model.cfg.keypoint_names):
        if kp_name in src_names:
            j = src_names.index(kp_name)
            own["heatmap_head.weight"][k] = src["heatmap_head.weight"][j]
            own["heatmap_head.bias"][k] = src["heatmap_head.bias"][j]
            copied += 1
    model.load_state_dict(own)
    return copied


def config_with(cfg: TrainKeypointsConfig, **changes) -> TrainKeypointsConfig:
    return dataclasses.replace(cfg, **{k: v for k, v in changes.items() if v is not None})
