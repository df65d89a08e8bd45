"""Where the batch outline alignment on all configurations ends, depending on where it starts:
from the keypoint estimate (search radius from `OutlineConfig.search_start_px`), from the
keypoint estimate's brief alignment (`start_rounds` rounds on `start_frames` configurations, as
`outline.choose_start` aligns every start) in a narrower search, and from the reference pose in
that narrower search (where the outline's own optimum near the truth lies).

    python bench/full_alignment_starts.py DIR [DIR ...] [--search-px 6 10] [--model M] [--cache C]

For every episode with `ground_truth.json` under DIR: the ADD (DREAM's 7 link origins, mm) of the
keypoint estimate (the default pipeline with the outline off) and of each full alignment, with
the share of its outline on edges within 1 px (`OutlineConfig.keep_within_px`) after it; one
column per `--search-px` radius (px at 320 px width) for the two narrower starts. The
alignments use the default pipeline's outline settings (pixel scale from the view the network
saw), without the keep rule, so each column shows where that start leads.
"""

from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _bench_common import cached_detections, episode_name, episode_parser  # noqa: E402

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, outline_pixel_scale, resolve_config  # noqa: E402
from ctrnetx.pipeline.outline import OutlineAligner, OutlineConfig, episode_frames, representative_frames, working_view  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402


def episode_row(path: str, model, model_path: str | None, cache: str | None, radii: list[float]) -> list[str] | None:
    """One table row for the episode at `path`, or None when it has no keypoint estimate."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    cfg = resolve_config(CalibrationConfig(), model)
    det, _ = cached_detections(model, model_path, ep, path, cfg, cache)
    cal = calibrate_from_detections(ep, robot, model.cfg.keypoint_set, list(model.cfg.part_names), det, dataclasses.replace(cfg, outline=False))
    if cal.T_cam_base is None:
        return None
    T_kp = cal.T_cam_base

    def add_mm(T: np.ndarray) -> float:
        return 1000 * episode_errors(T, T_true, robot, ep.joints)["add_m"]

    w, h = ep.intrinsics.width, ep.intrinsics.height
    ocfg = OutlineConfig(pixel_scale=outline_pixel_scale(det.view_diagonal(w, h, cfg.confidence_threshold), w, h), bootstrap=0)
    intr, ocfg = working_view(ep.intrinsics, ocfg)
    size = None if intr is ep.intrinsics else (intr.width, intr.height)
    frames = representative_frames(ep.joints, ocfg.max_frames)
    few = representative_frames(ep.joints, ocfg.start_frames)
    images = episode_frames(ep, frames, size)
    aligner = OutlineAligner(robot, ocfg)
    try:
        def full(T0: np.ndarray, search_px: float | None) -> str:
            T, rec = aligner.align(T0, ep.joints[frames], images, intr, uncertainty=False, search_start_px=search_px, require_gain=False, share_within_px=ocfg.keep_within_px)
            return f"{add_mm(T):.1f} ({rec['edge_share_within_px_after']:.3f})"

        T_brief, _ = aligner.align(T_kp, ep.joints[few], episode_frames(ep, few, size), intr, rounds=ocfg.start_rounds, uncertainty=False, require_gain=False, fine=False)
        row = [episode_name(path), f"{add_mm(T_kp):.1f}", f"{add_mm(T_brief):.1f}", full(T_kp, None)]
        row += [full(T_brief, r) for r in radii]
        row += [full(T_true, r) for r in radii]
    finally:
        aligner.close()
    return row


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--search-px", type=float, nargs="+", default=[OutlineConfig.start_search_px], help="first search radius of the narrower starts (px at 320 px width)")
    args = ap.parse_args()
    model = load_model(args.model)
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    if not paths:
        raise SystemExit("error: no episode with ground_truth.json under " + ", ".join(args.dirs))
    r = args.search_px
    head = ["episode", "keypoint estimate", "its brief alignment", f"full from the estimate ({OutlineConfig.search_start_px:g} px)"]
    head += [f"full from the brief alignment ({x:g} px)" for x in r] + [f"full from the reference ({x:g} px)" for x in r]
    print("ADD mm (share of the outline on edges within 1 px after the alignment)\n")
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for path in paths:
        row = episode_row(path, model, args.model, args.cache, r)
        if row is not None:
            print("| " + " | ".join(row) + " |", flush=True)


if __name__ == "__main__":
    main()
