"""Variational multi-view SR baseline (spec §3): ½ Σ‖C^½(A t − y)‖² + λ Σ ‖∇t‖₂ (coupled TV).

Minimised with the Condat–Vũ primal-dual method (the smooth data term enters through its
gradient), preconditioned per texel. ∇ uses forward differences between same-chart neighbours
and differences across UV seams between texels that show the same point of a mesh edge, so
charts are smoothed across their seams as if joined there and never across the gutter. Runs in
torch on the settings' device.
"""
from __future__ import annotations

import torch

from .network import SparseViews

# Dual step relative to the mean coverage of the observed texels: on generated x4 views this
# balance reached the converged energy's PSNR in the fewest iterations.
DUAL_STEP = 0.05


class ChartGradient:
    """Forward differences masked to same-chart neighbour pairs, plus differences across UV seams
    between the texel pairs that show the same surface point (``seams``: (P, 2) flat texel indices);
    ``div = −∇ᵀ``. ``grad`` returns (horizontal, vertical, seam) differences."""

    def __init__(self, right: torch.Tensor, down: torch.Tensor, seams: torch.Tensor = None):
        self.right = right.float()   # (1, 1, R, R)
        self.down = down.float()
        self.seams = seams if seams is not None and len(seams) else None

    def degree(self) -> torch.Tensor:
        """(1, 1, R, R): how many differences each texel takes part in (∇ᵀ∇ ≼ 2·diag(degree))."""
        d = self.right + self.down
        d[..., :, 1:] += self.right[..., :, :-1]
        d[..., 1:, :] += self.down[..., :-1, :]
        if self.seams is not None:
            flat = d.flatten(2)
            ones = torch.ones(len(self.seams), device=d.device)
            flat[0, 0].index_add_(0, self.seams[:, 0], ones)
            flat[0, 0].index_add_(0, self.seams[:, 1], ones)
        return d

    def grad(self, t):
        gx = torch.zeros_like(t)
        gy = torch.zeros_like(t)
        torch.sub(t[..., :, 1:], t[..., :, :-1], out=gx[..., :, :-1])
        torch.sub(t[..., 1:, :], t[..., :-1, :], out=gy[..., :-1, :])
        gs = None
        if self.seams is not None:
            flat = t.flatten(2)
            gs = flat[..., self.seams[:, 1]] - flat[..., self.seams[:, 0]]     # (B, 3, P)
        return gx.mul_(self.right), gy.mul_(self.down), gs

    def div(self, px, py, ps=None):
        px = px * self.right
        py = py * self.down
        d = px + py
        d[..., :, 1:] -= px[..., :, :-1]
        d[..., 1:, :] -= py[..., :-1, :]
        if ps is not None:
            flat = d.flatten(2)
            flat.index_add_(2, self.seams[:, 0], ps)
            flat.index_add_(2, self.seams[:, 1], ps, alpha=-1.0)
        return d


def _project(p, lam):
    """Each texel's (or pair's) vector over RGB (and both axes) onto the ball of radius λ, in place."""
    norm = sum(q.square().sum(1, keepdim=True) for q in p).sqrt_().clamp_min_(1e-20)
    scale = norm.reciprocal_().mul_(lam).clamp_max_(1.0)
    for q in p:
        q.mul_(scale)


def solve_tv(views: SparseViews, t0: torch.Tensor, D: ChartGradient, lam: float, iterations: int,
             tol: float, progress=None) -> torch.Tensor:
    """Condat–Vũ with a per-texel primal step; stops when ‖Δt‖/‖t‖ < tol.

    Every row of A sums to 1 and A ≥ 0, so Σ AᵀCA ≼ diag(ω); with ∇ᵀ∇ ≼ 2·diag(degree) the
    steps τ_p = 1 / (ω_p / 2 + 2σ·degree_p) meet the method's condition texel by texel. Against
    one global step (bounded by the best-covered texel and ‖∇‖²) poorly covered texels move up
    to ~10x faster: 300 iterations reach what the global step reached in over 1500.
    """
    omega = views.omega
    observed = omega > 0
    sigma = DUAL_STEP * float(omega[observed].mean()) if bool(observed.any()) else DUAL_STEP
    tau = 0.99 / (0.5 * omega + 2.0 * sigma * D.degree()).clamp_min(1e-12)
    t = t0.clone()
    t_bar = t.clone()
    px = torch.zeros_like(t)
    py = torch.zeros_like(t)
    ps = None
    for k in range(iterations):
        # In place where possible: on a 2048² texture each full-size temporary costs ~50 MB of traffic.
        gx, gy, gs = D.grad(t_bar)
        px.add_(gx, alpha=sigma)
        py.add_(gy, alpha=sigma)
        _project((px, py), lam)                       # vectorial TV: one 2×3 block per texel
        if gs is not None:
            ps = gs.mul_(sigma) if ps is None else ps.add_(gs, alpha=sigma)
            _project((ps,), lam)
        step = views.data_grad(t).sub_(D.div(px, py, ps)).mul_(tau)
        t_new = torch.sub(t, step).clamp_(0.0, 1.0)
        change = float((t_new - t).norm() / t.norm().clamp_min(1e-20))
        t_bar = torch.mul(t_new, 2.0).sub_(t)
        t = t_new
        if progress is not None and k % 10 == 0:
            progress(k / iterations, f"variational: iteration {k}")
        if change < tol:
            break
    return t
