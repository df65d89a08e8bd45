"""CLIP + LoRA part classifier on a tiny randomly initialised CLIP saved to a temporary folder."""

import numpy as np
import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

from ctrnetx.errors import InputError  # noqa: E402
from ctrnetx.models.clip_visibility import choose_thresholds, load_classifier, load_clip  # noqa: E402


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    from transformers import CLIPConfig, CLIPModel, CLIPTokenizer

    folder = str(tmp_path_factory.mktemp("clip"))
    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in letters:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    tok = CLIPTokenizer(vocab=vocab, merges=[])
    cfg = CLIPConfig(
        text_config={"vocab_size": len(vocab), "hidden_size": 32, "intermediate_size": 37, "num_hidden_layers": 2, "num_attention_heads": 4, "max_position_embeddings": 40, "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1},
        vision_config={"image_size": 32, "patch_size": 8, "hidden_size": 32, "intermediate_size": 37, "num_hidden_layers": 2, "num_attention_heads": 4},
        projection_dim=16,
    )
    torch.manual_seed(0)
    CLIPModel(cfg).save_pretrained(folder)
    tok.save_pretrained(folder)
    return folder


def test_lora_adds_only_adapter_parameters(tiny_clip):
    clf = load_classifier(tiny_clip, part_names=["base", "end_effector"])
    trainable = [n for n, p in clf.clip.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    # rank 2 on q, k, v of 2 text + 2 vision layers: 3 * 4 * (2 * (32 * 2)) parameters
    assert sum(p.numel() for p in clf.trainable_parameters()) == 3 * 4 * 2 * 32 * 2
    assert any("vision_model" in n for n in trainable) and any("text_model" in n for n in trainable)


def test_prompt_pairs_per_part(tiny_clip):
    clf = load_classifier(tiny_clip, part_names=["base", "end_effector"])
    assert clf.cfg.prompts() == ["a photo of robot base", "a photo without robot base", "a photo of robot end effector", "a photo without robot end effector"]
    probs = clf.predict([np.zeros((48, 96, 3), np.uint8), np.full((30, 20, 3), 200, np.uint8)])
    assert probs.shape == (2, 2) and ((probs > 0) & (probs < 1)).all()


def test_adapters_save_and_load(tiny_clip, tmp_path):
    clf = load_classifier(tiny_clip, part_names=["base"])
    with torch.no_grad():
        for p in clf.trainable_parameters():
            p.add_(torch.randn_like(p) * 0.5)
    img = [np.random.default_rng(0).integers(0, 255, (40, 60, 3), dtype=np.uint8)]
    before = clf.predict(img)
    clf.cfg.thresholds = [0.4]
    clf.save_adapters(str(tmp_path / "ad"))
    files = {p.name for p in (tmp_path / "ad").iterdir()}
    assert "adapter_model.safetensors" in files and "ctrnetx_visibility.json" in files
    again = load_classifier(tiny_clip, str(tmp_path / "ad"))
    assert again.cfg.thresholds == [0.4]
    assert np.allclose(again.predict(img), before, atol=1e-5)


def test_threshold_selection():
    prob = np.array([[0.1], [0.3], [0.6], [0.8]])
    labels = np.array([[0], [0], [1], [1]])
    t = choose_thresholds(prob, labels)[0]
    assert 0.3 < t <= 0.6


def test_missing_or_incomplete_checkpoint(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_clip(str(tmp_path / "none"))
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(InputError, match="not a complete CLIP checkpoint"):
        load_clip(str(tmp_path / "half"))


def test_few_shot_training_and_calibrate_integration(tiny_clip, tmp_path, panda):
    import json
    import os

    from ctrnetx.data.episode import load_episode
    from ctrnetx.data.io import read_image
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.models.keypoint_net import KeypointNet, KeypointNetConfig
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate
    from ctrnetx.train.visibility import frames_from_datasets, train_clip_visibility

    data = str(tmp_path / "frames")
    generate(SynthJob(data, 8, seed=4, workers=1), config_from_options("partial", 96, 64, 3), progress=False)
    parts = list(panda.part_names)
    frames = frames_from_datasets([data], parts)
    info = train_clip_visibility(tiny_clip, frames, parts, str(tmp_path / "ad"), shots=2, epochs=2, progress=False)
    assert info["train_frames"] > 0 and len(info["thresholds"]) == len(parts)
    with open(tmp_path / "ad" / "ctrnetx_visibility.json") as f:
        assert json.load(f)["clip_path"] == os.path.abspath(tiny_clip)

    generate(SynthJob(str(tmp_path / "ep"), 1, seed=4, workers=1), config_from_options("episode", 96, 64, 2), progress=False)
    ep = load_episode(str(tmp_path / "ep" / "episodes" / "episode_00000"), panda.joint_names)
    kp = panda.keypoint_set("ctrnetx")
    net = KeypointNet(KeypointNetConfig(keypoint_names=list(kp.names), part_names=parts, input_width=96, input_height=64), pretrained=False).eval()
    cal = calibrate(ep, panda, net, CalibrationConfig(visibility=f"clip:{tmp_path / 'ad'}"), progress=False)
    clf = load_classifier(None, str(tmp_path / "ad"))
    expect = clf.predict([read_image(ep.image_path(i)) for i in range(len(ep))])
    got = np.array([[f["visibility"][p]["probability"] for p in parts] for f in cal.frame_records()])  # as written to JSON
    assert np.allclose(got, expect, atol=1e-3)


def test_coop_learns_only_the_context_and_starts_as_the_prompts(tiny_clip, tmp_path):
    lora = load_classifier(tiny_clip, part_names=["base"])
    coop = load_classifier(tiny_clip, part_names=["base"], method="coop")
    (ctx,) = coop.trainable_parameters()
    assert ctx.requires_grad and ctx.shape[1] == 32
    assert not any(p.requires_grad for p in coop.clip.parameters())
    img = [np.random.default_rng(1).integers(0, 255, (40, 60, 3), dtype=np.uint8)]
    before = coop.predict(img)
    # initialised from the words it replaces: zero-shot output equals plain CLIP (LoRA starts at zero)
    assert np.allclose(before, lora.predict(img), atol=1e-5)
    with torch.no_grad():
        ctx.add_(torch.randn_like(ctx))
    changed = coop.predict(img)
    assert not np.allclose(changed, before, atol=1e-4)
    coop.save_adapters(str(tmp_path / "coop"))
    again = load_classifier(tiny_clip, str(tmp_path / "coop"))
    assert again.cfg.method == "coop" and np.allclose(again.predict(img), changed, atol=1e-5)


def test_full_fine_tuning_trains_everything_and_saves_the_model(tiny_clip, tmp_path):
    full = load_classifier(tiny_clip, part_names=["base"], method="full")
    n_all = sum(p.numel() for p in full.clip.parameters())
    assert sum(p.numel() for p in full.trainable_parameters()) == n_all
    with torch.no_grad():
        full.clip.visual_projection.weight.add_(0.3)
    img = [np.full((30, 40, 3), 90, np.uint8)]
    want = full.predict(img)
    full.save_adapters(str(tmp_path / "full"))
    again = load_classifier(None, str(tmp_path / "full"))  # needs no base checkpoint
    assert again.cfg.method == "full" and np.allclose(again.predict(img), want, atol=1e-5)
    with pytest.raises(InputError, match="unknown CLIP adaptation method"):
        load_classifier(tiny_clip, part_names=["base"], method="prefix")


def test_harness_has_a_row_per_clip_method(tiny_clip, tmp_path, panda):
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.train.visibility import frames_from_datasets
    from ctrnetx.train.visibility_bench import run_harness, summarize

    data = str(tmp_path / "frames")
    generate(SynthJob(data, 10, seed=5, workers=1), config_from_options("partial", 96, 64, 3), progress=False)
    parts = list(panda.part_names)
    frames = frames_from_datasets([data], parts)
    from ctrnetx.data.io import read_image
    from ctrnetx.models.store import load_model
    from ctrnetx.pipeline.detect import detect
    from ctrnetx.train.visibility import LabelledFrames

    def subset(idx):
        return LabelledFrames([frames.paths[i] for i in idx], frames.labels[idx], frames.known[idx])

    train, test = subset(np.arange(0, 6)), subset(np.arange(6, 10))  # disjoint: scored on frames no method saw
    rows = run_harness(train, test, parts, [2], 1, clip_path=tiny_clip, work_dir=str(tmp_path / "work"))
    methods = [r["method"] for r in rows]
    assert methods == ["builtin", "cnn", "clip_coop", "clip_full", "clip_lora"]
    for r in rows:
        assert set(r["accuracy"]) == set(parts)
        for j, p in enumerate(parts):  # a share of the known test labels, nothing else
            n = int(test.known[:, j].sum())
            assert abs(r["accuracy"][p] * n - round(r["accuracy"][p] * n)) < 1e-9
    # the built-in row, recomputed here from the network's part head on the test frames
    net = load_model(None)
    prob = detect(net, [read_image(x) for x in test.paths]).part_prob
    for j, p in enumerate(parts):
        pred = prob[:, list(net.cfg.part_names).index(p)] >= 0.5
        known = test.known[:, j]
        assert rows[0]["accuracy"][p] == pytest.approx(float((pred == test.labels[:, j].astype(bool))[known].mean()))
    table = summarize(rows, parts)
    assert "clip_coop" in table and "clip_full" in table


def test_thresholds_come_from_the_shots_only(tiny_clip, tmp_path, panda, monkeypatch):
    """'N shots' means N labelled frames: how many other frames are held out for reporting must
    not change the thresholds."""
    import ctrnetx.train.visibility as tv
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate

    data = str(tmp_path / "frames")
    generate(SynthJob(data, 10, seed=5, workers=1), config_from_options("partial", 96, 64, 3), progress=False)
    parts = list(panda.part_names)
    frames = tv.frames_from_datasets([data], parts)
    split = tv.few_shot_split
    got = []
    for val in (1, 6):
        monkeypatch.setattr(tv, "few_shot_split", lambda f, s, seed, _v=val: split(f, s, seed, val_frames=_v))
        info = tv.train_clip_visibility(tiny_clip, frames, parts, str(tmp_path / f"ad{val}"), shots=1, epochs=1, progress=False)
        assert info["val_frames"] == min(val, len(frames.paths) - info["train_frames"])
        got.append(info["thresholds"])
    assert got[0] == got[1]
