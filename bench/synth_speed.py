"""Synthetic data throughput: images per second at 320x240 and 640x480 with 1 and 2 workers.

    python bench/synth_speed.py [--num 400] [--regime full]

Writes into a temporary folder (deleted afterwards); labels are produced exactly as in
`ctrnetx synth`. Two rates per row: `total` is `--num` images over the whole command (worker
start-up included), `steady` is the rate of a long job, from the extra images of a `--num` run
over a `--num / 4` run. Warm-up runs first build the decimated-mesh cache and start the process
that forks the workers.
"""

import argparse
import shutil
import tempfile
import time

from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate


def _seconds(out: str, num: int, workers: int, cfg) -> float:
    t0 = time.perf_counter()
    generate(SynthJob(out, num, seed=1, workers=workers), cfg, progress=False)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=400)
    ap.add_argument("--regime", default="full")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="ctrnetx-bench-")
    try:
        warm = config_from_options(args.regime, 160, 120, 5)
        generate(SynthJob(f"{tmp}/warm1", 8, workers=1), warm, progress=False)
        generate(SynthJob(f"{tmp}/warm2", 8, workers=2), warm, progress=False)
        small = max(1, args.num // 4)
        print(f"{'size':>9} {'workers':>7} {'images':>6} {'seconds':>8} {'total':>7} {'steady':>7}  (img/s)")
        for w, h in [(320, 240), (640, 480)]:
            for workers in (1, 2):
                cfg = config_from_options(args.regime, w, h, 5)
                t_small = _seconds(f"{tmp}/{w}x{h}_{workers}_small", small, workers, cfg)
                t_full = _seconds(f"{tmp}/{w}x{h}_{workers}", args.num, workers, cfg)
                steady = (args.num - small) / max(t_full - t_small, 1e-9)
                print(f"{w}x{h:<5} {workers:>7} {args.num:>6} {t_full:>8.1f} {args.num / t_full:>7.1f} {steady:>7.1f}", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
