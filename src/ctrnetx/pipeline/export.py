"""Export calibration results (`ctrnetx export`) as a plain table or in a dataset's convention.

RESULTS is a `calibrate-all` output folder (or one `calibrate` output): every `calibration.json`
below it is one episode, named by its folder relative to RESULTS. Formats:
- `json`: `{"episodes": {name: {"T_cam_base": 4x4, "T_base_cam": 4x4, "verdict": ..., ...}}}`;
- `csv`: one row per episode, the two matrices as 16 row-major numbers each;
- `droid`: DROID's camera extrinsic per episode, `[x, y, z, rx, ry, rz]` (the camera pose in the
  robot base frame; `ctrnetx.data.conventions`), keyed like DROID's `camera_extrinsics` when the
  episode's `dataset_extrinsics.json` (under `--episodes ROOT`) names the camera.
Episodes without a pose are listed with `null` and the reason.
"""

from __future__ import annotations

import csv
import io
import json
import os

import numpy as np

from ctrnetx.data.conventions import T_cam_base_to_droid, invert, read_dataset_extrinsics
from ctrnetx.data.io import write_atomic_bytes
from ctrnetx.errors import InputError

FORMATS = ("json", "csv", "droid")
DROID_CONVENTION = "DROID observation/camera_extrinsics: [x, y, z, rx, ry, rz], the camera pose in the robot base frame, metres and radians, scipy Rotation.from_euler('xyz')"


def collect_results(results: str) -> dict[str, dict]:
    """`{episode name: calibration.json contents}` for every calibration.json under `results`."""
    if not os.path.isdir(results):
        raise InputError(f"results folder not found: {results}")
    found = {}
    for folder, _, files in sorted(os.walk(results)):
        if "calibration.json" not in files:
            continue
        path = os.path.join(folder, "calibration.json")
        try:
            with open(path) as f:
                res = json.load(f)
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"cannot read {path}: {e}; calibrate that episode again") from None
        rel = os.path.relpath(folder, results)
        found[os.path.basename(os.path.abspath(results)) if rel == "." else rel] = res
    if not found:
        raise InputError(f"no calibration.json under {results}: run ctrnetx calibrate-all (or calibrate) first")
    return found


def _pose(res: dict) -> np.ndarray | None:
    return None if res.get("T_cam_base") is None else np.asarray(res["T_cam_base"], dtype=np.float64)


def export_results(results: str, fmt: str, out: str, episodes_root: str | None = None) -> dict:
    """Write the export file `out`; returns counts."""
    if fmt not in FORMATS:
        raise InputError(f"unknown export format '{fmt}': use one of {', '.join(FORMATS)}")
    found = collect_results(results)
    if fmt == "csv":
        data = _csv(found).encode()
    elif fmt == "json":
        data = json.dumps({"episodes": {name: _plain(res) for name, res in found.items()}}, indent=1).encode()
    else:
        data = json.dumps({"convention": DROID_CONVENTION, "episodes": {name: _droid(name, res, episodes_root) for name, res in found.items()}}, indent=1).encode()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    write_atomic_bytes(out, data)
    with_pose = sum(_pose(r) is not None for r in found.values())
    return {"episodes": len(found), "with_pose": with_pose, "out": out}


def _plain(res: dict) -> dict:
    T = _pose(res)
    row = {"T_cam_base": None if T is None else T.tolist(), "T_base_cam": None if T is None else invert(T).tolist()}
    row["verdict"] = res.get("verdict", {}).get("label")
    sigma = res.get("uncertainty", {}).get("sigma_translation_m")
    if sigma is not None:
        row["sigma_translation_m"] = sigma
    if T is None:
        row["reason"] = res.get("reason", "no pose")
    return row


def _csv(found: dict[str, dict]) -> str:
    buf = io.StringIO()
    cols = [f"T_cam_base_{i}{j}" for i in range(4) for j in range(4)] + [f"T_base_cam_{i}{j}" for i in range(4) for j in range(4)]
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["episode", "verdict", *cols])
    for name, res in found.items():
        T = _pose(res)
        values = [""] * len(cols) if T is None else [f"{v:.9g}" for v in (*T.ravel(), *invert(T).ravel())]
        w.writerow([name, res.get("verdict", {}).get("label", "no_pose" if T is None else ""), *values])
    return buf.getvalue()


def _droid(name: str, res: dict, episodes_root: str | None) -> dict:
    T = _pose(res)
    camera = None
    if episodes_root:
        ext = read_dataset_extrinsics(os.path.join(episodes_root, name))
        camera = ext.get("droid_camera") if ext else None
    row = {"camera": camera, "camera_extrinsics": None if T is None else T_cam_base_to_droid(T)}
    if T is None:
        row["reason"] = res.get("reason", "no pose")
    return row
