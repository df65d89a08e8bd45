"""Which keypoints to trust in each frame: part visibility decisions plus a confidence threshold.

Visibility sources: `builtin` (the keypoint network's part-visibility head), `none` (every part
counts as visible; only the confidence threshold selects). A CLIP + LoRA classifier plugs in as
another source producing the same `(T, P)` probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctrnetx.errors import InputError

SOURCES = ("builtin", "none")


@dataclass
class VisibilityDecision:
    """`part_prob (T, P)`, `part_visible (T, P)` bool, `keypoint_ok (T, K)` bool."""

    part_names: list[str]
    part_prob: np.ndarray
    part_visible: np.ndarray
    keypoint_ok: np.ndarray


def parse_source(spec: str) -> str:
    if spec in SOURCES:
        return spec
    if spec.startswith("clip:"):
        raise InputError("--visibility clip:PATH is not available in this version; use builtin or none")
    raise InputError(f"unknown visibility source '{spec}': use builtin or none")


def decide(source: str, part_names: list[str], part_prob: np.ndarray, keypoint_parts: list[str], confidence: np.ndarray, part_threshold: float, confidence_threshold: float) -> VisibilityDecision:
    """Combine part visibility with keypoint confidences `(T, K)` into per-keypoint decisions."""
    T = confidence.shape[0]
    if source == "none":
        prob = np.ones((T, len(part_names)))
    else:
        prob = part_prob
    visible = prob >= part_threshold
    col = [part_names.index(p) if p in part_names else -1 for p in keypoint_parts]
    part_ok = np.stack([visible[:, c] if c >= 0 else np.ones(T, dtype=bool) for c in col], 1)
    return VisibilityDecision(part_names, prob, visible, part_ok & (confidence >= confidence_threshold))
