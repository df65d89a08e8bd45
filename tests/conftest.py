import numpy as np
import pytest
import torch


@pytest.fixture(scope="session")
def panda():
    from ctrnetx.robot import load_robot

    return load_robot("panda")


@pytest.fixture(scope="session")
def render_episode(tmp_path_factory):
    """`render_episode(seed, frames, width=320, height=240, full_view=False)`: one synthetic episode
    with ground truth, rendered into a new temporary folder; returns the episode's folder.
    `full_view` keeps the whole robot in the image (no partial-view episode)."""
    import dataclasses
    import os

    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate

    def render(seed: int, frames: int, width: int = 320, height: int = 240, full_view: bool = False) -> str:
        out = str(tmp_path_factory.mktemp(f"episode_seed{seed}_"))
        cfg = config_from_options("episode", width, height, frames)
        if full_view:
            cfg = dataclasses.replace(cfg, p_episode_partial=0.0)
        generate(SynthJob(out, 1, seed=seed, workers=1), cfg, progress=False)
        return os.path.join(out, "episodes", "episode_00000")

    return render


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_joints(robot, n, rng):
    lim = robot.joint_limits
    return torch.tensor(rng.uniform(lim[:, 0], lim[:, 1], size=(n, robot.num_joints)), dtype=torch.float64)
