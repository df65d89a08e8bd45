"""Convert datasets people have into canonical episodes (`ctrnetx convert`).

Formats:
- `dream`: an NDDS directory (DREAM): `NNNNNN.rgb.jpg` + `NNNNNN.json` per frame (keypoints with
  camera-frame `location` and `projected_location`, joints in `sim_state.joints`) and
  `_camera_settings.json`. Ground truth `T_cam_base` comes from aligning the annotated 3D keypoints
  with forward kinematics (Kabsch), per frame; the median is stored.
- `droid`: a raw DROID episode: `trajectory.h5` (joint positions) and one camera's MP4, with the
  intrinsics from a sidecar JSON (`{"K": ..., "width": W, "height": H}`), since the SVO files
  need the ZED SDK. Frame i of the video is matched with step i of the trajectory. The camera
  extrinsic DROID stores for that camera (`observation/camera_extrinsics/<serial>_left`, the
  camera pose in the base frame) is written to `dataset_extrinsics.json` as `T_cam_base`
  (`ctrnetx.data.conventions`), not as ground truth.
- `ctrnetx-panda`: one episode folder of the CtRNet-X Panda dataset: `info.json` with
  `calibration_info.intrinsic` (3x3), `calibration_info.extrinsic` (`[[rx, ry, rz, tx, ty, tz]]`:
  axis-angle and translation in metres of the base in the camera frame, CtRNet's `cTr`) and
  `steps` (timestamp -> `img_file`, 7 `joint_angles`), images beside it. Frames keep the time order
  of their timestamps; the extrinsic is written as ground truth and as the dataset's extrinsics.
- `folder`: a plain folder of images, one joint file per image (`<stem>.txt` or `.npy`, or one
  `joints.csv`/`joints.txt` with a row per image in sorted image order) and a K text file.
"""

from __future__ import annotations

import glob
import json
import os
import shutil

import numpy as np
import torch

from ctrnetx.data.episode import write_episode_files
from ctrnetx.data.io import write_image, write_json
from ctrnetx.errors import InputError
from ctrnetx.geometry.intrinsics import Intrinsics
from ctrnetx.robot.model import Robot

FORMATS = ("dream", "droid", "ctrnetx-panda", "folder")
IMAGE_EXTS = (".png", ".jpg", ".jpeg")


def kabsch(p_src: np.ndarray, p_dst: np.ndarray) -> np.ndarray:
    """Rigid `T_dst_src` (4x4) minimising ||T p_src - p_dst|| over points `(N, 3)`, N >= 3."""
    cs, cd = p_src.mean(0), p_dst.mean(0)
    H = (p_src - cs).T @ (p_dst - cd)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cd - R @ cs
    return T


def _load_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise InputError(f"file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{path} is not valid JSON ({e.msg} at line {e.lineno})") from None


def _joint_vector(names_values: dict[str, float], robot: Robot, where: str) -> list[float]:
    out = []
    for jn in robot.joint_names:
        if jn in names_values:
            out.append(float(names_values[jn]))
            continue
        alt = [k for k in names_values if k.endswith(jn) or jn.endswith(k)]
        if not alt:
            raise InputError(f"{where}: no value for joint '{jn}' (found {', '.join(list(names_values)[:8])})")
        out.append(float(names_values[alt[0]]))
    return out


def convert_dream(src: str, out: str, robot: Robot, keypoint_set: str = "dream", units: str = "auto") -> dict:
    cam = _load_json(os.path.join(src, "_camera_settings.json"))
    try:
        s = cam["camera_settings"][0]
        ii, size = s["intrinsic_settings"], s["captured_image_size"]
        intr = Intrinsics(float(ii["fx"]), float(ii["fy"]), float(ii["cx"]), float(ii["cy"]), int(size["width"]), int(size["height"]))
    except (KeyError, IndexError, TypeError):
        raise InputError(f"{src}/_camera_settings.json lacks camera_settings[0].intrinsic_settings / captured_image_size") from None
    metas = sorted(p for p in glob.glob(os.path.join(src, "*.json")) if not os.path.basename(p).startswith("_"))
    if not metas:
        raise InputError(f"no frame annotations (*.json) in {src}")
    kps = robot.keypoint_set(keypoint_set)
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    names, joints, T_frames, skipped = [], [], [], []
    for mp in metas:
        stem = os.path.basename(mp)[: -len(".json")]
        img = next((os.path.join(src, stem + ext) for ext in (".rgb.jpg", ".rgb.png", ".jpg", ".png") if os.path.exists(os.path.join(src, stem + ext))), None)
        if img is None:
            skipped.append(stem)
            continue
        d = _load_json(mp)
        try:
            sim_joints = {j["name"]: j["position"] for j in d["sim_state"]["joints"]}
            obj = d["objects"][0]
        except (KeyError, IndexError, TypeError):
            raise InputError(f"{mp}: expected sim_state.joints and objects[0].keypoints (NDDS / DREAM format)") from None
        q = _joint_vector(sim_joints, robot, mp)
        name = stem + os.path.splitext(img)[1]
        shutil.copyfile(img, os.path.join(out, "images", name))
        names.append(name)
        joints.append(q)
        loc = {k["name"]: k["location"] for k in obj.get("keypoints", [])}
        common = [i for i, n in enumerate(kps.names) if n in loc]
        if len(common) >= 3:
            p_cam = np.array([loc[kps.names[i]] for i in common], dtype=np.float64)
            p_base = robot.keypoints(torch.tensor([q], dtype=torch.float64), keypoint_set)[0].numpy()[common]
            # NDDS writes centimetres; "auto" compares the annotated spread with the robot's own size
            ratio = np.linalg.norm(p_cam - p_cam.mean(0)) / max(np.linalg.norm(p_base - p_base.mean(0)), 1e-9)
            scale = 0.01 if (units == "cm" or (units == "auto" and ratio > 10)) else 1.0
            T_frames.append(kabsch(p_base, p_cam * scale))
    if not names:
        raise InputError(f"no frames with images found in {src}")
    write_episode_files(out, intr, names, np.asarray(joints), robot.joint_names, robot.name)
    info = {"frames": len(names), "source": os.path.abspath(src), "format": "dream", "skipped_without_image": len(skipped)}
    if skipped:
        info["note"] = f"{len(skipped)} annotation(s) without an image were skipped (first: {skipped[0]}.json)"
    if T_frames:
        t = np.stack([T[:3, 3] for T in T_frames])
        best = int(np.argmin(np.linalg.norm(t - np.median(t, 0), axis=1)))
        write_json(os.path.join(out, "ground_truth.json"), {"T_cam_base": T_frames[best].tolist(), "source": "DREAM keypoint annotations (Kabsch per frame, median frame)"})
        info["ground_truth"] = True
    return info


def convert_droid(src: str, out: str, robot: Robot, intrinsics_file: str | None, camera: str | None = None, stride: int = 1) -> dict:
    try:
        import av
        import h5py
    except ImportError:
        raise InputError("converting DROID needs h5py and av: pip install 'ctrnetx[droid]'") from None
    if not intrinsics_file:
        raise InputError("DROID conversion needs --intrinsics FILE (JSON with K, width, height of the chosen camera)")
    intr = Intrinsics.from_json_file(intrinsics_file)
    traj = os.path.join(src, "trajectory.h5")
    if not os.path.exists(traj):
        raise InputError(f"no trajectory.h5 in {src}")
    videos = sorted(glob.glob(os.path.join(src, "recordings", "MP4", "*.mp4")))
    videos = [v for v in videos if "stereo" not in os.path.basename(v)]
    if camera:
        videos = [v for v in videos if os.path.basename(v).startswith(camera)]
    if not videos:
        raise InputError(f"no MP4 recording{' for camera ' + camera if camera else ''} under {src}/recordings/MP4")
    serial = os.path.splitext(os.path.basename(videos[0]))[0]
    with h5py.File(traj, "r") as f:
        key = "observation/robot_state/joint_positions"
        if key not in f:
            raise InputError(f"{traj} has no {key}")
        q_all = np.asarray(f[key], dtype=np.float64)
        ext_key = f"observation/camera_extrinsics/{serial}_left"
        extrinsics = np.asarray(f[ext_key], dtype=np.float64) if ext_key in f else None
    if q_all.ndim != 2 or q_all.shape[1] != robot.num_joints:
        raise InputError(f"{traj}: joint positions have shape {q_all.shape}, robot '{robot.name}' has {robot.num_joints} joints")
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    names, joints = [], []
    with av.open(videos[0]) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i >= len(q_all):
                break
            if i % stride:
                continue
            rgb = frame.to_ndarray(format="rgb24")
            if rgb.shape[1] != intr.width or rgb.shape[0] != intr.height:
                raise InputError(f"video frames are {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics say {intr.width}x{intr.height}")
            name = f"{i:06d}.jpg"
            write_image(os.path.join(out, "images", name), rgb)
            names.append(name)
            joints.append(q_all[i])
    if not names:
        raise InputError(f"no frames decoded from {videos[0]}")
    write_episode_files(out, intr, names, np.asarray(joints), robot.joint_names, robot.name)
    info = {"frames": len(names), "source": os.path.abspath(src), "video": videos[0], "format": "droid"}
    if extrinsics is not None:
        info["dataset_extrinsics"] = _write_droid_extrinsics(out, extrinsics, [int(n[:6]) for n in names], f"{serial}_left", traj)
    return info


def _write_droid_extrinsics(out: str, rows: np.ndarray, steps: list[int], name: str, traj: str) -> str:
    """dataset_extrinsics.json from DROID's per-step camera extrinsics `rows (S, 6)` at the kept
    `steps` (their median; how far they vary is recorded)."""
    from ctrnetx.data.conventions import droid_to_T_cam_base, write_dataset_extrinsics

    if rows.ndim != 2 or rows.shape[1] != 6 or rows.shape[0] <= max(steps):
        raise InputError(f"{traj}: observation/camera_extrinsics/{name} has shape {rows.shape}; DROID stores 6 numbers per step")
    kept = rows[steps]
    finite = kept[np.all(np.isfinite(kept), axis=1)]
    if not len(finite):
        raise InputError(f"{traj}: observation/camera_extrinsics/{name} holds no finite values")
    vector = np.median(finite, axis=0)
    spread = float(np.abs(finite[:, :3] - vector[:3]).max())
    return write_dataset_extrinsics(
        out, droid_to_T_cam_base(vector), f"DROID trajectory.h5 observation/camera_extrinsics/{name} (median over {len(finite)} steps)",
        droid_camera=name, droid_vector=[float(x) for x in vector], translation_spread_over_steps_m=spread,
    )


def convert_ctrnetx_panda(src: str, out: str, robot: Robot) -> dict:
    info = _load_json(os.path.join(src, "info.json"))
    try:
        calib = info["calibration_info"]
        K = np.asarray(calib["intrinsic"], dtype=np.float64).reshape(3, 3)
        extrinsic = np.asarray(calib["extrinsic"], dtype=np.float64).reshape(6)
        steps = info["steps"]
        items = sorted(steps.items(), key=lambda kv: float(kv[0]))
        frames = [(str(v["img_file"]), np.asarray(v["joint_angles"], dtype=np.float64)) for _, v in items]
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{src}/info.json lacks calibration_info.intrinsic (3x3), calibration_info.extrinsic (6 numbers) or steps with img_file and joint_angles") from None
    if not frames:
        raise InputError(f"{src}/info.json has no steps")
    bad = [name for name, q in frames if q.shape != (robot.num_joints,) or not np.all(np.isfinite(q))]
    if bad:
        raise InputError(f"{src}/info.json: step {bad[0]} needs {robot.num_joints} finite joint angles for robot '{robot.name}'")
    missing = [name for name, _ in frames if not os.path.exists(os.path.join(src, name))]
    if missing:
        raise InputError(f"{len(missing)} image(s) named in info.json are missing from {src}, for example {missing[0]}")
    from ctrnetx.data.io import read_image
    from ctrnetx.geometry.se3 import axis_angle_to_matrix

    first = read_image(os.path.join(src, frames[0][0]))
    intr = Intrinsics.from_K(K, first.shape[1], first.shape[0])
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    for name, _ in frames:
        shutil.copyfile(os.path.join(src, name), os.path.join(out, "images", name))
    write_episode_files(out, intr, [n for n, _ in frames], np.stack([q for _, q in frames]), robot.joint_names, robot.name)
    T = np.eye(4)
    T[:3, :3] = axis_angle_to_matrix(torch.tensor(extrinsic[:3])).numpy()
    T[:3, 3] = extrinsic[3:]
    source = "CtRNet-X Panda dataset info.json calibration_info.extrinsic"
    write_json(os.path.join(out, "ground_truth.json"), {"T_cam_base": T.tolist(), "source": source})
    from ctrnetx.data.conventions import write_dataset_extrinsics

    write_dataset_extrinsics(out, T, source)
    return {"frames": len(frames), "source": os.path.abspath(src), "format": "ctrnetx-panda", "ground_truth": True, "dataset_extrinsics": os.path.join(out, "dataset_extrinsics.json")}


def _read_matrix(path: str, shape) -> np.ndarray:
    try:
        a = np.load(path) if path.endswith(".npy") else np.loadtxt(path, delimiter=None if not path.endswith(".csv") else ",")
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read numbers from {path}: {e}") from None
    a = np.asarray(a, dtype=np.float64)
    if shape is not None and a.size != int(np.prod(shape)):
        raise InputError(f"{path} holds {a.size} numbers, expected {int(np.prod(shape))}")
    return a.reshape(shape) if shape is not None else a


def convert_folder(src: str, out: str, robot: Robot, K_file: str | None) -> dict:
    images = sorted(p for p in glob.glob(os.path.join(src, "*")) if p.lower().endswith(IMAGE_EXTS))
    if not images:
        raise InputError(f"no images (png/jpg) in {src}")
    K_path = K_file or next((os.path.join(src, n) for n in ("K.txt", "intrinsics.txt", "camera.txt") if os.path.exists(os.path.join(src, n))), None)
    if not K_path:
        raise InputError(f"no K file: pass --K FILE (3x3 numbers) or put K.txt in {src}")
    K = _read_matrix(K_path, (3, 3))
    from ctrnetx.data.io import read_image

    first = read_image(images[0])
    intr = Intrinsics.from_K(K, first.shape[1], first.shape[0])
    table = next((os.path.join(src, n) for n in ("joints.csv", "joints.txt") if os.path.exists(os.path.join(src, n))), None)
    if table:
        Q = _read_matrix(table, None)
        Q = Q.reshape(len(Q), -1) if Q.ndim == 2 else Q.reshape(1, -1)
        if len(Q) != len(images):
            raise InputError(f"{table} has {len(Q)} rows but there are {len(images)} images")
    else:
        rows = []
        for im in images:
            stem = os.path.splitext(im)[0]
            jf = next((stem + e for e in (".txt", ".npy", ".csv") if os.path.exists(stem + e)), None)
            if jf is None:
                raise InputError(f"no joint file for {os.path.basename(im)}: expected {os.path.basename(stem)}.txt or .npy")
            row = _read_matrix(jf, None).reshape(-1)
            if len(row) != robot.num_joints:
                raise InputError(f"{jf} holds {len(row)} joint values, robot '{robot.name}' has {robot.num_joints} joints; fix that file")
            rows.append(row)
        Q = np.stack(rows)
    if Q.shape[1] != robot.num_joints:
        raise InputError(f"joint files hold {Q.shape[1]} values per frame, robot '{robot.name}' has {robot.num_joints} joints")
    bad_rows = np.nonzero(~np.all(np.isfinite(Q), axis=1))[0]
    if len(bad_rows):
        where = table or os.path.splitext(images[bad_rows[0]])[0] + " (joint file)"
        raise InputError(f"joint values contain NaN or infinity: {where}, frame {os.path.basename(images[bad_rows[0]])}; fix or remove it")
    for im in images:  # every image must decode and match the first one's size, before anything is written
        img = read_image(im)
        if img.shape[:2] != first.shape[:2]:
            raise InputError(f"{im} is {img.shape[1]}x{img.shape[0]}, the first image is {first.shape[1]}x{first.shape[0]}; all frames need one size")
    os.makedirs(os.path.join(out, "images"), exist_ok=True)
    names = []
    for im in images:
        name = os.path.basename(im)
        shutil.copyfile(im, os.path.join(out, "images", name))
        names.append(name)
    write_episode_files(out, intr, names, Q, robot.joint_names, robot.name)
    return {"frames": len(names), "source": os.path.abspath(src), "format": "folder"}


def convert(src: str, fmt: str, out: str, robot: Robot, **options) -> dict:
    """Convert `src` in format `fmt` into a canonical episode at `out` (see the module docstring)."""
    if not os.path.isdir(src):
        raise InputError(f"source folder not found: {src}")
    if os.path.exists(os.path.join(out, "joints.csv")):
        raise InputError(f"{out} already holds an episode; choose a new --out folder")
    if fmt == "dream":
        return convert_dream(src, out, robot, units=options.get("units") or "auto")
    if fmt == "droid":
        return convert_droid(src, out, robot, options.get("intrinsics"), options.get("camera"), int(options.get("stride") or 1))
    if fmt == "ctrnetx-panda":
        return convert_ctrnetx_panda(src, out, robot)
    if fmt == "folder":
        return convert_folder(src, out, robot, options.get("K"))
    raise InputError(f"unknown format '{fmt}': use one of {', '.join(FORMATS)}")
