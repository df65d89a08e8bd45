"""The built-in Panda model: small, loadable, consistent with the robot, documented."""

import os

import torch

from ctrnetx.models.store import default_model_path, load_model, model_metadata


def test_shipped_model_is_small_and_matches_the_robot(panda):
    path = default_model_path("panda")
    assert os.path.getsize(path) <= 25 * 1024 * 1024
    model = load_model()
    kp = panda.keypoint_set(model.cfg.keypoint_set)
    assert model.cfg.keypoint_names == list(kp.names)
    assert model.cfg.part_names == list(panda.part_names)
    with torch.no_grad():
        out = model(torch.rand(1, 3, model.cfg.input_height, model.cfg.input_width))
    assert out.heatmaps.shape[1] == len(kp)
    meta = model_metadata(path)
    assert "step" in meta


def test_model_card_describes_the_shipped_model():
    card = os.path.join(os.path.dirname(default_model_path("panda")), "MODEL_CARD.md")
    text = open(card).read()
    for needed in ("ctrnetx train keypoints", "ctrnetx synth", "median", "PCK"):
        assert needed in text
