"""Learned multi-view texture SR: single-image prior (SIP-S) + unrolled multi-view aggregation.

Spec §4 (Richard et al. 3DV 2019, design filled in by us): the SIP branch super-resolves the LR
blend (bicubic + a learned residual); the MVA block then runs K preconditioned gradient steps on
the multi-view data term through the *given* image-formation operator plus a small learned
correction; an optional HR prior (``Refiner``) then restores what the views leave undetermined,
followed by one more data-consistency solve. Every view enters only through sums
(``Aᵀ C (A t − y)`` and ``Aᵀ c``), so the network accepts any number of views in any order; with
ω = 0 a texel keeps the prior's value.
"""
from __future__ import annotations

import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..colour import decode_curve, encode_curve


def srgb_encode(x: torch.Tensor) -> torch.Tensor:
    """Linear to sRGB (the network sees and is judged on display values), clamped to [0, 1] first."""
    return encode_curve(x.clamp(0.0, 1.0), torch.where)


def srgb_decode(x: torch.Tensor) -> torch.Tensor:
    return decode_curve(x, torch.where)


class ResBlock(nn.Module):
    def __init__(self, ch: int, scale: float = 0.1):
        super().__init__()
        self.c1 = nn.Conv2d(ch, ch, 3, padding=1)
        self.c2 = nn.Conv2d(ch, ch, 3, padding=1)
        self.scale = scale

    def forward(self, x):
        return x + self.scale * self.c2(F.relu(self.c1(x)))


class SIP(nn.Module):
    """SIP-S: 3-level encoder-decoder on the LR texture (sRGB domain), pixel-shuffle head.

    Input (B, 4, h, w): LR colour + chart mask, h and w multiples of 4. Output (B, 3, s·h, s·w)
    in linear colour: bicubic upsampling plus a learned residual.
    """

    def __init__(self, scale: int, widths=(32, 48, 64)):
        super().__init__()
        w0, w1, w2 = widths
        self.scale = scale
        self.head = nn.Conv2d(4, w0, 3, padding=1)
        self.enc0 = nn.Sequential(ResBlock(w0), ResBlock(w0))
        self.down1 = nn.Conv2d(w0, w1, 3, stride=2, padding=1)
        self.enc1 = nn.Sequential(ResBlock(w1), ResBlock(w1))
        self.down2 = nn.Conv2d(w1, w2, 3, stride=2, padding=1)
        self.enc2 = nn.Sequential(ResBlock(w2), ResBlock(w2))
        self.up2 = nn.Conv2d(w2, w1, 3, padding=1)
        self.up1 = nn.Conv2d(w1, w0, 3, padding=1)
        self.tail = nn.Conv2d(w0, 3 * scale * scale, 3, padding=1)

    def forward(self, t_lr: torch.Tensor, mask_lr: torch.Tensor) -> torch.Tensor:
        x = srgb_encode(t_lr)
        f0 = self.enc0(self.head(torch.cat([x, mask_lr], 1)))
        f1 = self.enc1(self.down1(f0))
        f2 = self.enc2(self.down2(f1))
        u1 = f1 + self.up2(F.interpolate(f2, size=f1.shape[-2:], mode="bilinear", align_corners=False))
        u0 = f0 + self.up1(F.interpolate(F.relu(u1), size=f0.shape[-2:], mode="bilinear", align_corners=False))
        residual = F.pixel_shuffle(self.tail(F.relu(u0)), self.scale)
        base = F.interpolate(x, scale_factor=self.scale, mode="bicubic", align_corners=False)
        return srgb_decode((base + residual).clamp(0.0, 1.0))


class Correction(nn.Module):
    """h_φ: a learned proximal step from [sRGB t_k, ĝ_k, mask, log coverage]; last layer zero-init."""

    def __init__(self, ch: int = 16):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(8, ch, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(ch, 3, 3, padding=1))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, x):
        return self.net(x)


class Refiner(nn.Module):
    """HR prior on the data-consistent MVA estimate: a residual U-Net at 1/2 and 1/4 resolution.

    PROPOSAL, added to the spec's design: at x4 a texel is seen by well under one photo pixel, so
    the data term leaves most of the texture's detail undetermined; the 7x7 correction of the MVA
    steps is too small a prior for that (learned stayed 0.2 dB below TV). The input is folded 2x2
    into channels (pixel unshuffle) and the output unfolded, so no convolution runs at full
    resolution: ~16 k multiply-adds per texel, a few seconds for a 2048² texture on a CPU.
    Input: sRGB estimate, chart mask, log coverage; last layer zero-init (starts as the identity).
    """

    def __init__(self, widths=(24, 48)):
        super().__init__()
        w1, w2 = widths
        self.head = nn.Conv2d(5 * 4, w1, 3, padding=1)
        self.enc1 = nn.Sequential(ResBlock(w1), ResBlock(w1))
        self.down = nn.Conv2d(w1, w2, 3, stride=2, padding=1)
        self.enc2 = nn.Sequential(ResBlock(w2), ResBlock(w2))
        self.up = nn.Conv2d(w2, w1, 3, padding=1)
        self.dec1 = ResBlock(w1)
        self.tail = nn.Conv2d(w1, 3 * 4, 3, padding=1)
        nn.init.zeros_(self.tail.weight)
        nn.init.zeros_(self.tail.bias)

    def forward(self, x):
        """``x`` (B, 5, H, W): sRGB estimate, mask, log coverage; returns the refined sRGB estimate."""
        H, W = x.shape[-2:]
        f1 = self.enc1(self.head(F.pixel_unshuffle(F.pad(x, (0, W % 2, 0, H % 2), mode="replicate"), 2)))
        f2 = self.enc2(self.down(f1))
        u1 = self.dec1(f1 + self.up(F.interpolate(f2, size=f1.shape[-2:], mode="bilinear", align_corners=False)))
        residual = F.pixel_shuffle(self.tail(F.relu(u1)), 2)[..., :H, :W]
        return (x[:, :3] + residual).clamp(0.0, 1.0)


class SparseViews:
    """The stacked operator of a set of views as torch CSR tensors (each factor and its transpose),
    weights c, data y. ``A`` is a CSR matrix or a product of them (a blurred camera's ``K_y K_x S``).

    ``t`` is a texture batch (B, 3, R, R); the operator acts on its row-major texel vector
    (B·R·R, 3), so a batch of scenes is a block-diagonal operator.
    """

    def __init__(self, A, weight, y, shape, device="cpu"):
        self.shape = shape  # (B, R, R)
        factors = getattr(A, "factors", [A])
        self.A = [_to_torch_csr(f, device) for f in factors]
        self.At = [_to_torch_csr(f.T.tocsr(), device) for f in factors]
        self.c = torch.as_tensor(weight, device=device).unsqueeze(1)
        self.y = torch.as_tensor(y, device=device)
        self.omega = self._image(self._adjoint(self.c))  # (B, 1, R, R)

    def _image(self, v):
        B, R, _ = self.shape
        return v.reshape(B, R, R, -1).permute(0, 3, 1, 2)

    def _forward(self, x):
        for M, Mt in zip(reversed(self.A), reversed(self.At)):
            x = _SparseMatmul.apply(x, M, Mt)
        return x

    def _adjoint(self, r):
        for M, Mt in zip(self.A, self.At):
            r = _SparseMatmul.apply(r, Mt, M)
        return r

    def back_projection(self) -> torch.Tensor:
        """Σ_i A_iᵀ C_i y_i, same layout as a texture: the data gradient at t = 0, without the forward product."""
        return self._image(self._adjoint(self.c * self.y))

    def data_grad(self, t: torch.Tensor) -> torch.Tensor:
        """g = Σ_i A_iᵀ C_i (A_i t − y_i), same layout as ``t``."""
        flat = t.permute(0, 2, 3, 1).reshape(-1, 3)
        residual = self.c * (self._forward(flat) - self.y)
        return self._image(self._adjoint(residual))

    def normal(self, t: torch.Tensor) -> torch.Tensor:
        """Σ_i A_iᵀ C_i A_i t: the data term's Hessian applied to ``t`` (a CG step's product)."""
        flat = t.permute(0, 2, 3, 1).reshape(-1, 3)
        return self._image(self._adjoint(self.c * self._forward(flat)))


class _SparseMatmul(torch.autograd.Function):
    """``M @ x`` whose backward uses the precomputed transpose (torch would transpose per call)."""

    @staticmethod
    def forward(ctx, x, M, Mt):
        ctx.Mt = Mt
        return M @ x

    @staticmethod
    def backward(ctx, grad):
        return ctx.Mt @ grad, None, None


def _to_torch_csr(M, device):
    """CSR with int32 indices when they fit: about 25 % faster products than int64 on a CPU."""
    index = torch.int32 if max(M.nnz, M.shape[1]) < 2 ** 31 - 1 else torch.int64
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(torch.as_tensor(M.indptr, dtype=index), torch.as_tensor(M.indices, dtype=index),
                                       torch.as_tensor(M.data, dtype=torch.float32), size=M.shape,
                                       check_invariants=False).to(device)


class MVSR(nn.Module):
    """SIP + K unrolled steps: a learned correction ``z = t + h_φ([t, ĝ, aux])`` followed by a
    data-consistency step ``t = argmin ½‖C^½(A t − y)‖² + ½ μ_k ‖t − z‖²`` (a few warm-started
    Jacobi-preconditioned CG iterations, parameter-free physics); with ``prior``, the Refiner's
    output ``z`` gets one more such step (its own μ).

    PROPOSAL, changed from the spec's single gradient step per stage: one preconditioned
    Landweber step per stage reached only ~40 % of the multi-view gain of 200 steps on our
    validation patches, a CG solve per stage reaches it with K = 4 (MoDL-style unrolling).
    """

    def __init__(self, scale: int, steps: int = 4, cg_iterations: int = 6, prior: bool = False):
        super().__init__()
        self.scale = scale
        self.steps = steps
        self.cg_iterations = cg_iterations
        self.sip = SIP(scale)
        self.correction = Correction()
        # μ_k in units of one frontal view's coverage (ω ≈ N / s² per texel).
        self.mu = nn.Parameter(torch.full((steps,), float(np.log(np.expm1(0.1)))))
        self.prior = Refiner() if prior else None
        if prior:
            self.mu_prior = nn.Parameter(torch.tensor(float(np.log(np.expm1(1.0)))))

    def _consistent(self, views, z, mu, omega, rhs_data, mask):
        """argmin_t ½‖C^½(A t − y)‖² + ½ μ ‖t − z‖², warm-started at z."""
        def H(v):
            return views.normal(v) + mu * v if torch.is_grad_enabled() else views.normal(v).addcmul_(v, mu)

        return conjugate_gradient(H, rhs_data + mu * z, z, 1.0 / (omega + mu), self.cg_iterations) * mask

    def aggregate(self, t_sip: torch.Tensor, views: SparseViews, mask: torch.Tensor, tile=None):
        """The MVA steps from the SIP estimate; ``tile`` (texels) runs the convolutions tile by tile.
        Textures are kept channels-last, the layout the operator's products return."""
        unit = 1.0 / self.scale ** 2
        omega = views.omega
        aux = channels_last(torch.cat([mask, torch.log1p(omega / unit)], 1))
        rhs_data = views.back_projection()
        t = channels_last(t_sip)
        for k in range(self.steps):
            g = (views.data_grad(t)) / (omega + 0.1 * unit)
            x = torch.cat([srgb_encode(t), g, aux], 1)
            z = t + (self.correction(x) if tile is None else tiled(self.correction, x, tile, 8))
            t = self._consistent(views, z, F.softplus(self.mu[k]) * unit, omega, rhs_data, mask)
        return t, aux, rhs_data

    def refine(self, t_sip: torch.Tensor, views: SparseViews, mask: torch.Tensor, tile=None):
        """The MVA block, then (with ``prior``) the Refiner and its data-consistency step."""
        t, aux, rhs_data = self.aggregate(t_sip, views, mask, tile)
        if self.prior is None:
            return t
        return self.restore(t, views, mask, aux, rhs_data, tile)

    def restore(self, t, views, mask, aux, rhs_data, tile=None):
        """Refiner on the MVA estimate ``t`` + one data-consistency solve."""
        x = torch.cat([srgb_encode(t), aux], 1)
        z = srgb_decode(self.prior(x) if tile is None else tiled(self.prior, x, tile, 64)) * mask
        mu = F.softplus(self.mu_prior) / self.scale ** 2
        return self._consistent(views, z, mu, views.omega, rhs_data, mask)

    def forward(self, t_lr, mask_lr, mask, views: SparseViews):
        t_sip = self.sip(t_lr, mask_lr) * mask
        return self.refine(t_sip, views, mask), t_sip


def conjugate_gradient(H, b, x, m_inv, iterations: int):
    """Preconditioned CG on H x = b, one independent system per batch item (sums over C, H, W)."""
    dims = tuple(range(1, b.dim()))
    # At inference every full-size array is a buffer updated in place (the autograd graph needs
    # fresh ones): a fresh 2048² texture costs ~50 MB of page faults, as much as a pass over it.
    inplace = not torch.is_grad_enabled()
    r = b - H(x)
    z = m_inv * r
    p = z.clone() if inplace else z
    work = torch.empty_like(r) if inplace else None

    def dot(u, v):
        return (torch.mul(u, v, out=work) if inplace else u * v).sum(dims, keepdim=True)

    rz = dot(r, z)
    for k in range(iterations):
        Hp = H(p)
        alpha = rz / dot(p, Hp).clamp_min(1e-20)
        if inplace:
            x = x.addcmul(alpha, p) if k == 0 else x.addcmul_(alpha, p)
        else:
            x = x + alpha * p
        if k == iterations - 1:
            break
        if inplace:
            r.addcmul_(alpha, Hp, value=-1.0)
            z = torch.mul(m_inv, r, out=z)
        else:
            r = r - alpha * Hp
            z = m_inv * r
        rz_new = dot(r, z)
        beta = rz_new / rz.clamp_min(1e-20)
        p = p.mul_(beta).add_(z) if inplace else z + beta * p
        rz = rz_new
    return x


def channels_last(x: torch.Tensor) -> torch.Tensor:
    """``x`` in channels-last memory: the operator's products read and write textures that way, and
    oneDNN's convolutions run 1.1-1.8x faster on it than on the default layout (2 CPU threads)."""
    return x.contiguous(memory_format=torch.channels_last)


def tiled(fn, x: torch.Tensor, tile: int, halo: int, scale: int = 1) -> torch.Tensor:
    """Apply a convolutional ``fn`` (output ``scale``× the input size) tile by tile with a halo,
    in channels-last memory.

    Bounds peak memory on 4k-8k textures; the halo covers the receptive field, so the result
    matches the untiled one. ``tile`` and ``halo`` must keep the network's size constraints.
    """
    B, _, H, W = x.shape
    if H <= tile and W <= tile:
        return channels_last(fn(channels_last(x)))
    out = None
    for y0 in range(0, H, tile):
        for x0 in range(0, W, tile):
            ya, yb = max(y0 - halo, 0), min(y0 + tile + halo, H)
            xa, xb = max(x0 - halo, 0), min(x0 + tile + halo, W)
            o = fn(channels_last(x[..., ya:yb, xa:xb]))
            if out is None:
                out = torch.empty(B, o.shape[1], H * scale, W * scale, dtype=o.dtype, device=o.device,
                                  memory_format=torch.channels_last)     # the tiles cover it
            h, w = min(tile, H - y0), min(tile, W - x0)
            oy, ox = (y0 - ya) * scale, (x0 - xa) * scale
            out[..., y0 * scale:(y0 + h) * scale, x0 * scale:(x0 + w) * scale] = \
                o[..., oy:oy + h * scale, ox:ox + w * scale]
    return out
