"""End-to-end calibration speed: single-frame latency, frames per second, and the time to calibrate
a 300-frame episode at 320x240 (detection + visibility + batch PnP + outline alignment, without
overlays), and the same without the outline alignment.

    python bench/calibrate_speed.py [--model M] [--frames 300]
"""

import argparse
import os
import shutil
import tempfile
import time

import torch

from ctrnetx.data.episode import load_episode
from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate
from ctrnetx.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(2)
    tmp = tempfile.mkdtemp(prefix="ctrnetx-bench-")
    try:
        generate(SynthJob(tmp, 1, seed=3, workers=2), config_from_options("episode", 320, 240, args.frames), progress=False)
        ep_dir = os.path.join(tmp, "episodes", "episode_00000")
        robot = load_robot("panda")
        ep = load_episode(ep_dir, robot.joint_names)
        model = load_model(args.model)
        one = load_episode(ep_dir, robot.joint_names)
        one.image_names, one.joints = one.image_names[:1], one.joints[:1]
        cfg1 = CalibrationConfig(mode="single", batch_size=1, bootstrap=0)
        calibrate(one, robot, model, cfg1, progress=False)
        lat = []
        for _ in range(10):
            t0 = time.perf_counter()
            calibrate(one, robot, model, cfg1, progress=False)
            lat.append(time.perf_counter() - t0)
        lat.sort()
        print(f"single-frame latency (read, detect, visibility, PnP): median {1000 * lat[len(lat) // 2]:.1f} ms")
        for outline in (True, False):
            t0 = time.perf_counter()
            cal = calibrate(ep, robot, model, CalibrationConfig(mode="batch", bootstrap=30, outline=outline), progress=False)
            dt = time.perf_counter() - t0
            extra = f", outline alignment {cal.summary['outline']['seconds']:.1f} s on {cal.summary['outline']['frames']} configurations" if outline else ""
            print(f"{len(ep)}-frame episode at 320x240, batch mode{'' if outline else ' without the outline'}: {dt:.1f} s ({len(ep) / dt:.1f} frames/s end to end), "
                  f"{cal.summary['keypoints_used']} keypoints used{extra}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
