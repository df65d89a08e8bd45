"""Synthetic datasets on disk: frame sets (`full`, `partial`) and episodes (`episode`).

Layout::

    OUT/dataset.json                 settings, robot, keypoint set names and parts (written first)
    OUT/frames/SSS/NNNNNN.jpg        frame regimes: image (SSS = NNNNNN // 1000)
    OUT/frames/SSS/NNNNNN_seg.png    uint8: 0 background, 255 other objects, 1 + link index
    OUT/frames/SSS/NNNNNN.json       joints, K, T_cam_base, keypoint and part labels (written last)
    OUT/episodes/episode_NNNNN/      episode regime: a canonical episode plus ground_truth.json
                                     and masks/ (written in a temporary folder, then renamed)

Every sample is a pure function of (seed, index), so re-running the same command skips what is
complete and produces the same dataset whatever the number of workers or interruptions.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp
import os
import shutil
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.episode import is_robot_file, resolved_robot_ref, stored_robot_path, write_episode_files
from ctrnetx.data.io import write_image, write_json
from ctrnetx.data.scenes import REGIMES, sample_joints, sample_trajectory
from ctrnetx.data.synth import SampleMaker, SynthConfig
from ctrnetx.errors import InputError
from ctrnetx.render.synthetic import BACKGROUND, OTHER_OBJECT
from ctrnetx.robot.model import Robot
from ctrnetx.robot.spec import load_robot

FORMAT = "ctrnetx-synth/1"
SCENE_REUSE = 4  # frame regimes: samples that share one scene (appearance, clutter, lighting)


@dataclass
class SynthJob:
    out: str
    num: int
    seed: int = 0
    robot: str = "panda"
    workers: int = 1


def seg_to_png(seg: np.ndarray) -> np.ndarray:
    """Segmentation (int16, see `render.synthetic`) -> uint8 PNG values (0 bg, 255 other, 1 + link)."""
    out = (seg.astype(np.int32) + 1).clip(0, 254).astype(np.uint8)
    out[seg == BACKGROUND] = 0
    out[seg == OTHER_OBJECT] = 255
    return out


def frame_paths(out: str, index: int) -> tuple[str, str, str]:
    folder = os.path.join(out, "frames", f"{index // 1000:03d}")
    stem = os.path.join(folder, f"{index:06d}")
    return stem + ".jpg", stem + "_seg.png", stem + ".json"


def _with_defaults(stored: dict, defaults: dict) -> dict:
    """`stored` settings with the fields it lacks (added to the engine later, whose defaults keep
    the behaviour it was made with) taken from `defaults`, recursively."""
    out = dict(stored)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(value, dict) and isinstance(out[key], dict):
            out[key] = _with_defaults(out[key], value)
    return out


def _same_robot(stored: str, job: SynthJob) -> bool:
    """Whether a dataset's stored robot reference names the job's robot (file paths compared
    where they lead, so that a dataset written before paths were stored relative to it resumes)."""
    ref = resolved_robot_ref(stored, job.out)
    if is_robot_file(ref) and is_robot_file(job.robot):
        return os.path.abspath(ref) == os.path.abspath(job.robot)
    return ref == job.robot


def _manifest(job: SynthJob, cfg: SynthConfig, robot: Robot) -> dict:
    return {
        "format": FORMAT,
        "regime": cfg.regime,
        "robot": stored_robot_path(job.robot, job.out) if is_robot_file(job.robot) else job.robot,
        "seed": job.seed,
        "num": job.num,
        "joint_names": list(robot.joint_names),
        "link_names": list(robot.link_names),
        "parts": {p: list(links) for p, links in robot.parts.items()},
        "keypoint_sets": {n: {"names": list(robot.keypoint_set(n).names), "parts": list(robot.keypoint_set(n).parts)} for n in cfg.labels.keypoint_sets},
        "config": asdict(cfg),
    }


_worker: dict = {}


def _init_worker(robot_ref: str, cfg: SynthConfig) -> None:
    robot = load_robot(robot_ref)
    _worker["maker"] = SampleMaker(robot, cfg)
    _worker["robot"] = robot
    _worker["cfg"] = cfg


def _sample_meta(robot: Robot, scene, q, frame: dict) -> dict:
    return {
        "joints": [float(x) for x in q],
        "extra_joints": frame["extra_joints"],
        "K": scene.intr.K.tolist(),
        "width": scene.intr.width,
        "height": scene.intr.height,
        "T_cam_base": np.asarray(scene.T_cam_base).tolist(),
        "tool": scene.tool_mode,
        **frame["labels"],
    }


def _make_frame_group(args: tuple[str, int, int, list[int]]) -> int:
    out, seed, group, indices = args
    maker: SampleMaker = _worker["maker"]
    robot, cfg = _worker["robot"], _worker["cfg"]
    rng = np.random.default_rng([seed, group])
    home = np.asarray(robot.default_home(), dtype=np.float64)
    scene = None
    done = 0
    for i in range(group * SCENE_REUSE, (group + 1) * SCENE_REUSE):
        srng = np.random.default_rng([seed, group, i])
        q = sample_joints(robot, srng, cfg.joints, home)
        scene = maker.new_scene(rng, q, cfg.regime) if scene is None else maker.reframe(srng, scene, q, cfg.regime)
        if i not in indices:
            continue
        frame = maker.render_frame(srng, scene, q)
        img_p, seg_p, meta_p = frame_paths(out, i)
        os.makedirs(os.path.dirname(img_p), exist_ok=True)
        write_image(img_p, frame["rgb"], jpeg_quality=92)
        write_image(seg_p, seg_to_png(frame["seg"]))
        write_json(meta_p, _sample_meta(robot, scene, q, frame), compact=True)
        done += 1
    return done


def _make_episode(args: tuple[str, int, int]) -> int:
    out, seed, index = args
    maker: SampleMaker = _worker["maker"]
    robot, cfg = _worker["robot"], _worker["cfg"]
    rng = np.random.default_rng([seed, index])
    home = np.asarray(robot.default_home(), dtype=np.float64)
    traj = sample_trajectory(robot, rng, cfg.frames, cfg.joints, home)
    regime = "partial" if rng.random() < cfg.p_episode_partial else "full"
    scene = maker.new_scene(rng, traj[len(traj) // 2], regime)
    final = os.path.join(out, "episodes", f"episode_{index:05d}")
    tmp = final + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(os.path.join(tmp, "images"))
    os.makedirs(os.path.join(tmp, "masks"))
    names, frames_meta = [], []
    for t, q in enumerate(traj):
        frame = maker.render_frame(rng, scene, q)
        name = f"{t:05d}.jpg"
        write_image(os.path.join(tmp, "images", name), frame["rgb"], jpeg_quality=92)
        write_image(os.path.join(tmp, "masks", f"{t:05d}.png"), np.where(frame["seg"] >= 0, 255, 0).astype(np.uint8))
        names.append(name)
        meta = _sample_meta(robot, scene, q, frame)
        frames_meta.append({"image": name, "keypoints": meta["keypoints"], "parts": meta["parts"]})
    write_episode_files(tmp, scene.intr, names, traj, robot.joint_names, _worker_robot_ref())
    write_json(
        os.path.join(tmp, "ground_truth.json"),
        {"T_cam_base": np.asarray(scene.T_cam_base).tolist(), "camera_regime": regime, "tool": scene.tool_mode, "extra_joints": frame["extra_joints"], "frames": frames_meta},
    )
    shutil.rmtree(final, ignore_errors=True)
    os.rename(tmp, final)
    return len(traj)


def _worker_robot_ref() -> str:
    return _worker["robot_ref"]


def pending_work(job: SynthJob, cfg: SynthConfig) -> list:
    """Tasks still to do: frame groups with missing samples, or missing episodes."""
    if cfg.regime == "episode":
        return [(job.out, job.seed, i) for i in range(job.num) if not os.path.exists(os.path.join(job.out, "episodes", f"episode_{i:05d}", "ground_truth.json"))]
    groups: dict[int, list[int]] = {}
    for i in range(job.num):
        if not os.path.exists(frame_paths(job.out, i)[2]):
            groups.setdefault(i // SCENE_REUSE, []).append(i)
    return [(job.out, job.seed, g, idx) for g, idx in sorted(groups.items())]


def generate(job: SynthJob, cfg: SynthConfig, progress: bool = True, leave_bar: bool = True) -> dict:
    """Generate (or finish) a synthetic dataset. Returns the manifest. Resumable and deterministic."""
    if cfg.regime not in REGIMES:
        raise InputError(f"unknown regime '{cfg.regime}': use one of {', '.join(REGIMES)}")
    if job.num < 1:
        raise InputError("--num must be at least 1")
    if cfg.width < 32 or cfg.height < 32:
        raise InputError(f"image size {cfg.width}x{cfg.height} is too small; use at least 32x32")
    bg_dir = cfg.randomization.background.photo_dir
    if bg_dir and not os.path.isdir(bg_dir):
        raise InputError(f"background folder not found: {bg_dir}")
    robot = load_robot(job.robot)
    os.makedirs(job.out, exist_ok=True)
    manifest = _manifest(job, cfg, robot)
    mpath = os.path.join(job.out, "dataset.json")
    if os.path.exists(mpath):
        with open(mpath) as f:
            old = json.load(f)
        if isinstance(old.get("config"), dict):  # settings added since it was made: their defaults
            old["config"] = _with_defaults(old["config"], json.loads(json.dumps(asdict(SynthConfig()))))
        old["robot"] = manifest["robot"] if _same_robot(str(old.get("robot")), job) else old.get("robot")
        same = {k: v for k, v in old.items() if k != "num"} == {k: v for k, v in json.loads(json.dumps(manifest)).items() if k != "num"}
        if not same:
            raise InputError(f"{job.out} already holds a dataset made with other settings; choose a new output folder")
        manifest["num"] = max(job.num, int(old.get("num", 0)))
    write_json(mpath, manifest)
    tasks = pending_work(job, cfg)
    total = job.num * (cfg.frames if cfg.regime == "episode" else 1)
    remaining = len(tasks) * cfg.frames if cfg.regime == "episode" else sum(len(t[3]) for t in tasks)
    fn = _make_episode if cfg.regime == "episode" else _make_frame_group
    bar = tqdm(total=total, initial=total - remaining, unit="img", desc=f"synth {cfg.regime}", disable=not progress, leave=leave_bar)
    if job.workers <= 1:
        _init_worker(job.robot, cfg)
        _worker["robot_ref"] = job.robot
        for t in tasks:
            bar.update(fn(t))
    else:
        # a fork of this process could hang in a thread pool torch already started here; the fork
        # server is a clean process with the modules imported once, so workers still start fast
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        with ctx.Pool(job.workers, initializer=_init_pool_worker, initargs=(job.robot, cfg)) as pool:
            for n in pool.imap_unordered(fn, tasks):
                bar.update(n)
    bar.close()
    return manifest


def _init_pool_worker(robot_ref: str, cfg: SynthConfig) -> None:
    # one thread per worker: the workers already fill the cores
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    _init_worker(robot_ref, cfg)
    _worker["robot_ref"] = robot_ref


def config_from_options(regime: str, width: int, height: int, frames: int, backgrounds: str | None = None) -> SynthConfig:
    cfg = SynthConfig(regime=regime, width=width, height=height, frames=frames)
    if backgrounds:
        cfg = dataclasses.replace(cfg, randomization=dataclasses.replace(cfg.randomization, background=dataclasses.replace(cfg.randomization.background, photo_dir=backgrounds)))
    return cfg
