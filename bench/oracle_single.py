"""What single-frame PnP could reach on an episode's frames if the detector were right: each frame
solved from the true projections (under the episode's reference pose) of the keypoints that fall
in the image, optionally only those on some links, with Gaussian pixel noise.

    python bench/oracle_single.py EPISODE [--frames 200:275] [--links panda_link5,panda_link6,panda_link7] [--noise 1 2 5]

Prints single-frame AUC of ADD (DREAM's link origins, 0-100 mm) and the median ADD per noise
level. A keypoint counts when it projects inside the image in front of the camera; occlusion by
other links is not modelled, so name the links the frames show (`--links`) for a fair floor.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error, auc_add
from ctrnetx.geometry.intrinsics import project_with_depth
from ctrnetx.geometry.pnp import solve_pnp
from ctrnetx.robot.spec import load_robot


def frame_range(text: str, n: int) -> range:
    """`"A:B"` -> `range(A, B)` clipped to `n` frames; empty text -> all frames."""
    if not text:
        return range(n)
    lo, hi = (int(x) if x else None for x in text.split(":"))
    return range(*slice(lo, hi).indices(n))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("episode")
    ap.add_argument("--frames", default="", help="A:B, Python slice of frame indices (default: all)")
    ap.add_argument("--links", default="", help="comma-separated link names (default: all links)")
    ap.add_argument("--keypoint-set", default="dense")
    ap.add_argument("--noise", type=float, nargs="+", default=[1.0, 2.0, 5.0], help="pixel noise sigmas")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()

    robot = load_robot(robot_ref_of(a.episode))
    ep = load_episode(a.episode, robot.joint_names)
    T_true = np.asarray(load_ground_truth(a.episode)["T_cam_base"])
    kps = robot.keypoint_set(a.keypoint_set)
    links = set(a.links.split(",")) if a.links else set(kps.links)
    on_links = np.array([link in links for link in kps.links])
    joints = torch.as_tensor(ep.joints, dtype=torch.float64)
    pts = robot.keypoints(joints, kps.name).numpy()
    dream = robot.keypoints(joints, "dream").numpy()
    uv, z = project_with_depth(T_true, ep.intrinsics.K, pts, ep.distortion)
    w, h = ep.intrinsics.width, ep.intrinsics.height
    usable = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h) & (z > 0) & on_links
    frames = frame_range(a.frames, len(ep))
    rng = np.random.default_rng(a.seed)
    print(f"{a.episode}: frames {frames.start}-{frames.stop - 1}, links {sorted(links) if a.links else 'all'}, "
          f"median {int(np.median(usable[frames.start:frames.stop].sum(1)))} keypoints per frame")
    for sigma in a.noise:
        adds = []
        for f in frames:
            m = usable[f]
            if m.sum() < 4:
                adds.append(np.inf)
                continue
            result = solve_pnp(pts[f, m], uv[f, m] + rng.normal(0, sigma, (int(m.sum()), 2)), ep.intrinsics.K, ransac=False)  # SQPnP, then Levenberg-Marquardt
            adds.append(add_error(result.T_cam_obj if result.ok else None, T_true, dream[f]))
        adds = np.asarray(adds)
        print(f"  noise {sigma:4.1f} px: single AUC {100 * auc_add(adds):5.1f}, median ADD {1000 * np.median(adds):7.1f} mm")


if __name__ == "__main__":
    main()
