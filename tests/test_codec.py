import pytest
import torch

from ctrnetx.codecs.heatmap import HeatmapCodec


@pytest.fixture
def codec():
    return HeatmapCodec(stride=4, sigma_px=8.0)


def _random_uv(n, w, h, margin, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, n, 2, generator=g) * torch.tensor([w - 2 * margin, h - 2 * margin]) + margin


def test_pixel_mapping_round_trip(codec):
    uv = torch.tensor([[[0.0, 0.0], [-0.5, -0.5], [13.25, 7.75]]])
    assert torch.allclose(codec.heatmap_to_image(codec.image_to_heatmap(uv)), uv)
    # cell 0 covers input pixels -0.5..3.5, its centre is pixel 1.5
    assert codec.heatmap_to_image(torch.tensor([0.0])).item() == pytest.approx(1.5)


def test_encode_peak_at_keypoint(codec):
    uv = torch.tensor([[[1.5 + 4 * 10, 1.5 + 4 * 7]]])  # exactly the centre of cell (7, 10)
    hm = codec.encode(uv, torch.ones(1, 1, dtype=torch.bool), (32, 24))
    assert hm.shape == (1, 1, 24, 32)
    assert hm[0, 0, 7, 10].item() == pytest.approx(1.0)
    assert hm.argmax().item() == 7 * 32 + 10
    assert codec.encode(uv, torch.zeros(1, 1, dtype=torch.bool), (32, 24)).abs().max() == 0


def test_dark_is_subpixel_and_argmax_is_not(codec):
    w, h = 320, 240
    uv = _random_uv(200, w, h, margin=24)
    hm = codec.encode(uv, torch.ones(1, 200, dtype=torch.bool), codec.heatmap_size(w, h))
    dark, conf = codec.decode(hm, "dark")
    arg, _ = codec.decode(hm, "argmax")
    err_dark_cells = ((dark - uv).abs() / codec.stride).max().item()
    err_arg_cells = ((arg - uv).abs() / codec.stride).max().item()
    assert err_dark_cells < 0.05
    assert 0.3 < err_arg_cells <= 0.5 + 1e-6  # argmax is off by up to half a cell per axis
    assert conf.min().item() > 0.8


def test_soft_argmax_between(codec):
    """On clean Gaussians soft-argmax is sub-cell (it averages over the peak), clearly better
    than plain argmax, which is off by up to half a cell."""
    uv = _random_uv(50, 320, 240, margin=24, seed=1)
    hm = codec.encode(uv, torch.ones(1, 50, dtype=torch.bool), codec.heatmap_size(320, 240))
    soft, _ = codec.decode(hm, "soft_argmax")
    arg, _ = codec.decode(hm, "argmax")
    err_soft = ((soft - uv).norm(dim=-1) / 4).mean().item()
    err_arg = ((arg - uv).norm(dim=-1) / 4).mean().item()
    assert err_soft < 0.1
    assert err_soft < 0.5 * err_arg


def test_border_keypoints_fall_back_to_argmax(codec):
    uv = torch.tensor([[[1.5, 1.5], [317.5, 237.5]]])  # centres of the corner cells
    hm = codec.encode(uv, torch.ones(1, 2, dtype=torch.bool), codec.heatmap_size(320, 240))
    dark, _ = codec.decode(hm, "dark")
    assert torch.isfinite(dark).all()
    assert ((dark - uv).abs() < 2.0).all()


def test_empty_heatmap_has_low_confidence(codec):
    hm = torch.zeros(2, 3, 60, 80)
    uv, conf = codec.decode(hm, "dark")
    assert torch.isfinite(uv).all() and conf.max().item() == 0.0
    with pytest.raises(ValueError, match="unknown decoder"):
        codec.decode(hm, "bogus")
