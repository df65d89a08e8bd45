"""Few-shot part-visibility harness (paper Table I): the same frames and shots for every method.

Methods: `builtin` (the keypoint network's part head; needs no shots), `cnn` (a linear probe on
frozen ImageNet EfficientNet-Lite0 features) and, only with a CLIP checkpoint, CLIP with binary
prompt pairs adapted three ways: `clip_coop` (prompt learning), `clip_full` (full fine-tuning),
`clip_lora` (LoRA, CtRNet-X). Top-1 accuracy per part on held-out frames, and training time.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from ctrnetx.data.io import read_image
from ctrnetx.models.backbone import EfficientNetLite0, load_imagenet_weights
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import detect
from ctrnetx.train.visibility import (
    LabelledFrames,
    few_shot_split,
    train_clip_visibility,
)


def _features(backbone: EfficientNetLite0, paths: list[str]) -> torch.Tensor:
    import cv2

    feats = []
    with torch.no_grad():
        for i in range(0, len(paths), 16):
            imgs = [cv2.resize(read_image(p), (224, 168), interpolation=cv2.INTER_AREA) for p in paths[i : i + 16]]
            x = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float() / 255.0
            f = backbone.forward_features(x)
            feats.append(torch.cat([f[-1].mean((-2, -1)), f[-2].mean((-2, -1))], 1))
    return torch.cat(feats)


def linear_probe(x_train: torch.Tensor, y_train: np.ndarray, steps: int = 300, seed: int = 0) -> torch.nn.Linear:
    torch.manual_seed(seed)
    mu, sd = x_train.mean(0), x_train.std(0) + 1e-6
    lin = torch.nn.Linear(x_train.shape[1], y_train.shape[1])
    opt = torch.optim.Adam(lin.parameters(), lr=1e-2, weight_decay=1e-3)
    y = torch.as_tensor(y_train)
    for _ in range(steps):
        loss = torch.nn.functional.binary_cross_entropy_with_logits(lin((x_train - mu) / sd), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    lin.register_buffer("mu", mu)
    lin.register_buffer("sd", sd)
    return lin


def run_harness(train: LabelledFrames, test: LabelledFrames, part_names: list[str], shots_list: list[int], seeds: int, model_path: str | None = None, clip_path: str | None = None, work_dir: str | None = None, methods: tuple[str, ...] = ("coop", "full", "lora")) -> list[dict]:
    """Table I of the paper on our frames: built-in part head, CNN linear probe on the ImageNet
    backbone and, with a local CLIP checkpoint, CLIP adapted by each of `methods`."""
    rows = []
    net = load_model(model_path)
    t0 = time.perf_counter()
    probs = []
    for i in range(0, len(test.paths), 8):
        probs.append(detect(net, [read_image(p) for p in test.paths[i : i + 8]]).part_prob)
    prob = np.concatenate(probs)
    order = [list(net.cfg.part_names).index(p) for p in part_names]
    rows.append(_row("builtin", "-", 0, (prob[:, order] >= 0.5), test, part_names, time.perf_counter() - t0, "inference only"))
    backbone = EfficientNetLite0()
    load_imagenet_weights(backbone)
    backbone.eval()
    feats_train = _features(backbone, train.paths)
    feats_test = _features(backbone, test.paths)
    for shots in shots_list:
        for seed in range(seeds):
            tr, _ = few_shot_split(train, shots, seed)
            if shots == 0 or len(tr) == 0:
                rows.append(_row("cnn", shots, seed, np.ones_like(test.labels, dtype=bool), test, part_names, 0.0, "no shots: always visible"))
                continue
            t0 = time.perf_counter()
            lin = linear_probe(feats_train[tr], train.labels[tr], seed=seed)
            dt = time.perf_counter() - t0
            with torch.no_grad():
                pred = torch.sigmoid(lin((feats_test - lin.mu) / lin.sd)).numpy() >= 0.5
            rows.append(_row("cnn", shots, seed, pred, test, part_names, dt))
            if clip_path and shots > 0:
                import os
                import tempfile

                from ctrnetx.models.clip_visibility import load_classifier

                for method in methods:
                    out = os.path.join(work_dir or tempfile.mkdtemp(), f"clip_{method}_{shots}_{seed}")
                    info = train_clip_visibility(clip_path, train, part_names, out, shots=shots, seed=seed, progress=False, method=method)
                    clf = load_classifier(clip_path, out)
                    p = clf.predict([read_image(x) for x in test.paths])
                    rows.append(_row(f"clip_{method}", shots, seed, clf.visible(p), test, part_names, info["train_seconds"], f"{info['trainable_parameters']} trained parameters"))
    return rows


def _row(method, shots, seed, pred: np.ndarray, test: LabelledFrames, part_names, seconds, note="") -> dict:
    acc = {p: float((pred[:, j] == test.labels[:, j].astype(bool))[test.known[:, j]].mean()) for j, p in enumerate(part_names)}
    return {"method": method, "shots": shots, "seed": seed, "accuracy": acc, "train_seconds": round(seconds, 2), "note": note}


def summarize(rows: list[dict], part_names: list[str]) -> str:
    """One table: mean (and spread over seeds) accuracy per part for each method and shot count."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["method"], r["shots"]), []).append(r)
    head = f"{'method':>10} {'shots':>5} " + " ".join(f"{p[:14]:>16}" for p in part_names) + f" {'train s':>8}"
    lines = [head]
    for (method, shots), rs in groups.items():
        cells = []
        for p in part_names:
            a = np.array([r["accuracy"][p] for r in rs]) * 100
            cells.append(f"{a.mean():>9.1f} ± {a.std():>4.1f}" if len(a) > 1 else f"{a.mean():>16.1f}")
        lines.append(f"{method:>10} {str(shots):>5} " + " ".join(cells) + f" {np.mean([r['train_seconds'] for r in rs]):>8.2f}")
    return "\n".join(lines)
