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
    ``div = −∇ᵀ``. The in-chart differences of a (B, C, R, R) texture are one (B, 2, C, R, R) field
    (horizontal, vertical), so that the solver updates and projects both with one pass each."""

    def __init__(self, right: torch.Tensor, down: torch.Tensor, seams: torch.Tensor = None):
        self.mask = torch.stack([right.float(), down.float()], 1)   # (1, 2, 1, R, R)
        self.seams = seams if seams is not None and len(seams) else None

    def degree(self) -> torch.Tensor:
        """(1, 1, R, R): how many differences each texel takes part in (∇ᵀ∇ ≼ 2·diag(degree))."""
        right, down = self.mask[:, 0], self.mask[:, 1]
        d = right + down
        d[..., :, 1:] += right[..., :, :-1]
        d[..., 1:, :] += down[..., :-1, :]
        if self.seams is not None:
            flat = d.flatten(2)
            ones = torch.ones(len(self.seams), device=d.device)
            flat[0, 0].index_add_(0, self.seams[:, 0], ones)
            flat[0, 0].index_add_(0, self.seams[:, 1], ones)
        return d

    def field(self, t: torch.Tensor) -> torch.Tensor:
        """A zero (B, 2, C, R, R) field for the differences of ``t``."""
        return t.new_zeros((t.shape[0], 2) + t.shape[1:])

    def differences(self, t: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        """Unmasked forward differences of ``t`` into ``out`` (from :meth:`field`: its last column
        and row stay zero)."""
        torch.sub(t[..., :, 1:], t[..., :, :-1], out=out[:, 0, ..., :, :-1])
        torch.sub(t[..., 1:, :], t[..., :-1, :], out=out[:, 1, ..., :-1, :])
        return out

    def seam_differences(self, t: torch.Tensor):
        """(B, C, P) differences across the seam pairs, or None without seams."""
        if self.seams is None:
            return None
        flat = t.flatten(2)
        return flat[..., self.seams[:, 1]] - flat[..., self.seams[:, 0]]

    def grad(self, t: torch.Tensor):
        """(in-chart differences (B, 2, C, R, R), seam differences (B, C, P) or None)."""
        return self.differences(t, self.field(t)).mul_(self.mask), self.seam_differences(t)

    def div(self, p: torch.Tensor, ps: torch.Tensor = None, out: torch.Tensor = None) -> torch.Tensor:
        """−∇ᵀ(p, ps) into ``out`` (a (B, C, R, R) buffer) for a field ``p`` that vanishes off the
        same-chart pairs, as ∇'s output and its projections onto balls do."""
        px, py = p[:, 0], p[:, 1]
        d = torch.add(px, py, out=out)
        d[..., :, 1:] -= px[..., :, :-1]
        d[..., 1:, :] -= py[..., :-1, :]
        if ps is not None:
            flat = d.flatten(2)
            flat.index_add_(2, self.seams[:, 0], ps)
            flat.index_add_(2, self.seams[:, 1], ps, alpha=-1.0)
        return d


def _project(p: torch.Tensor, lam: float, norm: torch.Tensor = None) -> None:
    """Each texel's (or pair's) vector over the axes between the batch and the last two (a field's
    2×3 block per texel) or the last one (a seam pair's RGB) onto the ball of radius λ, in place;
    ``norm`` is a buffer for one plane per batch item. A chain of products over the planes: torch's
    norm over two small axes runs an order of magnitude slower on a CPU."""
    planes = p.flatten(1, -3) if p.dim() > 3 else p
    norm = torch.empty_like(planes[:, 0]) if norm is None else norm
    torch.mul(planes[:, 0], planes[:, 0], out=norm)
    for k in range(1, planes.shape[1]):
        norm.addcmul_(planes[:, k], planes[:, k])
    planes.mul_(norm.sqrt_().clamp_min_(lam).reciprocal_().mul_(lam).unsqueeze(1))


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
    # Every full-size array lives in a buffer made once: a fresh 2048² texture costs ~50 MB of page
    # faults, as much as a pass over it.
    t = t0.clone()
    t_new = torch.empty_like(t)
    t_bar = t.clone()
    delta = torch.empty_like(t)
    div = torch.empty_like(t)
    diff = D.field(t)
    p = D.field(t)
    norm = torch.empty_like(t[:, 0])
    ps = None
    t_norm = float(t.norm())
    for k in range(iterations):
        D.differences(t_bar, diff)
        p.addcmul_(diff, D.mask, value=sigma)         # p stays zero off the same-chart pairs
        _project(p, lam, norm)
        gs = D.seam_differences(t_bar)
        if gs is not None:
            ps = gs.mul_(sigma) if ps is None else ps.add_(gs, alpha=sigma)
            _project(ps, lam)
        step = torch.sub(views.data_grad(t), D.div(p, ps, out=div), out=div)
        torch.addcmul(t, step, tau, value=-1.0, out=t_new).clamp_(0.0, 1.0)
        torch.sub(t_new, t, out=delta)
        change = float(delta.norm()) / max(t_norm, 1e-20)
        torch.add(t_new, delta, out=t_bar)             # 2 t_new − t
        t, t_new = t_new, t
        t_norm = float(t.norm())
        if progress is not None and k % 10 == 0:
            progress(k / iterations, f"variational: iteration {k}")
        if change < tol:
            break
    return t
