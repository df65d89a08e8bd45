"""Few-shot training of the CLIP + LoRA part-visibility classifier (`ctrnetx train visibility`).

Labelled frames come from synthetic datasets (the engine's part labels) or from a CSV of a user's
real frames (`image,part,visible`, image paths relative to the CSV). `shots` frames per part and
class (visible / not visible) are drawn for training and choose each part's threshold; other
labelled frames (up to `val_frames`) only report the accuracy. Only the adapters and thresholds
are saved.
"""

from __future__ import annotations

import csv
import json
import os
import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.frames import list_frames
from ctrnetx.data.io import read_image
from ctrnetx.errors import InputError
from ctrnetx.models.clip_visibility import choose_thresholds, letterbox, load_classifier


@dataclass
class LabelledFrames:
    """`paths (N,)`, labels `(N, P)` in {0, 1} and `known (N, P)` (False where a CSV gave no label)."""

    paths: list[str]
    labels: np.ndarray
    known: np.ndarray


def frames_from_datasets(folders: list[str], part_names: list[str]) -> LabelledFrames:
    paths, labels = [], []
    for meta_path in list_frames(folders):
        if meta_path.endswith("ground_truth.json"):
            continue
        with open(meta_path) as f:
            meta = json.load(f)
        paths.append(meta_path[: -len(".json")] + ".jpg")
        labels.append([float(meta["parts"][p]["visible"]) for p in part_names])
    lab = np.asarray(labels, dtype=np.float32).reshape(-1, len(part_names))
    return LabelledFrames(paths, lab, np.ones_like(lab, dtype=bool))


def frames_from_csv(path: str, part_names: list[str]) -> LabelledFrames:
    """Rows `image,part,visible` (visible: 1/0/true/false); images relative to the CSV's folder."""
    if not os.path.exists(path):
        raise InputError(f"label file not found: {path}")
    rows: dict[str, dict[str, float]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or not {"image", "part", "visible"} <= set(reader.fieldnames):
            raise InputError(f"{path} needs the header image,part,visible")
        for n, r in enumerate(reader, start=2):
            if r["part"] not in part_names:
                raise InputError(f"{path} line {n}: unknown part '{r['part']}' (parts: {', '.join(part_names)})")
            v = r["visible"].strip().lower()
            if v not in ("1", "0", "true", "false", "yes", "no"):
                raise InputError(f"{path} line {n}: visible must be 1 or 0, got '{r['visible']}'")
            img = r["image"] if os.path.isabs(r["image"]) else os.path.join(os.path.dirname(path), r["image"])
            rows.setdefault(img, {})[r["part"]] = float(v in ("1", "true", "yes"))
    paths = sorted(rows)
    labels = np.array([[rows[p].get(part, 0.0) for part in part_names] for p in paths], dtype=np.float32)
    known = np.array([[part in rows[p] for part in part_names] for p in paths], dtype=bool)
    return LabelledFrames(paths, labels, known)


def few_shot_split(frames: LabelledFrames, shots: int, seed: int, val_frames: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Indices for training (`shots` per part and class) and validation (the rest, capped)."""
    rng = np.random.default_rng(seed)
    train: set[int] = set()
    for p in range(frames.labels.shape[1]):
        for cls in (0.0, 1.0):
            idx = np.flatnonzero(frames.known[:, p] & (frames.labels[:, p] == cls))
            if len(idx):
                train.update(rng.choice(idx, size=min(shots, len(idx)), replace=False).tolist())
    rest = np.array([i for i in rng.permutation(len(frames.paths)) if i not in train], dtype=int)  # int even when empty
    return np.array(sorted(train), dtype=int), rest[:val_frames]


DEFAULT_LR = {"lora": 1e-3, "coop": 2e-3, "full": 1e-5}


def train_clip_visibility(clip_path: str, frames: LabelledFrames, part_names: list[str], out: str, shots: int = 16, epochs: int = 20, lr: float | None = None, seed: int = 0, progress: bool = True, method: str = "lora") -> dict:
    """Few-shot training of a CLIP part classifier adapted by `method` (lora | coop | full)."""
    torch.manual_seed(seed)
    clf = load_classifier(clip_path, part_names=part_names, method=method)
    lr = lr if lr is not None else DEFAULT_LR[method]
    clf.cfg.clip_path = os.path.abspath(clip_path)
    tr, va = few_shot_split(frames, shots, seed)
    if len(tr) == 0:
        raise InputError("no labelled frames to train on")
    size = clf.image_size
    images = {i: letterbox([read_image(frames.paths[i])], size)[0] for i in np.concatenate([tr, va]).tolist()}
    opt = torch.optim.AdamW(clf.trainable_parameters(), lr=lr, weight_decay=0.0)
    t0 = time.perf_counter()
    clf.train()
    for _ in tqdm(range(epochs), desc="train visibility", unit="epoch", disable=not progress):
        for b in np.array_split(np.random.default_rng(seed).permutation(tr), max(1, len(tr) // 8)):
            x = torch.stack([images[i] for i in b.tolist()])
            y = torch.as_tensor(frames.labels[b])
            known = torch.as_tensor(frames.known[b])
            logits = clf.logits(x)  # (B, P, 2): class 0 = "with"
            target = (1 - y).long()  # 0 when visible
            ce = torch.nn.functional.cross_entropy(logits.reshape(-1, 2), target.reshape(-1), reduction="none").view_as(y)
            loss = (ce * known).sum() / known.sum().clamp_min(1)
            opt.zero_grad()
            loss.backward()
            opt.step()
    train_s = time.perf_counter() - t0
    clf.eval()
    with torch.no_grad():
        prob = clf(torch.stack([images[i] for i in va.tolist()])).numpy() if len(va) else np.zeros((0, len(part_names)))
        prob_shots = clf(torch.stack([images[i] for i in tr.tolist()])).numpy()
    # thresholds from the shots alone, so that "N shots" means N labelled frames; the held-out
    # frames only report the accuracy
    clf.cfg.thresholds = choose_thresholds(prob_shots, frames.labels[tr])
    clf.save_adapters(out)
    acc = {p: float(((prob[:, j] >= clf.cfg.thresholds[j]) == frames.labels[va, j].astype(bool)).mean()) if len(va) else float("nan") for j, p in enumerate(part_names)}
    return {"method": method, "trainable_parameters": int(sum(p.numel() for p in clf.trainable_parameters())), "train_frames": int(len(tr)), "val_frames": int(len(va)), "train_seconds": round(train_s, 1), "val_accuracy": acc, "thresholds": clf.cfg.thresholds}
