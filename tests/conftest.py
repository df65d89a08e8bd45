import numpy as np
import pytest
import torch


@pytest.fixture(scope="session")
def panda():
    from ctrnetx.robot import load_robot

    return load_robot("panda")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_joints(robot, n, rng):
    lim = robot.joint_limits
    return torch.tensor(rng.uniform(lim[:, 0], lim[:, 1], size=(n, robot.num_joints)), dtype=torch.float64)
