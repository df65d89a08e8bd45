import pytest
import torch

from ctrnetx.errors import InputError
from ctrnetx.models.backbone import EfficientNetLite0, load_imagenet_weights
from ctrnetx.models.keypoint_net import KeypointNet, KeypointNetConfig
from ctrnetx.models.store import load_model, model_metadata, save_model


def test_imagenet_weights_label_real_photos():
    import cv2
    import skimage.data

    m = EfficientNetLite0()
    load_imagenet_weights(m)
    m.eval()
    expected = {"chelsea": 285, "coffee": 967}  # Egyptian cat, espresso
    for name, cls in expected.items():
        img = cv2.resize(getattr(skimage.data, name)(), (224, 224), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            assert m(x).argmax().item() == cls


def _tiny_cfg():
    return KeypointNetConfig(keypoint_names=["a", "b", "c"], part_names=["base", "end_effector"], input_width=96, input_height=64)


@pytest.mark.parametrize("size", [(64, 96), (72, 100), (128, 160)])
def test_keypoint_net_any_size(size):
    net = KeypointNet(_tiny_cfg(), pretrained=False).eval()
    with torch.no_grad():
        out = net(torch.rand(2, 3, *size))
    h, w = size
    assert out.heatmaps.shape == (2, 3, -(-h // 4), -(-w // 4))
    assert out.mask_logits.shape == (2, 1, -(-h // 4), -(-w // 4))
    assert out.part_logits.shape == (2, 2)


def test_save_load_round_trip(tmp_path):
    net = KeypointNet(_tiny_cfg(), pretrained=False).eval()
    path = str(tmp_path / "m.safetensors")
    save_model(net, path, {"step": 7})
    back = load_model(path)
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(net(x).heatmaps, back(x).heatmaps, atol=1e-6)
    assert back.cfg.keypoint_names == ["a", "b", "c"]
    assert model_metadata(path)["step"] == 7


def test_load_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_model(str(tmp_path / "nope.safetensors"))
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot read model"):
        load_model(str(bad))


def test_init_from_model_copies_heatmaps_by_keypoint_name():
    from ctrnetx.train.keypoints import init_from_model

    source = KeypointNet(_tiny_cfg(), pretrained=False)
    grown_cfg = KeypointNetConfig(keypoint_names=["c", "new", "a"], part_names=["base", "end_effector"], input_width=96, input_height=64)
    grown = KeypointNet(grown_cfg, pretrained=False)
    assert init_from_model(grown, source) == 2
    w_src, w_new = source.heatmap_head.weight, grown.heatmap_head.weight
    assert torch.equal(w_new[0], w_src[2]) and torch.equal(w_new[2], w_src[0])
    assert not torch.equal(w_new[1], w_src[1])
    assert torch.equal(grown.mask_head.weight, source.mask_head.weight)


def test_folded_batchnorm_gives_the_same_outputs_and_follows_weight_changes():
    from ctrnetx.models.inference import fuse_for_inference, inference_model

    torch.manual_seed(0)
    net = KeypointNet(_tiny_cfg(), pretrained=False)
    for m in net.modules():  # non-trivial statistics, so a wrong fold would show
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    net.eval()
    x = torch.rand(2, 3, 70, 98)  # odd sizes: asymmetric "same" padding in the strided convolutions
    fused = fuse_for_inference(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    with torch.no_grad():
        a, b = net(x), fused(x)
    for f in ("heatmaps", "mask_logits", "part_logits"):
        assert torch.allclose(getattr(a, f), getattr(b, f), atol=1e-4, rtol=1e-4)
    first = inference_model(net)
    assert inference_model(net) is first
    with torch.no_grad():
        net.heatmap_head.weight.add_(1.0)
    assert inference_model(net) is not first


def test_detector_geometry_sidecar(tmp_path):
    import json

    from ctrnetx.errors import InputError
    from ctrnetx.models.store import default_model_path, detector_geometry, load_model

    src = default_model_path()
    path = str(tmp_path / "m.safetensors")
    with open(src, "rb") as f, open(path, "wb") as g:
        g.write(f.read())
    assert load_model(path).geometry == {}
    (tmp_path / "m.geometry.json").write_text(json.dumps({"keypoint_shrink": 0.7}))
    assert load_model(path).geometry["keypoint_shrink"] == 0.7
    (tmp_path / "m.geometry.json").write_text(json.dumps({"keypoint_shrink": "big"}))
    with pytest.raises(InputError, match="keypoint_shrink"):
        detector_geometry(path)


def test_averaged_states_weigh_each_model_and_refuse_other_architectures():
    from ctrnetx.models.store import average_states

    a = {"w": torch.zeros(3), "n": torch.tensor(4)}
    b = {"w": torch.full((3,), 8.0), "n": torch.tensor(9)}
    mean = average_states([a, b], [0.25, 0.75])
    assert torch.allclose(mean["w"], torch.full((3,), 6.0)) and mean["w"].dtype == torch.float32
    assert int(mean["n"]) == 4  # integer tensors (BatchNorm counters) come from the first model
    assert torch.allclose(average_states([a, b])["w"], torch.full((3,), 4.0))
    with pytest.raises(InputError, match="different tensors"):
        average_states([a, {"v": torch.zeros(3)}])
    with pytest.raises(InputError, match="sum to 1"):
        average_states([a, b], [0.5, 0.6])
