"""Gaussian keypoint heatmaps: encoding and decoding (argmax, soft-argmax, DARK).

Pixel mapping (the one place it is defined): heatmap cell (row i, column j) has its centre at
image pixel `u = (j + 0.5) * stride - 0.5`, `v = (i + 0.5) * stride - 0.5`, with image pixel
centres at integer coordinates. Encode and decode use the same `HeatmapCodec`, so they agree.

Heatmaps are `(B, K, h, w)`; keypoints `(B, K, 2)` as (u, v) in input-image pixels; confidences
`(B, K)` are the heatmap peak values (the encoded peak is 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

DECODERS = ("argmax", "soft_argmax", "dark")


@dataclass(frozen=True)
class HeatmapCodec:
    """`stride`: input pixels per heatmap cell; `sigma_px`: Gaussian sigma in input pixels."""

    stride: int = 4
    sigma_px: float = 4.0

    @property
    def sigma_cells(self) -> float:
        return self.sigma_px / self.stride

    def image_to_heatmap(self, uv: torch.Tensor) -> torch.Tensor:
        return (uv + 0.5) / self.stride - 0.5

    def heatmap_to_image(self, xy: torch.Tensor) -> torch.Tensor:
        return (xy + 0.5) * self.stride - 0.5

    def heatmap_size(self, width: int, height: int) -> tuple[int, int]:
        """(w, h) of the heatmap for an input of `width` x `height` (network output size)."""
        return math.ceil(width / self.stride), math.ceil(height / self.stride)

    # ------------------------------------------------------------------ encode
    def encode(self, uv: torch.Tensor, valid: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """Gaussian heatmaps `(B, K, h, w)` with peak 1 at each valid keypoint, zeros elsewhere.

        uv: `(B, K, 2)` input pixels; valid: `(B, K)` bool; size: heatmap (w, h).
        """
        w, h = size
        xy = self.image_to_heatmap(uv.to(torch.float32))
        xs = torch.arange(w, dtype=torch.float32, device=uv.device)
        ys = torch.arange(h, dtype=torch.float32, device=uv.device)
        s2 = 2 * self.sigma_cells**2
        gx = torch.exp(-((xs[None, None, :] - xy[..., 0:1]) ** 2) / s2)  # (B, K, w)
        gy = torch.exp(-((ys[None, None, :] - xy[..., 1:2]) ** 2) / s2)  # (B, K, h)
        hm = gy.unsqueeze(-1) * gx.unsqueeze(-2)
        return hm * valid[..., None, None].to(hm.dtype)

    # ------------------------------------------------------------------ decode
    def decode(self, heatmaps: torch.Tensor, method: str = "dark") -> tuple[torch.Tensor, torch.Tensor]:
        """Keypoints `(B, K, 2)` (input pixels) and confidences `(B, K)` from heatmaps `(B, K, h, w)`."""
        hm = heatmaps.detach().float()
        if method == "argmax":
            xy, conf = argmax_decode(hm)
        elif method == "soft_argmax":
            xy, conf = soft_argmax_decode(hm)
        elif method == "dark":
            xy, conf = dark_decode(hm, self.sigma_cells)
        else:
            raise ValueError(f"unknown decoder '{method}': use one of {', '.join(DECODERS)}")
        return self.heatmap_to_image(xy), conf

    def decode_differentiable(self, heatmaps: torch.Tensor, radius: int = 2, beta: float = 10.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Like `decode(..., "dark")` in value, with gradients from a soft-argmax in a
        `(2 radius + 1)^2` window around each maximum (for self-training). Input pixels `(B, K, 2)`
        and the peak values `(B, K)` (differentiable)."""
        dark_xy, _ = dark_decode(heatmaps.detach().float(), self.sigma_cells)
        local = local_soft_argmax(heatmaps, radius, beta)
        xy = dark_xy + (local - local.detach())
        conf = heatmaps.flatten(2).max(-1).values
        return self.heatmap_to_image(xy), conf


def argmax_decode(hm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer cell of the maximum, `(B, K, 2)` in heatmap cells, and the peak value."""
    B, K, h, w = hm.shape
    conf, idx = hm.reshape(B, K, -1).max(-1)
    return torch.stack([(idx % w).float(), (idx // w).float()], -1), conf


def soft_argmax_decode(hm: torch.Tensor, beta: float = 25.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Expectation of the cell coordinates under `softmax(beta * hm)` (as in CtRNet)."""
    B, K, h, w = hm.shape
    p = torch.softmax(beta * hm.reshape(B, K, -1), -1).reshape(B, K, h, w)
    xs = torch.arange(w, dtype=hm.dtype, device=hm.device)
    ys = torch.arange(h, dtype=hm.dtype, device=hm.device)
    x = (p.sum(-2) * xs).sum(-1)
    y = (p.sum(-1) * ys).sum(-1)
    return torch.stack([x, y], -1), hm.reshape(B, K, -1).max(-1).values


def local_soft_argmax(hm: torch.Tensor, radius: int = 2, beta: float = 10.0) -> torch.Tensor:
    """Expectation of the cell coordinates `(B, K, 2)` under `softmax(beta * hm)` restricted to a
    window around the argmax (differentiable w.r.t. `hm`; the window itself is not)."""
    B, K, h, w = hm.shape
    xy, _ = argmax_decode(hm.detach())
    offs = torch.arange(-radius, radius + 1, device=hm.device)
    xs = (xy[..., 0].long()[..., None] + offs).clamp(0, w - 1)  # (B, K, S)
    ys = (xy[..., 1].long()[..., None] + offs).clamp(0, h - 1)
    flat = hm.reshape(B, K, h * w)
    idx = (ys[..., :, None] * w + xs[..., None, :]).reshape(B, K, -1)  # (B, K, S*S)
    p = torch.softmax(beta * flat.gather(-1, idx), -1)
    gx = xs[..., None, :].expand(B, K, len(offs), len(offs)).reshape(B, K, -1).to(hm.dtype)
    gy = ys[..., :, None].expand(B, K, len(offs), len(offs)).reshape(B, K, -1).to(hm.dtype)
    return torch.stack([(p * gx).sum(-1), (p * gy).sum(-1)], -1)


def gaussian_blur(hm: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of `(B, K, h, w)` maps, keeping each map's maximum (DARK step 1)."""
    radius = max(1, int(math.ceil(3 * sigma)))
    x = torch.arange(-radius, radius + 1, dtype=hm.dtype, device=hm.device)
    k = torch.exp(-(x**2) / (2 * sigma**2))
    k = k / k.sum()
    B, K, h, w = hm.shape
    flat = hm.reshape(B * K, 1, h, w)
    out = F.conv2d(F.pad(flat, (radius, radius, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
    out = F.conv2d(F.pad(out, (0, 0, radius, radius), mode="replicate"), k.view(1, 1, -1, 1))
    out = out.reshape(B, K, h, w)
    peak_in = hm.reshape(B, K, -1).amax(-1)[..., None, None]
    peak_out = out.reshape(B, K, -1).amax(-1)[..., None, None].clamp_min(1e-12)
    return out * peak_in / peak_out


def dark_decode(hm: torch.Tensor, sigma_cells: float, blur: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """DARK (Zhang et al. 2020): Taylor expansion of the log-heatmap at the maximum.

    Optional Gaussian modulation, then `log`, then one Newton step `x* = m - H^{-1} g` using central
    differences (gradient `g`, Hessian `H`). Border maxima and non-invertible Hessians keep the
    argmax. Returns cells `(B, K, 2)` and the raw peak value as confidence.
    """
    B, K, h, w = hm.shape
    xy, conf = argmax_decode(hm)
    if h < 3 or w < 3:
        return xy, conf
    m = gaussian_blur(hm, sigma_cells) if blur else hm
    logm = torch.log(m.clamp_min(1e-10))
    padded = F.pad(logm, (2, 2, 2, 2), mode="replicate")
    x = xy[..., 0].long() + 2
    y = xy[..., 1].long() + 2
    bi = torch.arange(B, device=hm.device)[:, None].expand(B, K)
    ki = torch.arange(K, device=hm.device)[None, :].expand(B, K)

    def at(dy: int, dx: int) -> torch.Tensor:
        return padded[bi, ki, y + dy, x + dx]

    c = at(0, 0)
    dx = 0.5 * (at(0, 1) - at(0, -1))
    dy = 0.5 * (at(1, 0) - at(-1, 0))
    dxx = 0.25 * (at(0, 2) - 2 * c + at(0, -2))
    dyy = 0.25 * (at(2, 0) - 2 * c + at(-2, 0))
    dxy = 0.25 * (at(1, 1) - at(1, -1) - at(-1, 1) + at(-1, -1))
    det = dxx * dyy - dxy**2
    ok = (det.abs() > 1e-12) & (dxx < 0) & (dyy < 0)
    safe = torch.where(ok, det, torch.ones_like(det))
    ox = -(dyy * dx - dxy * dy) / safe
    oy = -(dxx * dy - dxy * dx) / safe
    interior = (xy[..., 0] >= 1) & (xy[..., 0] <= w - 2) & (xy[..., 1] >= 1) & (xy[..., 1] <= h - 2)
    ok = ok & interior & (ox.abs() < 1.0) & (oy.abs() < 1.0)
    off = torch.stack([torch.where(ok, ox, torch.zeros_like(ox)), torch.where(ok, oy, torch.zeros_like(oy))], -1)
    return xy + off, conf
