"""Self-training of the keypoint network on unlabelled episodes (`ctrnetx selftrain`).

CtRNet's scheme, with CtRNet-X's pooling: an episode has one fixed camera, so each step takes a few
frames of one episode, detects keypoints (DARK values, soft-argmax gradients), pools the
confident keypoints of visible parts into one differentiable weighted Gauss-Newton PnP
(`geometry.pnp_torch`) started from the episode's current estimate, renders the robot's silhouette
at that pose in every frame (`render.silhouette`) and compares it with the robot mask predicted by
the frozen starting model. The tool is left out of the silhouette and mask pixels near the flange
are not penalised, since the mounted gripper is rarely the one in the URDF. The loss flows back
through the PnP into the keypoints. A step is weighted by `exp(-reprojection error / scale)`, so
frames whose keypoints disagree with any single pose teach little. The episode estimates follow
the detached PnP results.

Pseudo-labels (an option, `pseudo_label_weight > 0` with `refine_first`): before training, each
episode's first estimate is refined against the teacher's masks by render and compare
(`pipeline.refine`), and every step adds a heatmap loss towards the keypoints projected at that
refined pose, for keypoints that land inside the teacher's mask; the other keypoints are held to the teacher's heatmaps, so they do not
drift. Episodes whose refined silhouette agrees poorly with the masks (`min_refined_iou`) give no
pseudo-labels. `anchor_weight > 0` holds the part and mask heads to the teacher's outputs.

`mask_source="episode"` compares with each episode's own `masks/` (from a segmentation tool the
user trusts) instead of the starting model's masks.

No ground truth is read, no checkpoint is chosen by a score: the run's result is its last model.
Report accuracy on other episodes than the ones trained on (the run records which they were).

Run folder: `config.json`, `checkpoint.pt` (resume), `model.safetensors` (latest weights, with
the episode list in its metadata), `metrics.jsonl` and, with `refine_first`, `refine.json`.
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.data.episode import Episode, load_episode, robot_ref_of
from ctrnetx.data.io import keep_jsonl_records, read_image, read_mask, write_json
from ctrnetx.errors import InputError
from ctrnetx.geometry.intrinsics import in_image, rescale_pixels
from ctrnetx.geometry.pnp_torch import gauss_newton_pnp, reprojection_residuals
from ctrnetx.models.keypoint_net import KeypointNet
from ctrnetx.models.store import load_model, save_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, run_detection, used_keypoints
from ctrnetx.pipeline.detect import network_input_size, prepare
from ctrnetx.pipeline.refine import refine_pose
from ctrnetx.pipeline.visibility import decide
from ctrnetx.render.silhouette import RobotMeshes, SilhouetteSettings, arm_links, render_silhouette, silhouette_loss, tool_zone
from ctrnetx.robot.spec import load_robot
from ctrnetx.train.run_folder import RunFolder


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
    keep_pose_below: float = 0.04  # an episode's estimate follows a step's PnP only when its reprojection error is below this fraction of the diagonal
    checkpoint_every: int = 25
    seed: int = 0
    ignore_tool: bool = True  # render without the tool, no penalty near the flange (chosen on validation episodes)
    # pseudo-labels and anchors (see the module doc) are off by default: on the shifted-domain test
    # they were worse than the starting model (docs/adapting.md), like the silhouette loss alone
    refine_first: bool = False  # refine each episode's first estimate against the teacher's masks (render and compare)
    pseudo_label_weight: float = 0.0  # heatmap loss towards keypoints projected at the refined pose; 0 = silhouette only
    heatmap_weight: float = 100.0  # scale of that heatmap loss, as in supervised training
    train_backbone: bool = True  # False: only the decoder and heads learn (less to forget)
    anchor_weight: float = 0.0  # hold the part and mask heads to the teacher's outputs (BCE); 0 = free
    min_refined_iou: float = 0.3  # pseudo-labels only from episodes whose refined silhouette agrees this well with the masks
    mask_source: str = "model"  # "model": the starting model's predicted masks; "episode": each episode's masks/ folder (e.g. from a segmentation tool); "episode-ground-truth": the same for synthetic episodes, whose masks/ are the true silhouettes (an oracle experiment)


@dataclass
class _EpisodeState:
    episode: Episode
    T: torch.Tensor  # (4, 4) float64, current estimate
    teacher_masks: np.ndarray  # (T, h, w) in [0, 1], from the starting model
    T_pseudo: torch.Tensor | None = None  # (4, 4) float64, refined first estimate: the pseudo-label pose
    refine_record: dict | None = None  # frames, soft IoU before / after, seconds


def _load_episodes(paths: list[str], robot_ref: str) -> list[Episode]:
    robot = load_robot(robot_ref)
    eps = []
    for p in paths:
        if robot_ref_of(p) != robot_ref:
            raise InputError(f"episode {p} is of robot '{robot_ref_of(p)}', the model is for '{robot_ref}'")
        eps.append(load_episode(p, robot.joint_names))
    return eps


MASK_SOURCES = ("model", "episode", "episode-ground-truth")


def episode_masks(ep: Episode, height: int, width: int) -> np.ndarray:
    """The episode's own robot masks (`masks/<image stem>.png`, non-zero = robot) as `(T, height,
    width)` float32 in [0, 1] (area-averaged to that size)."""
    out = np.zeros((len(ep), height, width), dtype=np.float32)
    for i in range(len(ep)):
        m = read_mask(ep.mask_path(i))
        if m.ndim == 3:
            m = m.max(-1)
        if m.shape[:2] != (ep.intrinsics.height, ep.intrinsics.width):
            raise InputError(f"mask {ep.mask_path(i)} is {m.shape[1]}x{m.shape[0]}, the images are {ep.intrinsics.width}x{ep.intrinsics.height}")
        out[i] = cv2.resize((m > 0).astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
    return out


def _prepare_states(model: KeypointNet, episodes: list[Episode], robot, progress: bool, refine: bool = False, min_iou: float = 0.0, mask_source: str = "model") -> list[_EpisodeState | None]:
    """First estimate and masks per episode (the starting model's predictions, or the episode's
    own with `mask_source="episode"`); with `refine`, the estimate is refined against those
    masks and kept as the pseudo-label pose when the refinement raised the silhouette agreement
    to at least `min_iou` (soft IoU)."""
    states: list[_EpisodeState | None] = []
    cfg = CalibrationConfig(bootstrap=0, reselect=True)
    for ep in tqdm(episodes, desc="first estimates", unit="episode", disable=None if progress else True):
        det = run_detection(model, ep, cfg, progress=False)
        cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
        if cal.T_cam_base is None:
            tqdm.write(f"skipping {ep.root}: no first estimate ({cal.summary.get('reason', 'too few keypoints')})")
            states.append(None)
            continue
        masks = det.mask_prob if mask_source == "model" else episode_masks(ep, *det.mask_prob.shape[1:])  # "episode" or its ground-truth variant
        state = _EpisodeState(ep, torch.tensor(cal.T_cam_base, dtype=torch.float64), masks)
        if refine:
            T_ref, rec = refine_pose(robot, cal.T_cam_base, ep.joints, masks, ep.intrinsics, keypoints=used_keypoints(cal, robot, model.cfg.keypoint_set, ep.joints, det))
            state.refine_record = rec
            if rec.get("frames") and rec["soft_iou_after"] > rec["soft_iou_before"] and rec["soft_iou_after"] >= min_iou:
                state.T = state.T_pseudo = torch.tensor(T_ref, dtype=torch.float64)
        states.append(state)
    return states


def pseudo_label_loss(
    heatmaps: torch.Tensor, codec: HeatmapCodec, kp3d: torch.Tensor, T: torch.Tensor, intr, size: tuple[int, int], masks: np.ndarray, teacher_heatmaps: torch.Tensor | None = None
) -> tuple[torch.Tensor, int]:
    """Heatmap MSE `(,)` towards keypoints `kp3d (F, K, 3)` projected at pose `T (4, 4)`.

    A keypoint is labelled where it lands inside the image and inside the teacher's robot mask
    (`masks (F, h, w)`, any uniform scale, grown by 2 mask pixels): elsewhere it is hidden or the
    pose is off there. The other keypoints are pulled towards `teacher_heatmaps` (the starting
    model's, same shape as `heatmaps`), so that they do not drift; without it they are left out.
    `size` is the network input (w, h). Returns the loss and the number of keypoints labelled.
    """
    p = kp3d @ T[:3, :3].T + T[:3, 3]
    z = p[..., 2]
    uv = torch.stack([intr.fx * p[..., 0] / z.clamp_min(1e-6) + intr.cx, intr.fy * p[..., 1] / z.clamp_min(1e-6) + intr.cy], -1)
    h, w = masks.shape[1:]
    valid = in_image(uv, intr.width, intr.height, z, min_depth=1e-3)
    at_mask = rescale_pixels(uv, w / intr.width, h / intr.height).round().long()
    mu, mv = at_mask[..., 0].clamp(0, w - 1), at_mask[..., 1].clamp(0, h - 1)
    frame = torch.arange(len(kp3d))[:, None].expand_as(mu)
    grown = torch.nn.functional.max_pool2d(torch.from_numpy(masks).float()[:, None], 5, stride=1, padding=2)[:, 0]
    valid &= grown[frame, mv, mu] > 0.5
    sx, sy = size[0] / intr.width, size[1] / intr.height
    uv_in = rescale_pixels(uv, sx, sy).float()
    hm = heatmaps.float()
    target = codec.encode(uv_in, valid, (hm.shape[-1], hm.shape[-2]))
    per_kp = ((hm - target) ** 2).mean((-2, -1))
    n = int(valid.sum())
    if teacher_heatmaps is None:
        return (per_kp * valid).sum() / max(n, 1), n
    keep = ((hm - teacher_heatmaps.float()) ** 2).mean((-2, -1))
    return torch.where(valid, per_kp, keep).mean(), n


def selftrain_step(
    model: KeypointNet, robot, meshes: RobotMeshes, state: _EpisodeState, frames: np.ndarray, cfg: SelfTrainConfig, teacher: KeypointNet | None = None
) -> tuple[torch.Tensor, dict, torch.Tensor]:
    """Loss of one step on `frames` (indices) of one episode; returns (loss, record, new pose).

    `teacher` (the frozen starting model) anchors the keypoints that get no pseudo-label and the
    part and mask heads, which nothing else here trains."""
    ep = state.episode
    intr = ep.intrinsics
    size = network_input_size(model, intr.width, intr.height)
    images = [read_image(ep.image_path(int(i))) for i in frames]
    x = prepare(images, size)
    out = model(x)
    t_out = None
    if teacher is not None and (cfg.anchor_weight > 0 or (cfg.pseudo_label_weight > 0 and state.T_pseudo is not None)):
        with torch.no_grad():
            t_out = teacher(x)
    codec = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px)
    uv_in, conf = codec.decode_differentiable(out.heatmaps)
    sx, sy = size[0] / intr.width, size[1] / intr.height
    uv = rescale_pixels(uv_in, 1.0 / sx, 1.0 / sy).double()  # original px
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
    loss = weight * mask_loss
    if cfg.pseudo_label_weight > 0 and state.T_pseudo is not None:
        l_pseudo, n_pseudo = pseudo_label_loss(out.heatmaps, codec, kp3d, state.T_pseudo, intr, size, state.teacher_masks[frames], None if t_out is None else t_out.heatmaps)
        loss = loss + cfg.pseudo_label_weight * cfg.heatmap_weight * l_pseudo
        record.update(pseudo_loss=float(l_pseudo.item()), pseudo_keypoints=n_pseudo)
    if t_out is not None and cfg.anchor_weight > 0:
        # the part and mask heads get no other signal here: keep them where the teacher has them
        anchor = F.binary_cross_entropy_with_logits(out.part_logits, torch.sigmoid(t_out.part_logits)) + F.binary_cross_entropy_with_logits(out.mask_logits, torch.sigmoid(t_out.mask_logits))
        loss = loss + cfg.anchor_weight * anchor
        record["anchor_loss"] = float(anchor.item())
    return loss, record, T[0].detach()


def keeps_pose(record: dict, width: int, height: int, cfg: SelfTrainConfig) -> bool:
    """Whether a step's PnP pose replaces the episode's estimate: a diverged solve (reprojection
    errors of thousands of pixels happen when the keypoints disagree) would otherwise become the
    start of every later solve of that episode."""
    err = record.get("reprojection_px")
    return err is not None and err < cfg.keep_pose_below * float(np.hypot(width, height))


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
    if cfg.mask_source not in MASK_SOURCES:
        raise InputError(f"unknown mask source '{cfg.mask_source}': use one of {', '.join(MASK_SOURCES)}")
    torch.manual_seed(cfg.seed)
    model = load_model(cfg.init)
    teacher = copy.deepcopy(model).eval()
    robot_ref = model.cfg.robot
    robot = load_robot(robot_ref)
    episodes = _load_episodes(cfg.episodes, robot_ref)
    if cfg.mask_source == "episode":
        with_truth = [ep.root for ep in episodes if os.path.exists(os.path.join(ep.root, "ground_truth.json"))]
        if with_truth:
            raise InputError(f"{with_truth[0]} has ground_truth.json: its masks/ are the true silhouettes, which self-training must not read; use --masks episode-ground-truth to run that oracle experiment on purpose")
    run = RunFolder(cfg.out)
    run.claim({**asdict(cfg), "episodes": [os.path.abspath(p) for p in cfg.episodes]}, may_change=("steps",), what="self-training run", defaults=asdict(SelfTrainConfig(cfg.episodes, cfg.out)))
    resuming = run.has_checkpoint()
    states = _prepare_states(teacher, episodes, robot, progress, refine=cfg.refine_first and not resuming, min_iou=cfg.min_refined_iou, mask_source=cfg.mask_source)
    usable = [i for i, s in enumerate(states) if s is not None]
    if not usable:
        raise InputError("no episode has a first estimate to start from; self-training needs the starting model to find the robot")
    meshes = RobotMeshes(robot, SilhouetteSettings(), links=arm_links(robot) if cfg.ignore_tool else None)
    if refining := [{"episode": s.episode.root, **s.refine_record, "pseudo_labels": s.T_pseudo is not None} for s in states if s is not None and s.refine_record]:
        write_json(os.path.join(cfg.out, "refine.json"), refining)
    _freeze_batchnorm(model)
    model.eval()
    if not cfg.train_backbone:
        for p in model.backbone.parameters():
            p.requires_grad_(False)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    step = 0
    if resuming:
        ck = run.load()
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step = int(ck["step"])
        for i, T in ck["poses"].items():
            if states[int(i)] is not None:
                states[int(i)].T = T
        for i, T in ck.get("pseudo_poses", {}).items():  # refinement is not redone on resume
            if states[int(i)] is not None:
                states[int(i)].T_pseudo = T
    metrics_path = run.metrics_path
    keep_jsonl_records(metrics_path, lambda r: r["step"] <= step)  # steps after the checkpoint are redone
    bar = tqdm(total=cfg.steps, initial=step, desc="self-train", unit="step", disable=None if progress else True)
    t0 = time.time()
    meta = {"selftrain_episodes": [os.path.abspath(p) for p in cfg.episodes], "init": cfg.init or "built-in"}
    last: dict = {}
    while step < cfg.steps:
        rng = np.random.default_rng([cfg.seed, step])
        state = states[usable[int(rng.integers(len(usable)))]]
        n = len(state.episode)
        frames = np.sort(rng.choice(n, size=min(cfg.frames_per_step, n), replace=False))
        loss, record, T_new = selftrain_step(model, robot, meshes, state, frames, cfg, teacher)
        if not record.get("skipped"):
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            opt.step()
            record["pose_kept"] = keeps_pose(record, state.episode.intrinsics.width, state.episode.intrinsics.height, cfg)
            if record["pose_kept"]:
                state.T = T_new
        step += 1
        bar.update(1)
        bar.set_postfix(iou=record.get("soft_iou", float("nan")), reproj=record.get("reprojection_px", float("nan")))
        last = {"step": step, **record, "elapsed_s": round(time.time() - t0, 1)}
        with open(metrics_path, "a") as f:
            f.write(json.dumps(last) + "\n")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            poses = {str(i): states[i].T for i in usable}
            pseudo = {str(i): states[i].T_pseudo for i in usable if states[i].T_pseudo is not None}
            run.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "poses": poses, "pseudo_poses": pseudo})
            save_model(model, os.path.join(cfg.out, "model.safetensors"), {**meta, "step": step})
    bar.close()
    return {"steps": step, "episodes_used": len(usable), "episodes_skipped": len(states) - len(usable), "last": last, "model": os.path.join(cfg.out, "model.safetensors")}
