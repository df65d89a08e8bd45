"""Loaders: a DREAM-style (NDDS) directory and a plain folder made from a synthetic episode,
converted back and compared with the episode they came from."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from ctrnetx.data.episode import load_episode
from ctrnetx.data.loaders import convert, kabsch
from ctrnetx.errors import InputError


@pytest.fixture(scope="module")
def synthetic_episode(render_episode):
    return render_episode(seed=21, frames=4, width=160, height=120)


def test_kabsch_recovers_transform():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(7, 3))
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.4, -0.3, 1.0]))[0]
    T[:3, 3] = [0.2, -0.1, 1.3]
    assert np.allclose(kabsch(p, p @ T[:3, :3].T + T[:3, 3]), T, atol=1e-9)


def _source(ep_dir, panda, dst):
    """The episode, its true T_cam_base, and a new empty folder `dst`."""
    ep = load_episode(ep_dir, panda.joint_names)
    with open(os.path.join(ep_dir, "ground_truth.json")) as f:
        T = np.asarray(json.load(f)["T_cam_base"])
    os.makedirs(dst)
    return ep, T


def _make_dream_dir(ep_dir, panda, dst):
    ep, T = _source(ep_dir, panda, dst)
    intr = ep.intrinsics
    with open(os.path.join(dst, "_camera_settings.json"), "w") as f:
        json.dump({"camera_settings": [{"intrinsic_settings": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy}, "captured_image_size": {"width": intr.width, "height": intr.height}}]}, f)
    kp = panda.keypoint_set("dream")
    for i in range(len(ep)):
        pts = panda.keypoints(torch.tensor(ep.joints[i : i + 1]), "dream")[0].numpy()
        cam = (pts @ T[:3, :3].T + T[:3, 3]) * 100.0  # NDDS: centimetres
        frame = {
            "objects": [{"class": "panda", "keypoints": [{"name": n, "location": c.tolist(), "projected_location": [0, 0]} for n, c in zip(kp.names, cam)]}],
            "sim_state": {"joints": [{"name": n, "position": float(v)} for n, v in zip(panda.joint_names, ep.joints[i])]},
        }
        with open(os.path.join(dst, f"{i:06d}.json"), "w") as f:
            json.dump(frame, f)
        shutil.copyfile(ep.image_path(i), os.path.join(dst, f"{i:06d}.rgb.jpg"))
    return ep, T


def test_dream_directory(synthetic_episode, panda, tmp_path):
    ep, T = _make_dream_dir(synthetic_episode, panda, str(tmp_path / "dream"))
    info = convert(str(tmp_path / "dream"), "dream", str(tmp_path / "ep"), panda)
    assert info["frames"] == len(ep) and info["ground_truth"]
    back = load_episode(str(tmp_path / "ep"), panda.joint_names)
    assert np.allclose(back.joints, ep.joints, atol=1e-7)
    with open(tmp_path / "ep" / "ground_truth.json") as f:
        T_back = np.asarray(json.load(f)["T_cam_base"])
    assert np.allclose(T_back, T, atol=1e-6)


def test_plain_folder(synthetic_episode, panda, tmp_path):
    ep = load_episode(synthetic_episode, panda.joint_names)
    src = tmp_path / "plain"
    src.mkdir()
    for i in range(len(ep)):
        shutil.copyfile(ep.image_path(i), src / f"f{i:03d}.jpg")
        np.savetxt(src / f"f{i:03d}.txt", ep.joints[i])
    np.savetxt(src / "K.txt", ep.intrinsics.K)
    convert(str(src), "folder", str(tmp_path / "ep"), panda)
    back = load_episode(str(tmp_path / "ep"), panda.joint_names)
    assert np.allclose(back.joints, ep.joints, atol=1e-6) and back.intrinsics == ep.intrinsics
    os.remove(src / "f001.txt")
    with pytest.raises(InputError, match="no joint file"):
        convert(str(src), "folder", str(tmp_path / "ep2"), panda)
    with pytest.raises(InputError, match="unknown format"):
        convert(str(src), "bogus", str(tmp_path / "ep3"), panda)
    np.savetxt(src / "f001.txt", ep.joints[1][:5])  # a joint file with fewer values than the others
    with pytest.raises(InputError, match="f001.txt holds 5 joint values"):
        convert(str(src), "folder", str(tmp_path / "ep4"), panda)
    np.savetxt(src / "f001.txt", ep.joints[1])
    (src / "f002.jpg").write_bytes(b"not an image")  # junk is refused by convert, not later by calibrate
    with pytest.raises(InputError, match="f002.jpg"):
        convert(str(src), "folder", str(tmp_path / "ep5"), panda)
    assert not (tmp_path / "ep5").exists()


def test_dream_reports_annotations_without_images(synthetic_episode, panda, tmp_path):
    ep, _ = _make_dream_dir(synthetic_episode, panda, str(tmp_path / "dream"))
    os.remove(tmp_path / "dream" / "000001.rgb.jpg")
    info = convert(str(tmp_path / "dream"), "dream", str(tmp_path / "ep"), panda)
    assert info["frames"] == len(ep) - 1 and info["skipped_without_image"] == 1 and "000001" in info["note"]


def _make_ctrnetx_panda_dir(ep_dir, panda, dst):
    import cv2

    ep, T = _source(ep_dir, panda, dst)
    steps = {}
    for i in range(len(ep)):
        name = f"panda_1_f{i}.png"
        cv2.imwrite(os.path.join(dst, name), cv2.imread(ep.image_path(i)))
        steps[f"{1721961385.05 + 0.033 * i:.4f}"] = {"img_file": name, "joint_angles": ep.joints[i].tolist()}
    rvec = cv2.Rodrigues(T[:3, :3])[0].ravel()
    order = list(steps.items())[::-1]  # the file's order is not the time order
    info = {"calibration_info": {"extrinsic": [[*rvec, *T[:3, 3]]], "intrinsic": ep.intrinsics.K.tolist()}, "steps": dict(order)}
    with open(os.path.join(dst, "info.json"), "w") as f:
        json.dump(info, f)
    return ep, T


def test_ctrnetx_panda_episode(synthetic_episode, panda, tmp_path):
    ep, T = _make_ctrnetx_panda_dir(synthetic_episode, panda, str(tmp_path / "panda_1"))
    info = convert(str(tmp_path / "panda_1"), "ctrnetx-panda", str(tmp_path / "ep"), panda)
    assert info["frames"] == len(ep) and info["ground_truth"]
    back = load_episode(str(tmp_path / "ep"), panda.joint_names)
    assert np.allclose(back.joints, ep.joints, atol=1e-7)  # time order restored
    assert back.intrinsics == ep.intrinsics
    with open(tmp_path / "ep" / "ground_truth.json") as f:
        assert np.allclose(np.asarray(json.load(f)["T_cam_base"]), T, atol=1e-9)
    os.remove(tmp_path / "panda_1" / "panda_1_f2.png")
    with pytest.raises(InputError, match="missing"):
        convert(str(tmp_path / "panda_1"), "ctrnetx-panda", str(tmp_path / "ep2"), panda)


def _make_droid_dir(ep, joints, vector, dst, serial="22008760"):
    """A raw DROID episode: trajectory.h5 (joint positions, the camera's extrinsic per step), the
    camera's MP4 and an intrinsics sidecar."""
    import cv2
    import h5py

    os.makedirs(os.path.join(dst, "recordings", "MP4"))
    with h5py.File(os.path.join(dst, "trajectory.h5"), "w") as f:
        f["observation/robot_state/joint_positions"] = joints
        f[f"observation/camera_extrinsics/{serial}_left"] = np.tile(np.asarray(vector, dtype=np.float64), (len(joints), 1))
        f["observation/camera_extrinsics/99999999_left"] = np.zeros((len(joints), 6))  # another camera
    intr = ep.intrinsics
    writer = cv2.VideoWriter(os.path.join(dst, "recordings", "MP4", f"{serial}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 15.0, (intr.width, intr.height))
    for i in range(len(joints)):
        writer.write(cv2.imread(ep.image_path(i)))
    writer.release()
    with open(os.path.join(dst, "intrinsics.json"), "w") as f:
        json.dump(intr.to_json(), f)
    return os.path.join(dst, "intrinsics.json")


def test_droid_episode_keeps_its_extrinsics_and_the_export_round_trips(synthetic_episode, panda, tmp_path):
    pytest.importorskip("h5py")
    pytest.importorskip("av")
    from ctrnetx.data.conventions import T_cam_base_to_droid, read_dataset_extrinsics
    from ctrnetx.pipeline.export import export_results

    ep, T = _source(synthetic_episode, panda, str(tmp_path / "unused"))
    sidecar = _make_droid_dir(ep, ep.joints, T_cam_base_to_droid(T), str(tmp_path / "droid"))
    info = convert(str(tmp_path / "droid"), "droid", str(tmp_path / "eps" / "ep"), panda, intrinsics=sidecar)
    assert info["frames"] == len(ep)
    ext = read_dataset_extrinsics(str(tmp_path / "eps" / "ep"))
    assert np.allclose(ext["T_cam_base"], T, atol=1e-9) and ext["droid_camera"] == "22008760_left"
    assert not os.path.exists(tmp_path / "eps" / "ep" / "ground_truth.json")  # a dataset's claim, not a reference
    # our estimate, exported in DROID's convention, read back by the converter
    T_est = T.copy()
    T_est[:3, 3] += [0.01, -0.02, 0.03]
    os.makedirs(tmp_path / "results" / "ep")
    with open(tmp_path / "results" / "ep" / "calibration.json", "w") as f:
        json.dump({"T_cam_base": T_est.tolist()}, f)
    export_results(str(tmp_path / "results"), "droid", str(tmp_path / "droid.json"), episodes_root=str(tmp_path / "eps"))
    with open(tmp_path / "droid.json") as f:
        row = json.load(f)["episodes"]["ep"]
    assert row["camera"] == "22008760_left"
    _make_droid_dir(ep, ep.joints, row["camera_extrinsics"], str(tmp_path / "droid2"))
    convert(str(tmp_path / "droid2"), "droid", str(tmp_path / "back"), panda, intrinsics=sidecar)
    assert np.allclose(read_dataset_extrinsics(str(tmp_path / "back"))["T_cam_base"], T_est, atol=1e-9)


def test_ctrnetx_panda_episode_writes_dataset_extrinsics(synthetic_episode, panda, tmp_path):
    from ctrnetx.data.conventions import read_dataset_extrinsics

    ep, T = _make_ctrnetx_panda_dir(synthetic_episode, panda, str(tmp_path / "panda_1"))
    convert(str(tmp_path / "panda_1"), "ctrnetx-panda", str(tmp_path / "ep"), panda)
    assert np.allclose(read_dataset_extrinsics(str(tmp_path / "ep"))["T_cam_base"], T, atol=1e-9)
