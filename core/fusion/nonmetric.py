"""Non-metric class-pair priors by edge coupling (§4a on the grid, §5.3 on tetrahedra).

The metric solver (solver.py) pays phi^ij on the gradient jumps, so a prior that violates the
triangle inequality is silently replaced by its metric closure: an infinitely thin layer of a third
label k makes i|j cost phi^ik + phi^kj. Here every element couples the label distributions of its
base vertex a_0 and of each of its three edge ends a_k: m_k^ij >= 0 is the amount of label i at a_0
whose neighbour a_k carries j, with marginals sum_j m_k^ij = x^i(a_0) and sum_i m_k^ij = x^j(a_k).
The jump of pair i<j is y^ij = G (d^ij - d^ji), G = [g_1 g_2 g_3] the element's gradient
coefficients (E^-T on a tetrahedron, the identity on a voxel), d^ij = (m_1^ij, m_2^ij, m_3^ij),
so grad x^i = sum_k (x^i(a_k) - x^i(a_0)) g_k holds exactly and a transition i -> j can no longer
be routed through an absent label. Energy: sum_v <rho_v, x_v> + sum_E |E| sum_{i<j} phi^ij(y^ij).

Solved by the same preconditioned Chambolle-Pock scheme: primal x (simplex) and m (>= 0), duals
mu, nu (the two marginals) and q in the Wulff shapes. Gap: a feasible primal built from x (per
edge, keep min(x^i(a_0), x^i(a_k)) on the diagonal and couple the rest as a product) against the
dual bound with m restricted to [0, 1], which every feasible coupling satisfies.
Memory: 3 L^2 couplings (twice, with the extrapolation) plus 6 L + 3 P duals per element.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ..progress import as_progress
from .solver import Elements, SolverResult, project_simplex, stopped
from .wulff import ShapeBank


@dataclass
class CouplingState:
    x: torch.Tensor        # (V, L)
    m: torch.Tensor        # (L*L, 3, E): row i*L + j, edge k
    mu: torch.Tensor       # (L, 3, E)
    nu: torch.Tensor       # (L, 3, E)
    q: torch.Tensor        # (P, 3, E), bank order


def state_bytes(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int) -> int:
    """Bytes of the state, its extrapolations and the largest temporaries (float32)."""
    per_element = 4 * (3 * n_labels * n_labels * 4 + 3 * n_labels * 4 + 3 * n_pairs * 3 + 12 + 1) + 8 * 4
    return n_vertices * 4 * n_labels * 6 + n_elements * per_element


def unknowns(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int) -> int:
    return int(n_vertices * n_labels + n_elements * 3 * (n_labels * n_labels + 2 * n_labels + n_pairs))


class _Coupling:
    """The linear maps of the coupled problem for one element set."""

    def __init__(self, el: Elements, shapes: ShapeBank, n_labels: int):
        L = n_labels
        dev = el.g.device
        self.el, self.L = el, L
        pairs = [(i, j) for i in range(L) for j in range(i + 1, L)]
        order = [pairs[k] for k in shapes.order]
        self.forward = torch.tensor([i * L + j for i, j in order], device=dev)
        self.backward = torch.tensor([j * L + i for i, j in order], device=dev)
        self.G = el.g[:, 1:].permute(1, 2, 0).contiguous()          # (3 edges k, 3 components c, E)
        self.base = el.idx[:, 0]
        self.ends = el.idx[:, 1:].T.contiguous()                      # (3, E)

    def jumps(self, m):
        """y (P, 3, E) = G (d^ij - d^ji)."""
        d = m[self.forward] - m[self.backward]                         # (P, 3 k, E)
        return torch.einsum("pke,kce->pce", d, self.G)

    def jumps_adjoint(self, q):
        """Coefficients of m (L*L, 3, E) in <q, jumps(m)>."""
        t = torch.einsum("pce,kce->pke", q, self.G)
        out = torch.zeros(self.L * self.L, 3, q.shape[2], device=q.device, dtype=q.dtype)
        out.index_add_(0, self.forward, t)
        out.index_add_(0, self.backward, -t)
        return out

    def marginals(self, m):
        """(sum_j m^ij, sum_i m^ij), each (L, 3, E)."""
        mm = m.reshape(self.L, self.L, 3, -1)
        return mm.sum(1), mm.sum(0)

    def vertex_values(self, x):
        """x (L, V) at the base vertex (L, 1, E) and at the edge ends (L, 3, E)."""
        return x[:, self.base][:, None], x[:, self.ends]

    def vertex_adjoint(self, mu, nu, vol):
        """Coefficients of x (L, V) in -(<mu, x(a_0)> + <nu, x(a_k)>) weighted by the element volume."""
        out = torch.zeros(self.L, self.el.n_vertices, device=mu.device, dtype=mu.dtype)
        out.index_add_(1, self.base, mu.sum(1) * vol)
        for k in range(3):
            out.index_add_(1, self.ends[k], nu[:, k] * vol)
        return -out

    def product_coupling(self, x):
        """A feasible coupling for x: diagonal min(x^i(a_0), x^i(a_k)), the rest as a product."""
        a, b = self.vertex_values(x)
        a = a.expand_as(b)
        diag = torch.minimum(a, b)
        ra, rb = a - diag, b - diag
        s = ra.sum(0, keepdim=True).clamp_min(1e-12)
        m = ra[:, None] * rb[None] / s[None]
        idx = torch.arange(self.L, device=x.device)
        m[idx, idx] += diag
        return m.reshape(self.L * self.L, 3, -1)


def initial_state(ops: _Coupling, n_pairs: int, x: Optional[torch.Tensor] = None) -> CouplingState:
    L, E = ops.L, ops.el.n
    dev = ops.G.device
    if x is None:
        x = torch.full((ops.el.n_vertices, L), 1.0 / L, device=dev)
    z = lambda *s: torch.zeros(*s, device=dev)
    return CouplingState(x, ops.product_coupling(x.T.contiguous()), z(L, 3, E), z(L, 3, E), z(n_pairs, 3, E))


def solve(el: Elements, rho: torch.Tensor, shapes: ShapeBank, max_iterations: int,
          state: Optional[CouplingState] = None, tol_gap: float = 1e-3, tol_energy: float = 2e-4,
          check_every: int = 25, progress=None) -> SolverResult:
    """At most ``max_iterations`` preconditioned primal-dual steps of the coupled problem on ``rho`` (V, L)."""
    progress = as_progress(progress)
    V, L = rho.shape
    ops = _Coupling(el, shapes, L)
    P = len(shapes.order)
    if state is None:
        state = initial_state(ops, P)
    x, m, mu, nu, q = state.x.T.contiguous(), state.m, state.mu, state.nu, state.q
    rho_t = rho.T.contiguous()
    vol = el.vol
    # Diagonal preconditioning (Pock-Chambolle, alpha = 1); the volumes cancel in every step but x's.
    absG = ops.G.abs()
    sigma_marginal = 1.0 / (L + 1)
    sigma_q = (0.5 / absG.sum(0).clamp_min(1e-12))[None]                  # (1, 3 c, E)
    offdiag = (1 - torch.eye(L, device=rho.device)).reshape(L * L, 1, 1)
    tau_m = 1.0 / (2.0 + offdiag * absG.sum(1)[None])                     # (L*L, 3 k, E)
    tau_acc = torch.zeros(V, device=rho.device)
    tau_acc.index_add_(0, ops.base, 3 * vol)
    for k in range(3):
        tau_acc.index_add_(0, ops.ends[k], vol)
    tau_x = 1.0 / tau_acc.clamp_min(1e-12)
    x_bar, m_bar = x.clone(), m.clone()
    history = []
    gap, energy = float("inf"), float("inf")
    it = 0
    while it < max_iterations:
        rows, cols = ops.marginals(m_bar)
        at_base, at_ends = ops.vertex_values(x_bar)
        mu.add_(rows - at_base, alpha=sigma_marginal)
        nu.add_(cols - at_ends, alpha=sigma_marginal)
        q.addcmul_(sigma_q, ops.jumps(m_bar))
        shapes.project_(q)
        coef = ops.jumps_adjoint(q) + (mu[:, None] + nu[None]).reshape(L * L, 3, -1)
        m_new = (m - tau_m * coef).clamp_min_(0)
        x_new = project_simplex(x - tau_x * (rho_t + ops.vertex_adjoint(mu, nu, vol)))
        torch.sub(2 * x_new, x, out=x_bar)
        torch.sub(2 * m_new, m, out=m_bar)
        x, m = x_new, m_new
        it += 1
        if it % check_every == 0 or it == max_iterations:
            energy, dual = _bounds(ops, rho_t, shapes, x, mu, nu, q, vol)
            gap = (energy - dual) / max(abs(energy), abs(dual), 1e-9)
            progress(it / max_iterations, f"primal-dual iteration {it} (non-metric), gap {gap:.2e}")
            if stopped(history, it, energy, gap, tol_gap, tol_energy):
                break
    return SolverResult(CouplingState(x.T.contiguous(), m, mu, nu, q), it, float(gap), float(energy), history)


def _bounds(ops, rho, shapes, x, mu, nu, q, vol):
    """Energy of the feasible point (x, product coupling of x) and the dual bound with 0 <= m <= 1."""
    energy = (rho * x).sum() + (vol * shapes.support(ops.jumps(ops.product_coupling(x)))).sum()
    L = ops.L
    coef = ops.jumps_adjoint(q) + (mu[:, None] + nu[None]).reshape(L * L, 3, -1)
    dual = ((rho + ops.vertex_adjoint(mu, nu, vol)).min(0).values.sum()
            + (vol * coef.clamp_max(0).sum((0, 1))).sum())
    return float(energy), float(dual)
