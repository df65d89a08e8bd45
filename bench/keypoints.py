"""Keypoint detector benchmark: pixel error and PCK of argmax vs soft-argmax vs DARK with the same
network on held-out synthetic frames, and inference speed at batch 1 and 8.

    python bench/keypoints.py --data DIR [--model M] [--frames 300]

DIR is a synthetic frame dataset the model never saw (make one with a new seed:
`ctrnetx synth DIR --regime partial --num 300 --seed 99`).
"""

import argparse
import time

import torch

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.data.frames import FrameDataset, list_frames
from ctrnetx.models.inference import inference_model
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import network_input_size
from ctrnetx.train.keypoints import collate_frames, validate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", action="append", required=True)
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    torch.set_num_threads(2)
    model = load_model(args.model)
    cfg = model.cfg
    files = list_frames(args.data)[: args.frames]
    ds = FrameDataset(files, cfg.keypoint_set, list(cfg.part_names), (cfg.input_width, cfg.input_height), None)
    loader = torch.utils.data.DataLoader(ds, batch_size=16, collate_fn=collate_frames)
    res = validate(model, loader, HeatmapCodec(cfg.stride, cfg.sigma_px))
    print(f"held-out frames: {len(ds)}   visible keypoints: {res['dark']['n']}")
    print(f"{'decoder':>12} {'median px':>9} {'mean px':>8} {'PCK@2':>6} {'PCK@5':>6}")
    for m in ("argmax", "soft_argmax", "dark"):
        r = res[m]
        print(f"{m:>12} {r['median_px']:>9.2f} {r['mean_px']:>8.2f} {r['pck2']:>6.3f} {r['pck5']:>6.3f}")
    print(f"mask IoU {res['mask_iou']:.3f}   part-visibility accuracy {res['part_accuracy']:.3f}")
    w, h = network_input_size(model, 320, 240)
    print(f"\ninference on 320x240 frames (network input {w}x{h}), {torch.get_num_threads()} threads:")
    with torch.no_grad():
        for label, net in (("as trained", model), ("BatchNorm folded (what the pipeline runs)", inference_model(model))):
            for bs in (1, 8):
                x = torch.rand(bs, 3, h, w).contiguous(memory_format=torch.channels_last)
                for _ in range(3):
                    net(x)
                n, t0 = 0, time.perf_counter()
                while time.perf_counter() - t0 < 5.0:
                    net(x)
                    n += bs
                dt = time.perf_counter() - t0
                print(f"  {label}, batch {bs}: {n / dt:6.1f} frames/s ({1000 * dt / n:5.1f} ms/frame)")


if __name__ == "__main__":
    main()
