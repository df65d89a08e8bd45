"""Keypoint pre-training: an interrupted run resumes to the same weights as an uninterrupted one,
and a run folder refuses other settings (`ctrnetx.train.run_folder`)."""

import json

import pytest
import torch
from safetensors.torch import load_file

from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.errors import InputError
from ctrnetx.train.keypoints import TrainKeypointsConfig, train_keypoints
from ctrnetx.train.run_folder import RunFolder


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("frames") / "full")
    generate(SynthJob(out, 24, seed=5, workers=1), config_from_options("full", 96, 64, 5), progress=False)
    return out


def _cfg(data, out, steps):
    return TrainKeypointsConfig(
        data=[data], out=str(out), input_width=96, input_height=64, batch_size=4, steps=steps, val_frames=4,
        val_every=100, checkpoint_every=1, pretrained=False, loader_workers=0, warmup_steps=2,
    )


def test_resumed_training_matches_an_uninterrupted_run(frames, tmp_path):
    torch.manual_seed(0)
    train_keypoints(_cfg(frames, tmp_path / "straight", 4), progress=False)
    torch.manual_seed(0)
    train_keypoints(_cfg(frames, tmp_path / "resumed", 2), progress=False)
    torch.manual_seed(123)  # a resumed process starts with another RNG state: the checkpoint's must win
    train_keypoints(_cfg(frames, tmp_path / "resumed", 4), progress=False)  # more steps: allowed
    a = load_file(str(tmp_path / "straight" / "model.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    with pytest.raises(InputError, match="other settings"):
        train_keypoints(TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "resumed", 4).__dict__, "lr": 1e-4}), progress=False)


def test_a_frozen_backbone_keeps_its_weights_and_statistics_while_the_heads_learn(frames, tmp_path):
    from ctrnetx.models.store import load_model

    first = _cfg(frames, tmp_path / "first", 2)
    train_keypoints(first, progress=False)
    start = tmp_path / "first" / "model.safetensors"
    frozen = TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "frozen", 3).__dict__, "init": str(start), "freeze_backbone": True})
    train_keypoints(frozen, progress=False)
    a, b = load_file(str(start)), load_file(str(tmp_path / "frozen" / "model.safetensors"))
    backbone = [k for k in a if k.startswith("backbone.")]
    assert any(k.endswith("running_mean") for k in backbone)  # BatchNorm statistics are among them
    for k in backbone:
        assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("heatmap_head."))
    assert load_model(str(tmp_path / "frozen" / "model.safetensors")).cfg.keypoint_names == load_model(str(start)).cfg.keypoint_names
    with pytest.raises(InputError, match="--freeze-backbone"):
        train_keypoints(TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "random", 2).__dict__, "freeze_backbone": True}), progress=False)


def test_run_folder_keeps_the_rng_state_and_checks_settings(tmp_path):
    run = RunFolder(str(tmp_path / "run"))
    run.claim({"a": 1, "steps": 10, "sizes": (3, 4)}, may_change=("steps",))
    run.claim({"a": 1, "steps": 20, "sizes": (3, 4)}, may_change=("steps",))  # tuples read back as lists: still the same
    with open(run.config_path) as f:
        assert json.load(f)["steps"] == 20
    with pytest.raises(InputError, match=r"other settings \(a\)"):
        run.claim({"a": 2, "steps": 20, "sizes": (3, 4)}, may_change=("steps",))
    # a field added after the run was made: its default is what the older run did, another value is not
    run.claim({"a": 1, "steps": 20, "sizes": (3, 4), "new": 0.0}, may_change=("steps",), defaults={"new": 0.0, "a": 5})
    with open(run.config_path) as f:
        assert json.load(f)["new"] == 0.0
    other = RunFolder(str(tmp_path / "older"))
    other.claim({"a": 1})
    with pytest.raises(InputError, match=r"other settings \(new\)"):
        other.claim({"a": 1, "new": 1.0}, defaults={"new": 0.0})
    with pytest.raises(InputError, match="other settings"):
        other.claim({"a": 1, "new": 0.0})  # without defaults a missing field is a change
    torch.manual_seed(7)
    run.save({"step": 3})
    expected = torch.rand(3)
    torch.manual_seed(99)
    assert run.load()["step"] == 3
    assert torch.equal(torch.rand(3), expected)


def test_the_weight_average_follows_the_weights_by_its_decay():
    from ctrnetx.train.keypoints import WeightAverage

    net = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    with torch.no_grad():
        net[0].weight.fill_(1.0)
    average = WeightAverage(net, 0.9)
    with torch.no_grad():
        net[0].weight.fill_(3.0)
    net.train()
    net(torch.randn(5, 3))  # moves BatchNorm's statistics and its batch count
    for _ in range(4):
        average.update(net)
    expected = 3.0 + (1.0 - 3.0) * 0.9**4  # the start's share shrinks by the decay per step
    assert torch.allclose(average.model[0].weight, torch.full((2, 3), expected))
    assert torch.allclose(average.model[1].running_mean, net[1].running_mean * (1 - 0.9**4))
    assert int(average.model[1].num_batches_tracked) == int(net[1].num_batches_tracked) == 1
    assert not any(p.requires_grad for p in average.model.parameters())
    assert net[0].weight.requires_grad and net[0].weight.detach()[0, 0].item() == 3.0  # the trained network is untouched


def test_a_run_with_a_weight_average_resumes_it_and_validates_both(frames, tmp_path):
    def cfg(out, steps):
        return TrainKeypointsConfig(**{**_cfg(frames, out, steps).__dict__, "ema_decay": 0.5, "val_every": 2})

    torch.manual_seed(0)
    train_keypoints(cfg(tmp_path / "straight", 4), progress=False)
    torch.manual_seed(0)
    train_keypoints(cfg(tmp_path / "resumed", 2), progress=False)
    train_keypoints(cfg(tmp_path / "resumed", 4), progress=False)
    a = load_file(str(tmp_path / "straight" / "ema.safetensors"))
    b = load_file(str(tmp_path / "resumed" / "ema.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    trained = load_file(str(tmp_path / "straight" / "model.safetensors"))
    assert any(not torch.equal(a[k], trained[k]) for k in a if k.startswith("heatmap_head."))
    with open(tmp_path / "straight" / "metrics.jsonl") as f:
        records = [json.loads(line) for line in f]
    assert [r["step"] for r in records] == [2, 4]
    assert all("median_px" in r["val_ema"]["dark"] for r in records)
    from safetensors import safe_open

    with safe_open(str(tmp_path / "straight" / "best.safetensors"), "pt") as f:
        assert json.loads(f.metadata()["weights"]) in ("trained", "ema")
    with pytest.raises(InputError, match="--ema-decay"):
        train_keypoints(TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "bad", 2).__dict__, "ema_decay": 1.5}), progress=False)


def test_the_heatmap_width_is_stored_in_the_model_and_checked(frames, tmp_path):
    from ctrnetx.models.store import load_model

    narrow = TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "narrow", 2).__dict__, "sigma_px": 3.0})
    train_keypoints(narrow, progress=False)
    model = load_model(str(tmp_path / "narrow" / "model.safetensors"))
    assert model.cfg.sigma_px == 3.0  # decoding reads the width the heatmaps were trained with
    with pytest.raises(InputError, match="--sigma-px"):
        train_keypoints(TrainKeypointsConfig(**{**_cfg(frames, tmp_path / "flat", 2).__dict__, "sigma_px": 0.0}), progress=False)
