"""Atomic file writing and image reading with clear errors."""

from __future__ import annotations

import csv
import io
import json
import os

import cv2
import numpy as np

from ctrnetx.errors import InputError


def write_atomic_bytes(path: str, data: bytes) -> None:
    """Write via a temporary file in the same folder and rename, so readers never see half a file."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def keep_jsonl_records(path: str, keep) -> None:
    """Rewrite the JSON-lines file `path` (atomically) with only the records for which
    `keep(record)` is true; a missing file is left missing. Resumed runs drop the steps they redo."""
    if not os.path.exists(path):
        return
    with open(path) as f:
        lines = [line for line in f if line.strip() and keep(json.loads(line))]
    write_atomic_bytes(path, "".join(lines).encode())


def write_csv(path: str, fields: list[str], rows: list[dict]) -> None:
    """Write `rows` (dicts; missing fields empty, extra keys ignored) as a CSV with header
    `fields`, atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    w.writerows([{k: r.get(k, "") for k in fields} for r in rows])
    write_atomic_bytes(path, buf.getvalue().encode())


def write_json(path: str, obj, compact: bool = False) -> None:
    """Write JSON atomically; `compact` writes one line (several times faster for large records)."""
    text = json.dumps(obj, separators=(",", ":")) if compact else json.dumps(obj, indent=1)
    write_atomic_bytes(path, (text + "\n").encode())


def write_image(path: str, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write an RGB `(H, W, 3)` or single-channel `(H, W)` uint8 image; format from the extension."""
    ext = os.path.splitext(path)[1].lower()
    arr = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if ext in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(ext, np.ascontiguousarray(arr), params)
    if not ok:
        raise OSError(f"could not encode image {path}")
    write_atomic_bytes(path, buf.tobytes())


def read_image(path: str) -> np.ndarray:
    """Read an image file as RGB `(H, W, 3)` uint8. Raises `InputError` when missing or unreadable."""
    if not os.path.exists(path):
        raise InputError(f"image not found: {path}")
    img = cv2.imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}: not a valid image file")
    return np.ascontiguousarray(img[..., ::-1])


def read_mask(path: str) -> np.ndarray:
    """Read a single-channel PNG `(H, W)` uint8 unchanged."""
    if not os.path.exists(path):
        raise InputError(f"mask not found: {path}")
    m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(f"cannot read mask {path}")
    return m if m.ndim == 2 else m[..., 0]
