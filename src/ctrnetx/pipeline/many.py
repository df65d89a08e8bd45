"""Calibrate many episodes in one run (`ctrnetx calibrate-all`), e.g. a whole dataset.

The model is loaded once; every episode gets `OUT/<episode path>/calibration.json`; episodes that
already have one made with the same settings and model file are skipped, so an interrupted run
continues where it stopped (results made otherwise are calibrated again). An episode with
bad input is recorded with its reason and the run goes on. `OUT/summary.csv` lists every episode.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import json
import os

import numpy as np
from tqdm import tqdm

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.data.io import write_atomic_bytes, write_json
from ctrnetx.errors import InputError
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate, calibration_json
from ctrnetx.data.episode import find_episodes
from ctrnetx.robot.spec import load_robot

SUMMARY_FIELDS = ["episode", "status", "reason", "verdict", "frames_total", "frames_used", "keypoints_used", "reprojection_px", "T_cam_base"]


def run_key(cfg: CalibrationConfig, model_path: str | None) -> str:
    """Identifies the settings and model file a result was made with (resume reuses only matching ones)."""
    from ctrnetx.models.store import default_model_path

    path = model_path or default_model_path()
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    settings = json.dumps(dataclasses.asdict(cfg), sort_keys=True)
    return hashlib.sha256(f"{digest}|{settings}".encode()).hexdigest()[:16]


def calibrate_all(root: str, out: str, cfg: CalibrationConfig, model_path: str | None = None, overlays: int = 0, progress: bool = True) -> dict:
    episodes = find_episodes(root)
    os.makedirs(out, exist_ok=True)
    models: dict[str, object] = {}
    robots: dict[str, object] = {}
    key = run_key(cfg, model_path)
    rows, redone = [], 0
    for ep_dir in tqdm(episodes, desc="calibrate", unit="episode", disable=None if progress else True):
        rel = os.path.relpath(ep_dir, root) if ep_dir != root else os.path.basename(os.path.abspath(ep_dir))
        dst = os.path.join(out, rel)
        result_path = os.path.join(dst, "calibration.json")
        if os.path.exists(result_path):
            try:
                with open(result_path) as f:
                    res = json.load(f)
            except (OSError, json.JSONDecodeError):
                res = {}
            if res.get("run_key") == key:
                rows.append(_row(rel, res))
                continue
            redone += 1  # made with other settings or another model: calibrate again
        try:
            ref = robot_ref_of(ep_dir)
            if ref not in robots:
                robots[ref] = load_robot(ref)
            robot = robots[ref]
            ep = load_episode(ep_dir, robot.joint_names)
            if robot.name not in models:
                models[robot.name] = load_model(model_path, robot.name)
            model = models[robot.name]
            cal = calibrate(ep, robot, model, cfg, progress=False)
            res = {**calibration_json(cal, robot, model_path), "run_key": key}
            os.makedirs(dst, exist_ok=True)
            if cal.T_cam_base is not None and overlays > 0:
                from ctrnetx.pipeline.overlay import write_overlays

                res["overlays"] = write_overlays(ep, robot, cal, dst, count=overlays, video=False, progress=False)
            write_json(result_path, res)
            rows.append(_row(rel, res))
        except InputError as e:
            rows.append({"episode": rel, "status": "error", "reason": str(e)})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_atomic_bytes(os.path.join(out, "summary.csv"), buf.getvalue().encode())
    ok = sum(r["status"] == "ok" for r in rows)
    return {"episodes": len(rows), "calibrated": ok, "failed": len(rows) - ok, "redone": redone, "summary": os.path.join(out, "summary.csv")}


def _row(rel: str, res: dict) -> dict:
    T = res.get("T_cam_base")
    return {
        "episode": rel,
        "status": "ok" if T is not None else "no_pose",
        "reason": res.get("reason", ""),
        "verdict": res.get("verdict", {}).get("label", ""),
        "frames_total": res.get("frames_total"),
        "frames_used": res.get("frames_used"),
        "keypoints_used": res.get("keypoints_used"),
        "reprojection_px": f"{res['reprojection_error_px']['mean']:.3f}" if "reprojection_error_px" in res else "",
        "T_cam_base": json.dumps(np.round(np.asarray(T), 6).tolist()) if T is not None else "",
    }
