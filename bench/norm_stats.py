"""Write a copy of a keypoint model whose BatchNorm statistics are re-estimated on one episode's
own frames (test-time normalisation, no labels), mixed with the model's own statistics, to
measure with `bench/real.py` whether the detector transfers better to that camera.

    python bench/norm_stats.py EPISODE OUT.safetensors [--model M] [--share 1.0]
    python bench/real.py EPISODE --model OUT.safetensors --cache C

`--share` is the weight of the episode's statistics (1: replace the model's, 0.5: their mean).
The frames go through the network at the input size detection uses, in batches of 8 in a fixed
random order; each BatchNorm layer averages the statistics of all batches.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from torch import nn

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.data.io import read_image
from ctrnetx.models.store import load_model, save_model
from ctrnetx.pipeline.detect import network_input_size, prepare
from ctrnetx.robot.spec import load_robot


@torch.no_grad()
def episode_statistics(model: nn.Module, images: list[np.ndarray], size: tuple[int, int], share: float, batch: int = 8) -> int:
    """Re-estimate every BatchNorm layer's running mean and variance of `model` on `images`
    (RGB uint8 `(H, W, 3)`, resized to `size` (w, h)), then mix them: `share` of the episode's,
    `1 - share` of the model's. In place; returns the number of layers changed."""
    layers = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    before = [(m.running_mean.clone(), m.running_var.clone(), m.momentum) for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # a plain average over the batches
        m.train()
    order = np.random.default_rng(0).permutation(len(images))
    for s in range(0, len(order), batch):
        model(prepare([images[i] for i in order[s : s + batch]], size))
    for m, (mean, var, momentum) in zip(layers, before):
        m.running_mean.mul_(share).add_((1 - share) * mean)
        m.running_var.mul_(share).add_((1 - share) * var)
        m.momentum = momentum
    model.eval()
    return len(layers)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("episode")
    ap.add_argument("out")
    ap.add_argument("--model", default=None)
    ap.add_argument("--share", type=float, default=1.0)
    a = ap.parse_args()
    torch.set_num_threads(2)
    robot = load_robot(robot_ref_of(a.episode))
    ep = load_episode(a.episode, robot.joint_names)
    model = load_model(a.model, robot.name)
    size = network_input_size(model, ep.intrinsics.width, ep.intrinsics.height, 1.0)
    n = episode_statistics(model, [read_image(ep.image_path(i)) for i in range(len(ep))], size, a.share)
    save_model(model, a.out)
    print(f"{a.out}: {n} BatchNorm layers re-estimated on {len(ep)} frames ({a.share:g} of the episode's statistics)")


if __name__ == "__main__":
    main()
