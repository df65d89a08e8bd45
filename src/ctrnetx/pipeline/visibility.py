"""Which keypoints to trust in each frame: part visibility decisions plus a confidence threshold.

Visibility sources: `builtin` (the keypoint network's part-visibility head), `none` (every part
counts as visible; only the confidence threshold selects), `clip:ADAPTERS` (a CLIP + LoRA
classifier trained with `ctrnetx train visibility`, with its own per-part thresholds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ctrnetx.errors import InputError

SOURCES = ("builtin", "none", "clip")


@dataclass
class VisibilityDecision:
    """`part_prob (T, P)`, `part_visible (T, P)` bool, `keypoint_ok (T, K)` bool."""

    part_names: list[str]
    part_prob: np.ndarray
    part_visible: np.ndarray
    keypoint_ok: np.ndarray


def parse_source(spec: str) -> tuple[str, str | None]:
    """`builtin` | `none` | `clip:ADAPTERS` -> (source, adapters folder or None)."""
    if spec in ("builtin", "none"):
        return spec, None
    if spec.startswith("clip:") and len(spec) > 5:
        return "clip", spec[5:]
    raise InputError(f"unknown visibility source '{spec}': use builtin, none or clip:ADAPTERS_FOLDER")


def decide(source: str, part_names: list[str], part_prob: np.ndarray, keypoint_parts: list[str], confidence: np.ndarray, part_threshold, confidence_threshold: float) -> VisibilityDecision:
    """Combine part visibility `(T, P)` with keypoint confidences `(T, K)` into per-keypoint decisions.

    `part_threshold`: one number or one per part.
    """
    T = confidence.shape[0]
    if source == "none":
        prob = np.ones((T, len(part_names)))
    else:
        prob = part_prob
    visible = prob >= np.broadcast_to(np.asarray(part_threshold, dtype=np.float64), (len(part_names),))[None, :]
    col = [part_names.index(p) if p in part_names else -1 for p in keypoint_parts]
    part_ok = np.stack([visible[:, c] if c >= 0 else np.ones(T, dtype=bool) for c in col], 1)
    return VisibilityDecision(part_names, prob, visible, part_ok & (confidence >= confidence_threshold))
