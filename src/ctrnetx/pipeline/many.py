"""Calibrate many episodes in one run (`ctrnetx calibrate-all`), e.g. a whole dataset.

One task per episode, run in this process (`engine="local"`) or on Ray (`engine="ray"`, a local
Ray or a cluster; `ctrnetx.pipeline.engines`); each process loads the model once. Every episode
gets `OUT/<episode path>/calibration.json`; episodes that already have one made with the same
settings and model file are skipped, so an interrupted run continues where it stopped (results
made otherwise are calibrated again). An episode with bad input, or one whose task fails, is
recorded with its reason and the run goes on. `OUT/summary.csv` lists every episode.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os

import numpy as np

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.data.io import write_csv, write_json
from ctrnetx.errors import InputError
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate, calibration_json
from ctrnetx.pipeline.engines import map_tasks
from ctrnetx.robot.spec import load_robot

SUMMARY_FIELDS = ["episode", "status", "reason", "verdict", "frames_total", "frames_used", "frames_doubtful", "keypoints_used", "reprojection_px", "T_cam_base"]


def run_key(cfg: CalibrationConfig, model_path: str | None) -> str:
    """Identifies the settings and model file a result was made with (resume reuses only matching ones)."""
    from ctrnetx.models.store import default_model_path

    path = model_path or default_model_path()
    with open(path, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()[:16]
    settings = json.dumps(dataclasses.asdict(cfg), sort_keys=True)
    return hashlib.sha256(f"{digest}|{settings}".encode()).hexdigest()[:16]


@dataclasses.dataclass(frozen=True)
class EpisodeTask:
    """One episode of a run: its folder, its path relative to the dataset root (the row name)
    and the output folder for its results."""

    episode_dir: str
    rel: str
    out_dir: str


def episode_tasks(root: str, out: str) -> list[EpisodeTask]:
    """A task per episode under `root`, results mirrored under `out`."""
    tasks = []
    for ep_dir in find_episodes(root):
        rel = os.path.relpath(ep_dir, root) if os.path.abspath(ep_dir) != os.path.abspath(root) else os.path.basename(os.path.abspath(ep_dir))
        tasks.append(EpisodeTask(ep_dir, rel, os.path.join(out, rel)))
    return tasks


@functools.lru_cache(maxsize=8)
def cached_robot(ref: str):
    """The robot of a reference, loaded once per process."""
    return load_robot(ref)


@functools.lru_cache(maxsize=4)
def cached_model(model_path: str | None, robot_name: str):
    """The keypoint model, loaded once per process (a Ray worker keeps it across its tasks)."""
    return load_model(model_path, robot_name)


def reusable_result(path: str, key: str) -> dict | None:
    """The calibration.json at `path` if it was made with run key `key`, else None."""
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            res = json.load(f)
    except (OSError, json.JSONDecodeError):
        return None
    return res if res.get("run_key") == key else None


def use_threads(threads: int | None) -> None:
    """Run the network on `threads` CPU threads (None: leave torch's choice). The thread count
    changes float sums inside the network, so poses agree to 1e-9 only at the same count (at
    another count they differ by about 1e-8)."""
    if threads:
        import torch

        torch.set_num_threads(threads)


def calibrate_task(task: EpisodeTask, cfg: CalibrationConfig, model_path: str | None, overlays: int, key: str, threads: int | None = None) -> dict:
    """Calibrate one episode and write its calibration.json; returns its summary row. Bad input
    gives an `error` row with the reason instead of an exception."""
    use_threads(threads)
    try:
        robot = cached_robot(robot_ref_of(task.episode_dir))
        ep = load_episode(task.episode_dir, robot.joint_names)
        model = cached_model(model_path, robot.name)
        cal = calibrate(ep, robot, model, cfg, progress=False)
        res = {**calibration_json(cal, robot, model_path), "run_key": key}
        os.makedirs(task.out_dir, exist_ok=True)
        if cal.T_cam_base is not None and overlays > 0:
            from ctrnetx.pipeline.overlay import write_overlays

            res["overlays"] = write_overlays(ep, robot, cal, task.out_dir, count=overlays, video=False, progress=False)
        write_json(os.path.join(task.out_dir, "calibration.json"), res)
        return _row(task.rel, res)
    except InputError as e:
        return error_row(task, str(e))


def error_row(task: EpisodeTask, reason: str) -> dict:
    return {"episode": task.rel, "status": "error", "reason": reason}


def calibrate_all(root: str, out: str, cfg: CalibrationConfig, model_path: str | None = None, overlays: int = 0, progress: bool = True, engine: str = "local", address: str | None = None, workers: int | None = None, threads: int | None = None) -> dict:
    """Calibrate every episode under `root` into `out` (see the module docstring). `threads`:
    CPU threads per episode (default: torch's choice locally, 1 per Ray task, which also asks Ray
    for that many CPUs). Returns counts and the path of summary.csv."""
    if threads is not None and threads < 1:
        raise InputError(f"--threads must be at least 1, got {threads}")
    if engine == "ray" and threads is None:
        threads = 1
    tasks = episode_tasks(root, out)
    os.makedirs(out, exist_ok=True)
    key = run_key(cfg, model_path)
    rows: dict[str, dict] = {}
    todo, redone = [], 0
    for t in tasks:
        path = os.path.join(t.out_dir, "calibration.json")
        res = reusable_result(path, key)
        if res is not None:
            rows[t.rel] = _row(t.rel, res)
            continue
        redone += os.path.exists(path)  # made with other settings or another model: calibrate again
        todo.append(t)
    args = (cfg, model_path, overlays, key, threads)
    for t, row in map_tasks(calibrate_task, todo, args, engine, address, workers, threads or 1, on_error=error_row, desc="calibrate", progress=progress):
        rows[t.rel] = row
    ordered = [rows[t.rel] for t in tasks]
    write_csv(os.path.join(out, "summary.csv"), SUMMARY_FIELDS, ordered)
    ok = sum(r["status"] == "ok" for r in ordered)
    return {"episodes": len(ordered), "calibrated": ok, "failed": len(ordered) - ok, "redone": redone, "skipped": len(tasks) - len(todo), "summary": os.path.join(out, "summary.csv")}


def _row(rel: str, res: dict) -> dict:
    T = res.get("T_cam_base")
    return {
        "episode": rel,
        "status": "ok" if T is not None else "no_pose",
        "reason": res.get("reason", ""),
        "verdict": res.get("verdict", {}).get("label", ""),
        "frames_total": res.get("frames_total"),
        "frames_used": res.get("frames_used"),
        "frames_doubtful": res["frame_verdicts"]["doubtful"] if "frame_verdicts" in res else "",  # single mode
        "keypoints_used": res.get("keypoints_used"),
        "reprojection_px": f"{res['reprojection_error_px']['mean']:.3f}" if "reprojection_error_px" in res else "",
        "T_cam_base": json.dumps(np.round(np.asarray(T), 6).tolist()) if T is not None else "",
    }
