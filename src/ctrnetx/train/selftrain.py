"""Self-training of the keypoint network on unlabelled episodes (`ctrnetx selftrain`).

CtRNet's scheme, with CtRNet-X's pooling: an episode has one fixed camera, so each step takes a few
frames of one episode, detects keypoints (DARK values, soft-argmax gradients), pools the
confident keypoints of visible parts into one differentiable weighted Gauss-Newton PnP
(`geometry.pnp_torch`) started from the episode's current estimate, renders the robot's silhouette
at that pose in every frame (`render.silhouette`) and compares it with the robot mask predicted by
the frozen starting model. The tool is left out of the silhouette and mask pixels near the flange
are not penalised, since the mounted gripper is rarely the one in the URDF. The loss flows back through the PnP into the keypoints. A step is
weighted by `exp(-reprojection error / scale)`, so frames whose keypoints disagree with any single
pose teach little. The episode estimates follow the detached PnP results.

No ground truth is read, no checkpoint is chosen by a score: the run's result is its last model.
Report accuracy on other episodes than the ones trained on (the run records which they were).

Run folder: `config.json`, `checkpoint.pt` (resume), `model.safetensors` (latest weights, with
the episode list in its metadata) and `metrics.jsonl`.
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.data.episode import Episode, load_episode, robot_ref_of
from ctrnetx.data.io import read_image, write_json
from ctrnetx.errors import InputError
from ctrnetx.geometry.pnp_torch import gauss_newton_pnp, reprojection_residuals
from ctrnetx.models.keypoint_net import KeypointNet
from ctrnetx.models.store import load_model, save_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, run_detection
from ctrnetx.pipeline.detect import network_input_size, prepare
from ctrnetx.pipeline.visibility import decide
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings, arm_links, render_silhouette, silhouette_loss, tool_zone
from ctrnetx.robot.spec import load_robot


@dataclass
class SelfTrainConfig:
    episodes: list[str]
    out: str
    init: str | None = None  # starting model; None = the built-in one
    steps: int = 300
    frames_per_step: int = 4
    lr: float = 5e-5
    gn_iterations: int = 5
    confidence_threshold: float = 0.1
    part_threshold: float = 0.5
    reprojection_scale: float = 0.01  # of the image diagonal: weight exp(-err / (scale * diag))
    checkpoint_every: int = 25
    seed: int = 0
    ignore_tool: bool = True  # render without the tool, no penalty near the flange (chosen on validation episodes)


@dataclass
class _EpisodeState:
    episode: Episode
    T: torch.Tensor  # (4, 4) float64, current estimate
    teacher_masks: np.ndarray  # (T, h, w) in [0, 1], from the starting model


def _load_episodes(paths: list[str], robot_ref: str) -> list[Episode]:
    robot = load_robot(robot_ref)
    eps = []
    for p in paths:
        if robot_ref_of(p) != robot_ref:
            raise InputError(f"episode {p} is of robot '{robot_ref_of(p)}', the model is for '{robot_ref}'")
        eps.append(load_episode(p, robot.joint_names))
    return eps


def _prepare_states(model: KeypointNet, episodes: list[Episode], robot, progress: bool) -> list[_EpisodeState | None]:
    """First estimate and predicted masks per episode, from the starting model."""
    states: list[_EpisodeState | None] = []
    cfg = CalibrationConfig(bootstrap=0, reselect=True)
    for ep in tqdm(episodes, desc="first estimates", unit="episode", disable=None if progress else True):
        det = run_detection(model, ep, cfg, progress=False)
        cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
        if cal.T_cam_base is None:
            tqdm.write(f"skipping {ep.root}: no first estimate ({cal.summary.get('reason', 'too few keypoints')})")
            states.append(None)
            continue
        states.append(_EpisodeState(ep, torch.tensor(cal.T_cam_base, dtype=torch.float64), det.mask_prob))
    return states


def selftrain_step(model: KeypointNet, robot, meshes: RobotMeshes, state: _EpisodeState, frames: np.ndarray, cfg: SelfTrainConfig) -> tuple[torch.Tensor, dict, torch.Tensor]:
    """Loss of one step on `frames` (indices) of one episode; returns (loss, record, new pose)."""
    ep = state.episode
    intr = ep.intrinsics
    size = network_input_size(model, intr.width, intr.height)
    images = [read_image(ep.image_path(int(i))) for i in frames]
    out = model(prepare(images, size))
    codec = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px)
    uv_in, conf = codec.decode_differentiable(out.heatmaps)
    sx, sy = size[0] / intr.width, size[1] / intr.height
    uv = torch.stack([(uv_in[..., 0] + 0.5) / sx - 0.5, (uv_in[..., 1] + 0.5) / sy - 0.5], -1).double()  # original px
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    vis = decide("builtin", list(model.cfg.part_names), torch.sigmoid(out.part_logits).detach().numpy(), list(kps.parts), conf.detach().numpy(), cfg.part_threshold, cfg.confidence_threshold)
    use = torch.from_numpy(vis.keypoint_ok)
    q = torch.tensor(ep.joints[frames], dtype=torch.float64)
    kp3d = robot.keypoints(q, kps.name)  # (F, K, 3)
    n_used = int(use.sum())
    if n_used < 6:
        return torch.zeros((), requires_grad=True), {"keypoints": n_used, "skipped": True}, state.T
    w = (conf.detach().double().clamp_min(0) * use).reshape(1, -1)
    K = torch.tensor(intr.K, dtype=torch.float64)[None]
    T = gauss_newton_pnp(kp3d.reshape(1, -1, 3), uv.reshape(1, -1, 2), w, K, state.T[None], iterations=cfg.gn_iterations)
    if not torch.isfinite(T).all():  # degenerate solve: never step on it
        return torch.zeros((), requires_grad=True), {"keypoints": n_used, "skipped": True, "reason": "PnP did not converge"}, state.T
    with torch.no_grad():
        r, _ = reprojection_residuals(T, kp3d.reshape(1, -1, 3), uv.reshape(1, -1, 2), K)
        err_px = float(((r.norm(dim=-1) * w).sum() / w.sum().clamp_min(1e-9)).item())
    diag = float(np.hypot(intr.width, intr.height))
    weight = float(np.exp(-err_px / (cfg.reprojection_scale * diag)))
    target = torch.tensor(state.teacher_masks[frames], dtype=torch.float32)
    h, w_px = target.shape[1:]
    K_mask = torch.tensor(intr.resized(w_px, h).K, dtype=torch.float32)
    sil = render_silhouette(robot, meshes, q.float(), T[0].float(), K_mask, h, w_px)
    zone = tool_zone(robot, q, T[0].detach(), K_mask, h, w_px) if cfg.ignore_tool else None
    mask_loss = silhouette_loss(sil, target, zone)
    if not mask_loss.requires_grad:  # no triangle lands in the image at this pose: nothing to learn
        return torch.zeros((), requires_grad=True), {"keypoints": n_used, "skipped": True, "reason": "robot outside the view at the estimate"}, state.T
    inter = (sil * target).sum()
    iou = float((inter / (sil + target - sil * target).sum().clamp_min(1e-9)).item())
    record = {"keypoints": n_used, "reprojection_px": round(err_px, 3), "weight": round(weight, 4), "mask_loss": float(mask_loss.item()), "soft_iou": round(iou, 4)}
    return weight * mask_loss, record, T[0].detach()


def _truncate_metrics(path: str, step: int) -> None:
    if not os.path.exists(path):
        return
    with open(path) as f:
        keep = [line for line in f if line.strip() and json.loads(line)["step"] <= step]
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.writelines(keep)
    os.replace(tmp, path)


def _freeze_batchnorm(model: KeypointNet) -> None:
    """Keep BatchNorm statistics and affine terms fixed: steps see a few frames of one episode."""
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)


def selftrain(cfg: SelfTrainConfig, progress: bool = True) -> dict:
    """Run (or resume) self-training; returns a summary."""
    if not cfg.episodes:
        raise InputError("no episodes to self-train on")
    torch.manual_seed(cfg.seed)
    model = load_model(cfg.init)
    teacher = copy.deepcopy(model).eval()
    robot_ref = model.cfg.robot
    robot = load_robot(robot_ref)
    episodes = _load_episodes(cfg.episodes, robot_ref)
    os.makedirs(cfg.out, exist_ok=True)
    cfg_path = os.path.join(cfg.out, "config.json")
    ckpt_path = os.path.join(cfg.out, "checkpoint.pt")
    mine = {**asdict(cfg), "episodes": [os.path.abspath(p) for p in cfg.episodes]}
    if os.path.exists(cfg_path):
        with open(cfg_path) as f:
            old = json.load(f)
        if {k: v for k, v in old.items() if k != "steps"} != {k: v for k, v in mine.items() if k != "steps"}:
            raise InputError(f"{cfg.out} holds a self-training run with other settings; use a new --out folder or the same options")
    write_json(cfg_path, mine)
    states = _prepare_states(teacher, episodes, robot, progress)
    usable = [i for i, s in enumerate(states) if s is not None]
    if not usable:
        raise InputError("no episode has a first estimate to start from; self-training needs the starting model to find the robot")
    meshes = RobotMeshes(robot, SilhouetteSettings(), links=arm_links(robot) if cfg.ignore_tool else None)
    _freeze_batchnorm(model)
    model.eval()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    step = 0
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        for i, T in ck["poses"].items():
            if states[int(i)] is not None:
                states[int(i)].T = T
    metrics_path = os.path.join(cfg.out, "metrics.jsonl")
    _truncate_metrics(metrics_path, step)  # steps after the checkpoint are redone
    bar = tqdm(total=cfg.steps, initial=step, desc="self-train", unit="step", disable=None if progress else True)
    t0 = time.time()
    meta = {"selftrain_episodes": [os.path.abspath(p) for p in cfg.episodes], "init": cfg.init or "built-in"}
    last: dict = {}
    while step < cfg.steps:
        rng = np.random.default_rng([cfg.seed, step])
        state = states[usable[int(rng.integers(len(usable)))]]
        n = len(state.episode)
        frames = np.sort(rng.choice(n, size=min(cfg.frames_per_step, n), replace=False))
        loss, record, T_new = selftrain_step(model, robot, meshes, state, frames, cfg)
        if not record.get("skipped"):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            state.T = T_new
        step += 1
        bar.update(1)
        bar.set_postfix(iou=record.get("soft_iou", float("nan")), reproj=record.get("reprojection_px", float("nan")))
        last = {"step": step, **record, "elapsed_s": round(time.time() - t0, 1)}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(last) + "\n")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            poses = {str(i): states[i].T for i in usable}
            tmp = ckpt_path + ".tmp"
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "poses": poses}, tmp)
            os.replace(tmp, ckpt_path)
            save_model(model, os.path.join(cfg.out, "model.safetensors"), {**meta, "step": step})
    bar.close()
    return {"steps": step, "episodes_used": len(usable), "episodes_skipped": len(states) - len(usable), "last": last, "model": os.path.join(cfg.out, "model.safetensors")}
