"""Variational multi-view SR baseline (spec §3): ½ Σ‖C^½(A t − y)‖² + λ Σ ‖∇t‖₂ (coupled TV).

Minimised with the Condat–Vũ primal-dual method (the smooth data term enters through its
gradient). ∇ uses forward differences between same-chart neighbours only, so seams are never
smoothed across. Runs in torch on the settings' device.
"""
from __future__ import annotations

import torch

from .network import SparseViews


class ChartGradient:
    """Forward differences masked to same-chart neighbour pairs; ``div = −∇ᵀ``."""

    def __init__(self, right: torch.Tensor, down: torch.Tensor):
        self.right = right.float()   # (1, 1, R, R)
        self.down = down.float()

    def grad(self, t):
        gx = torch.zeros_like(t)
        gy = torch.zeros_like(t)
        torch.sub(t[..., :, 1:], t[..., :, :-1], out=gx[..., :, :-1])
        torch.sub(t[..., 1:, :], t[..., :-1, :], out=gy[..., :-1, :])
        return gx.mul_(self.right), gy.mul_(self.down)

    def div(self, px, py):
        px = px * self.right
        py = py * self.down
        d = px + py
        d[..., :, 1:] -= px[..., :, :-1]
        d[..., 1:, :] -= py[..., :-1, :]
        return d


def power_iteration(views: SparseViews, shape, iterations: int = 20, seed: int = 0) -> float:
    """Largest eigenvalue of Σ AᵀCA (the data term's Lipschitz constant)."""
    g = torch.Generator(device="cpu").manual_seed(seed)
    v = torch.rand(shape, generator=g).to(views.c.device)
    zero = views.data_grad(torch.zeros(shape, device=views.c.device))
    lam = 1.0
    for _ in range(iterations):
        w = views.data_grad(v) - zero
        lam = float(w.norm() / v.norm().clamp_min(1e-20))
        v = w / w.norm().clamp_min(1e-20)
    return lam


def solve_tv(views: SparseViews, t0: torch.Tensor, D: ChartGradient, lam: float, iterations: int,
             tol: float, progress=None, lipschitz: float = None) -> torch.Tensor:
    """Condat–Vũ: σ = 1/(2√8), τ = 1/(L/2 + 8σ); stops when ‖Δt‖/‖t‖ < tol.

    ``lipschitz``: an upper bound on L to use instead of 20 power iterations (e.g. max ω: every
    row of A sums to 1, so the row sums of AᵀCA are ω and bound its largest eigenvalue).
    """
    L = power_iteration(views, t0.shape) if lipschitz is None else lipschitz
    sigma = 1.0 / (2.0 * 8 ** 0.5)
    tau = 1.0 / (L / 2 + 8 * sigma)
    t = t0.clone()
    t_bar = t.clone()
    px = torch.zeros_like(t)
    py = torch.zeros_like(t)
    for k in range(iterations):
        # In place where possible: on a 2048² texture each full-size temporary costs ~50 MB of traffic.
        gx, gy = D.grad(t_bar)
        px.add_(gx, alpha=sigma)
        py.add_(gy, alpha=sigma)
        # Project each texel's 2×3 block onto the ball of radius λ (vectorial TV over RGB).
        norm = (px.square() + py.square()).sum(1, keepdim=True).sqrt_().clamp_min_(1e-20)
        scale = norm.reciprocal_().mul_(lam).clamp_max_(1.0)
        px.mul_(scale)
        py.mul_(scale)
        step = views.data_grad(t).sub_(D.div(px, py))
        t_new = torch.add(t, step, alpha=-tau).clamp_(0.0, 1.0)
        change = float((t_new - t).norm() / t.norm().clamp_min(1e-20))
        t_bar = torch.mul(t_new, 2.0).sub_(t)
        t = t_new
        if progress is not None and k % 10 == 0:
            progress(k / iterations, f"variational: iteration {k}")
        if change < tol:
            break
    return t
