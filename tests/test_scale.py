"""Datasets at scale: calibrate-all on a local Ray against the local engine, the extrinsics audit,
and exports (json, csv, DROID's convention)."""

import csv
import dataclasses
import json
import math
import os
import shutil

import cv2
import numpy as np
import pytest

from ctrnetx.data.conventions import T_cam_base_to_droid, droid_to_T_cam_base, write_dataset_extrinsics
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.errors import InputError
from ctrnetx.pipeline.audit import audit
from ctrnetx.pipeline.calibrate import CalibrationConfig
from ctrnetx.pipeline.engines import map_tasks
from ctrnetx.pipeline.export import export_results
from ctrnetx.pipeline.many import calibrate_all

from .test_cli import run_cli


def _moved(T: np.ndarray) -> np.ndarray:
    """`T` moved by 4 deg and 6 cm in the camera frame."""
    d = np.eye(4)
    d[:3, :3] = cv2.Rodrigues(np.radians(4.0) * np.array([0.6, 0.8, 0.0]))[0]
    d[:3, 3] = [0.04, -0.03, 0.03]
    return d @ T


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two full-view episodes (12 frames, 320x240), each twice: with the true pose as the dataset's
    extrinsics and with a moved one; plus one episode without camera.json."""
    src = str(tmp_path_factory.mktemp("src"))
    cfg = dataclasses.replace(config_from_options("episode", 320, 240, 12), p_episode_partial=0.0)
    generate(SynthJob(src, 2, 7, "panda", 1), cfg, progress=False)
    root = tmp_path_factory.mktemp("dataset")
    for i in range(2):
        ep = os.path.join(src, "episodes", f"episode_{i:05d}")
        with open(os.path.join(ep, "ground_truth.json")) as f:
            T = np.asarray(json.load(f)["T_cam_base"])
        for tag, pose in (("true", T), ("moved", _moved(T))):
            dst = root / f"ep{i}_{tag}"
            shutil.copytree(ep, dst)
            write_dataset_extrinsics(str(dst), pose, "test: " + tag)
    return root


@pytest.fixture(scope="module")
def calibrated(dataset, tmp_path_factory):
    """`calibrate_all` on the dataset with the default settings, one thread per episode (as a Ray
    task runs): its output folder (read, never written, by the tests that use it)."""
    out = tmp_path_factory.mktemp("calibrated")
    calibrate_all(str(dataset), str(out), CalibrationConfig(), progress=False, threads=1)
    return out


def _poses(out) -> dict:
    poses = {}
    for name in os.listdir(out):
        path = os.path.join(out, name, "calibration.json")
        if os.path.exists(path):
            with open(path) as f:
                poses[name] = json.load(f)["T_cam_base"]
    return poses


def test_ray_gives_the_same_poses_as_local_and_resumes(dataset, calibrated, tmp_path):
    pytest.importorskip("ray")
    root = tmp_path / "root"
    shutil.copytree(dataset / "ep0_true", root / "a")
    shutil.copytree(dataset / "ep1_true", root / "b")
    shutil.copytree(dataset / "ep0_true", root / "broken")
    os.remove(root / "broken" / "camera.json")
    cfg = CalibrationConfig()
    # one thread per episode on both engines (Ray's default, and the local fixture's): the same
    # float sums in the network
    ray = calibrate_all(str(root), str(tmp_path / "ray"), cfg, progress=False, engine="ray", workers=2)
    assert ray["calibrated"] == 2 and ray["failed"] == 1
    p_local, p_ray = _poses(calibrated), _poses(tmp_path / "ray")
    assert sorted(p_ray) == ["a", "b"]
    for name, local_name in (("a", "ep0_true"), ("b", "ep1_true")):
        assert np.allclose(p_local[local_name], p_ray[name], atol=1e-9, rtol=0), name
    with open(tmp_path / "ray" / "summary.csv") as f:
        rows = {r["episode"]: r for r in csv.DictReader(f)}
    assert rows["broken"]["status"] == "error" and "camera" in rows["broken"]["reason"]
    again = calibrate_all(str(root), str(tmp_path / "ray"), cfg, progress=False, engine="ray", workers=2)
    assert again["skipped"] == 2 and again["calibrated"] == 2  # finished episodes are not redone


@pytest.mark.parametrize("engine", ["local", "ray"])
def test_a_task_that_crashes_is_recorded_not_fatal(engine):
    if engine == "ray":
        pytest.importorskip("ray")
    out = dict(map_tasks(math.sqrt, [4.0, -1.0, 9.0], engine=engine, workers=2, on_error=lambda item, msg: msg, progress=False))
    assert out[4.0] == 2.0 and out[9.0] == 3.0
    assert out[-1.0].startswith("internal error: ValueError")


def test_engine_options_are_checked():
    with pytest.raises(InputError, match="unknown engine"):
        list(map_tasks(math.sqrt, [1.0], engine="spark"))
    with pytest.raises(InputError, match="--engine ray"):
        list(map_tasks(math.sqrt, [1.0], address="auto"))


VERDICTS = {"ep0_true": "agree", "ep1_true": "agree", "ep0_moved": "dataset suspect", "ep1_moved": "dataset suspect"}


def test_audit_flags_moved_extrinsics_and_agrees_with_true_ones(dataset, calibrated, tmp_path):
    first = _poses(calibrated)
    assert len(first) == 4
    r = audit(str(dataset), str(tmp_path / "audit"), CalibrationConfig(), results=str(calibrated), progress=False)
    with open(r["csv"]) as f:
        rows = {row["episode"]: row for row in csv.DictReader(f)}
    assert {k: v["verdict"] for k, v in rows.items()} == VERDICTS
    assert r["counts"]["agree"] == 2 and r["counts"]["dataset suspect"] == 2
    for name in ("ep0_moved", "ep1_moved"):
        row = rows[name]
        assert float(row["mask_iou_ours"]) > float(row["mask_iou_dataset"]) or float(row["keypoints_agree_ours"]) > float(row["keypoints_agree_dataset"])
        assert os.path.exists(row["picture"]) and cv2.imread(row["picture"]).shape[1] == 2 * 320  # side by side
    with open(r["report"]) as f:
        report = f.read()
    assert "ep0_moved" in report and "pictures/" in report
    assert _poses(calibrated) == first  # the results are read, not rewritten


def test_audit_without_results_calibrates_each_episode_itself(dataset, tmp_path):
    root = tmp_path / "root"
    for name in ("ep1_true", "ep1_moved"):
        shutil.copytree(dataset / name, root / name)
    r = audit(str(root), str(tmp_path / "audit"), CalibrationConfig(), progress=False)
    with open(r["csv"]) as f:
        rows = {row["episode"]: row for row in csv.DictReader(f)}
    assert {k: v["verdict"] for k, v in rows.items()} == {k: VERDICTS[k] for k in rows} and len(rows) == 2
    assert float(rows["ep1_true"]["translation_diff_mm"]) < 30.0 < float(rows["ep1_moved"]["translation_diff_mm"])


def test_audit_on_ray_gives_the_same_verdicts(dataset, calibrated, tmp_path):
    pytest.importorskip("ray")
    r = audit(str(dataset), str(tmp_path / "audit"), CalibrationConfig(), results=str(calibrated), progress=False, engine="ray", workers=2)
    with open(r["csv"]) as f:
        verdicts = {row["episode"]: row["verdict"] for row in csv.DictReader(f)}
    assert verdicts == VERDICTS


def test_audit_needs_dataset_extrinsics(tmp_path, dataset):
    root = tmp_path / "plain"
    shutil.copytree(dataset / "ep0_true", root / "a")
    os.remove(root / "a" / "dataset_extrinsics.json")
    r = run_cli("audit", str(root), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "dataset_extrinsics.json" in r.stderr and "Traceback" not in r.stderr


def _rotation_xyz(rx, ry, rz):
    """Extrinsic x-y-z Euler angles as a matrix, written out: Rz @ Ry @ Rx."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def test_droid_convention_is_the_camera_pose_in_the_base_frame():
    v = [0.31, -0.42, 0.55, -2.1, 0.3, 1.2]
    T = droid_to_T_cam_base(v)
    R_base_cam = _rotation_xyz(*v[3:])
    assert np.allclose(T[:3, :3], R_base_cam.T, atol=1e-12)
    assert np.allclose(-T[:3, :3].T @ T[:3, 3], v[:3], atol=1e-12)  # camera centre in the base frame
    assert np.allclose(T_cam_base_to_droid(T), v, atol=1e-12)
    with pytest.raises(InputError, match="6 finite numbers"):
        droid_to_T_cam_base([0, 0, 0, 0, 0])


def test_export_json_csv_and_droid(calibrated, tmp_path):
    cal = calibrated
    poses = {k: np.asarray(v) for k, v in _poses(cal).items()}
    assert len(poses) == 4
    export_results(str(cal), "json", str(tmp_path / "x.json"))
    with open(tmp_path / "x.json") as f:
        eps = json.load(f)["episodes"]
    for name, T in poses.items():
        assert np.allclose(eps[name]["T_cam_base"], T) and np.allclose(np.asarray(eps[name]["T_base_cam"]) @ T, np.eye(4), atol=1e-9)
    export_results(str(cal), "csv", str(tmp_path / "x.csv"))
    with open(tmp_path / "x.csv") as f:
        rows = {r["episode"]: r for r in csv.DictReader(f)}
    for name, T in poses.items():
        assert np.allclose([float(rows[name][f"T_cam_base_{i}{j}"]) for i in range(4) for j in range(4)], T.ravel(), atol=1e-8)
    r = run_cli("export", str(cal), "--format", "droid", "--out", str(tmp_path / "droid.json"))
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "droid.json") as f:
        droid = json.load(f)["episodes"]
    for name, T in poses.items():
        assert np.allclose(droid_to_T_cam_base(droid[name]["camera_extrinsics"]), T, atol=1e-9)
    bad = run_cli("export", str(tmp_path / "missing"), "--out", str(tmp_path / "y.json"))
    assert bad.returncode == 2 and "not found" in bad.stderr
