"""End-to-end calibration speed: single-frame latency, frames per second, and the time to calibrate
a 300-frame episode at 320x240 (detection + visibility + batch PnP + outline alignment, without
overlays), and the same without the outline alignment.

    python bench/calibrate_speed.py [--model M] [--frames 300] [--seed 4] [--episode DIR] [--settings FILE.yaml] [--batch-only]

The episode is synthetic (seed 4 of the `episode` regime shows the whole robot in every frame;
seed 3, used before, shows none of it, so it timed the search for a missing robot instead), or
`--episode DIR`, an episode of yours. Single-frame latency is timed on the episode's first frame,
with single mode's per-frame outline fit (its default) and without it. `--settings`: a YAML of
`CalibrationConfig` fields for every run (for timing a setting against the default);
`--batch-only` skips the single-frame latencies.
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
from ctrnetx.overrides import apply_overrides, read_settings_file
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate
from ctrnetx.robot import load_robot


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--episode", default=None, help="time this episode instead of a synthetic one")
    ap.add_argument("--settings", default=None, help="YAML of CalibrationConfig fields")
    ap.add_argument("--batch-only", action="store_true", help="time the whole episode only")
    args = ap.parse_args()
    torch.set_num_threads(2)
    overrides = read_settings_file(args.settings) if args.settings else {}

    def config(**fields) -> CalibrationConfig:
        return apply_overrides(CalibrationConfig(**fields), overrides)

    tmp = tempfile.mkdtemp(prefix="ctrnetx-bench-")
    try:
        if args.episode:
            ep_dir = args.episode
        else:
            generate(SynthJob(tmp, 1, seed=args.seed, workers=2), config_from_options("episode", 320, 240, args.frames), progress=False)
            ep_dir = os.path.join(tmp, "episodes", "episode_00000")
        robot = load_robot("panda")
        ep = load_episode(ep_dir, robot.joint_names)
        model = load_model(args.model)
        one = load_episode(ep_dir, robot.joint_names)
        one.image_names, one.joints = one.image_names[:1], one.joints[:1]
        for outline in () if args.batch_only else (True, False):
            cfg1 = config(mode="single", batch_size=1, bootstrap=0, outline=outline)
            calibrate(one, robot, model, cfg1, progress=False)
            lat = []
            for _ in range(10):
                t0 = time.perf_counter()
                cal = calibrate(one, robot, model, cfg1, progress=False)
                lat.append(time.perf_counter() - t0)
            lat.sort()
            print(f"single-frame latency (read, detect, visibility, PnP{', outline fit' if outline else ''}): median {1000 * lat[len(lat) // 2]:.1f} ms, "
                  f"{cal.summary['keypoints_used']} keypoints used")
        for outline in (True, False):
            t0 = time.perf_counter()
            cal = calibrate(ep, robot, model, config(mode="batch", bootstrap=30, outline=outline), progress=False)
            dt = time.perf_counter() - t0
            extra = f", outline alignment {cal.summary['outline']['seconds']:.1f} s on {cal.summary['outline']['frames']} configurations" if outline else ""
            print(f"{len(ep)}-frame episode at 320x240, batch mode{'' if outline else ' without the outline'}: {dt:.1f} s ({len(ep) / dt:.1f} frames/s end to end), "
                  f"{cal.summary['keypoints_used']} keypoints used{extra}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
