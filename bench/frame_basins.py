"""Whether a single frame's outline holds the right pose, and how close a start must be to reach
it: per frame, single mode's candidates (PnP, then the fit to the frame's outline and keypoints;
each frame on its own, as with `--no-track`), the same fit started from the reference pose, and
from the reference pose moved away from it.

    python bench/frame_basins.py DIR [DIR ...] [--model M] [--cache C] [--blocks 0:178 178:200 200:275] [--every 6] [--offsets 25 50 100 200] [--tries 3] [--per-frame]

A start `m` mm away moves the robot's centre by `m` mm in a random direction and turns the pose
by `m / 10` degrees about a random axis through that centre (seeded, the same for every model).
A fit from it "converges" when it ends within 10 mm (ADD) of the fit from the reference pose
itself. The judged share is the share of the frame's outline with an image edge within 1 px
(single mode's rule for keeping a fit and choosing a candidate). Ground truth is read to start
the fits and to score; single mode itself never sees it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from _bench_common import cached_detections, episode_name, episode_parser
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, _frame_candidates, frame_outline_config, outline_pixel_scale, resolve_config
from ctrnetx.pipeline.outline import OutlineAligner, episode_frames, robot_centre, working_view
from ctrnetx.pipeline.visibility import decide, parse_source
from ctrnetx.robot.spec import load_robot

CONVERGED_M = 0.010


def moved_start(T: np.ndarray, centre_base: np.ndarray, offset_m: float, rng: np.random.Generator) -> np.ndarray:
    """`T (4, 4)` with the robot's centre `centre_base (3,)` (base frame) moved `offset_m` in a
    random direction and the pose turned by `offset_m * 100` degrees about a random axis through
    that centre."""
    d = rng.normal(size=3)
    axis = rng.normal(size=3)
    R = Rotation.from_rotvec(np.radians(offset_m * 100.0) * axis / np.linalg.norm(axis)).as_matrix()
    c = T[:3, :3] @ centre_base + T[:3, 3]
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = R @ (T[:3, 3] - c) + c + offset_m * d / np.linalg.norm(d)
    return out


def frame_rows(path: str, model, model_path: str | None, cache: str | None, frames: list[int], offsets_mm: list[float], tries: int) -> list[dict]:
    """One record per frame of `frames`: ADD (m) of the best candidate's PnP pose and of single
    mode's fit (the candidate with the highest judged share), the fit from the reference pose and
    both judged shares, and per offset the share of moved starts that converge."""
    cfg = dataclasses.replace(resolve_config(CalibrationConfig(), model), mode="single")
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    if ep.distortion is not None and np.any(ep.distortion != 0):
        raise SystemExit(f"{path}: distorted images are not handled here")
    T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
    det, _ = cached_detections(model, model_path, ep, path, cfg, cache)
    intr0 = ep.intrinsics
    q = torch.as_tensor(ep.joints, dtype=torch.float64)
    dream = robot.keypoints(q, "dream").numpy()
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    kp3d = robot.keypoints(q, kps.name, shrink=1.0 if cfg.keypoint_shrink is None else float(cfg.keypoint_shrink)).numpy()  # as single mode's
    source, _ = parse_source(cfg.visibility)
    vis = decide(source, list(model.cfg.part_names), det.part_prob, list(kps.parts), det.confidence, cfg.part_threshold, cfg.confidence_threshold)
    view_px = det.view_diagonal(intr0.width, intr0.height, cfg.confidence_threshold)
    thr = cfg.reprojection_threshold * view_px
    cands = _frame_candidates(robot, kps, kp3d, det, vis.keypoint_ok, intr0.K, None, intr0.width, intr0.height, thr, cfg, [None] * len(ep))
    ocfg = frame_outline_config(cfg, outline_pixel_scale(view_px, intr0.width, intr0.height))
    intr, ocfg = working_view(intr0, ocfg)
    if intr is not intr0:
        raise SystemExit(f"{path}: images larger than the outline's working view are not handled here")
    aligner = OutlineAligner(robot, dataclasses.replace(ocfg, frame_min_edge_gain=-1.0))  # every fit returned, kept or not
    rng = np.random.default_rng(0)
    rows = []
    try:
        for i in frames:
            image = episode_frames(ep, [i], None)[0]
            pts, uv = kp3d[i], det.uv[i]
            fits = []
            for label, T0, used in cands[i]:
                T, rec = aligner.align_frame(T0, ep.joints[i], image, intr, pts[used], uv[used])
                fits.append((rec["judged_share_after"], add_error(T0, T_ref, dream[i]), add_error(T, T_ref, dream[i]), used))
            if not fits:
                continue
            share, pnp_add, fit_add, used = max(fits, key=lambda f: f[0])
            T_from_ref, rec = aligner.align_frame(T_ref, ep.joints[i], image, intr, pts[used], uv[used])
            centre = robot_centre(robot, ep.joints[i][None])
            converged = {}
            for m in offsets_mm:
                ends = [aligner.align_frame(moved_start(T_ref, centre, m / 1000, rng), ep.joints[i], image, intr, pts[used], uv[used])[0] for _ in range(tries)]
                converged[m] = float(np.mean([add_error(T, T_from_ref, dream[i]) <= CONVERGED_M for T in ends]))
            rows.append({"frame": i, "pnp_m": min(f[1] for f in fits), "fit_m": fit_add, "fit_share": share, "from_reference_m": add_error(T_from_ref, T_ref, dream[i]),
                         "from_reference_share": rec["judged_share_after"], "converged": converged})
    finally:
        aligner.close()
    return rows


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--blocks", nargs="+", default=[], help="frame ranges A:B (default: the whole episode)")
    ap.add_argument("--every", type=int, default=1, help="take every Nth frame of each block")
    ap.add_argument("--offsets", type=float, nargs="+", default=[25.0, 50.0, 100.0, 200.0], help="distances (mm) of the moved starts")
    ap.add_argument("--tries", type=int, default=3, help="moved starts per distance and frame")
    ap.add_argument("--per-frame", action="store_true", help="print every frame's row")
    a = ap.parse_args()
    model = load_model(a.model)
    paths = [p for d in a.dirs for p in find_episodes(d)]
    print("| episode | frames | frames scored | PnP ADD | single mode's fit: ADD / judged share | fit from the reference: ADD / judged share | reference fit's share higher | "
          + " | ".join(f"converges from {m:g} mm" for m in a.offsets) + " |")
    print("|---" * (7 + len(a.offsets)) + "|")
    pooled: dict[tuple[int, int] | None, list[dict]] = {}
    for path in paths:
        n = len(load_episode(path, load_robot(robot_ref_of(path)).joint_names))
        blocks = [tuple(map(int, b.split(":"))) for b in a.blocks] or [(0, n)]
        for lo, hi in blocks:
            rows = frame_rows(path, model, a.model, a.cache, list(range(lo, min(hi, n), a.every)), a.offsets, a.tries)
            if a.per_frame:
                for r in rows:
                    conv = " ".join(f"{m:g}:{r['converged'][m]:.2f}" for m in a.offsets)
                    print(f"  frame {r['frame']}: PnP {1000 * r['pnp_m']:.0f} mm, fit {1000 * r['fit_m']:.0f} mm ({r['fit_share']:.2f}), from the reference {1000 * r['from_reference_m']:.0f} mm ({r['from_reference_share']:.2f}); converged {conv}")
            print(table_row(episode_name(path), f"{lo}-{hi - 1}", rows, a.offsets))
            pooled.setdefault((lo, hi) if a.blocks else None, []).extend(rows)
    if len(paths) > 1:
        for block, rows in pooled.items():
            print(table_row(f"**{len(paths)} episodes**", f"{block[0]}-{block[1] - 1}" if block else "all", rows, a.offsets))


def table_row(name: str, frames: str, rows: list[dict], offsets_mm: list[float]) -> str:
    """A markdown row: medians over `rows` (frame records of `frame_rows`), the share of frames
    whose fit from the reference ends with 2 % more of its outline on edges than single mode's,
    and the share of moved starts that converge, per offset."""
    if not rows:
        return f"| {name} | {frames} | 0 |" + " - |" * (4 + len(offsets_mm))
    med = lambda k: float(np.median([r[k] for r in rows]))  # noqa: E731
    higher = np.mean([r["from_reference_share"] > r["fit_share"] + 0.02 for r in rows])
    conv = " | ".join(f"{100 * np.mean([r['converged'][m] for r in rows]):.0f} %" for m in offsets_mm)
    return (f"| {name} | {frames} | {len(rows)} | {1000 * med('pnp_m'):.0f} mm | {1000 * med('fit_m'):.0f} mm / {med('fit_share'):.2f} | "
            f"{1000 * med('from_reference_m'):.0f} mm / {med('from_reference_share'):.2f} | {100 * higher:.0f} % | {conv} |")

if __name__ == "__main__":
    main()
