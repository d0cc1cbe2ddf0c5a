"""Preconditioned primal-dual (Chambolle-Pock) solver for the lifted multi-label energy (§5.1).

The discretisation enters only through :class:`Elements`: every element has 4 vertices, a
constant gradient ``grad x = sum_a x[idx[a]] g[a]`` and a volume. P1 tetrahedra fill it with the
barycentric gradients; the voxel grid fills it with forward-difference stencils (a voxel, its
+x, +y, +z neighbours, g = (-1,-1,-1), e_x, e_y, e_z; zero rows at the border = Neumann). So grid
and FEM run this one function.

Unknowns: x (V, L) on the simplex, jump fields y (P, 3, E); duals lambda (L, 3, E) for the
constraint grad x^i = (A y)^i. The surface cost phi(y) is handled by its proximal map (Moreau:
prox_{t phi}(v) = v - t Pi_W(v / t)) instead of a stored dual p in the Wulff shapes (§5.1 as
written), which saves P * 3 floats per element and one extrapolation. Stops when the relative
primal-dual gap or the relative energy change per check falls under its tolerance.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Optional

import torch

from ..progress import as_progress
from .wulff import ShapeBank


@dataclass
class Elements:
    idx: torch.Tensor      # (E, 4) int64 vertex ids
    g: torch.Tensor        # (E, 4, 3) gradient coefficients
    vol: torch.Tensor      # (E,) element volume (normalised units, finest cell = 1)
    n_vertices: int

    @property
    def n(self) -> int:
        return self.idx.shape[0]


@dataclass
class SolverState:
    x: torch.Tensor
    y: torch.Tensor
    lam: torch.Tensor


@dataclass
class SolverResult:
    state: SolverState
    iterations: int
    gap: float
    energy: float
    history: list = field(default_factory=list)


def state_bytes(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int) -> int:
    """Bytes the solver holds (float32 state, its extrapolations and temporaries, the elements and the
    two CSR stencil matrices)."""
    per_vertex = 4 * n_labels * 6
    per_element = 4 * (n_labels * 3 * 3 + n_pairs * 3 * 4 + 12 + 1 + 3) + 8 * 4 + 4 * 4 * n_labels + 2 * 12 * 12
    return n_vertices * per_vertex + n_elements * per_element


def bytes_per_iteration(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int) -> int:
    """Estimated memory traffic of one iteration of :func:`solve` as written (each torch op streams its
    operands and its temporary result: about 97 floats per element and label, 66 per element and
    pair, 40 for stencils and ids, 16 per vertex and label)."""
    return 4 * (n_elements * (97 * n_labels + 66 * n_pairs + 40) + n_vertices * 16 * n_labels)


def incidence(n_labels: int, order, device) -> torch.Tensor:
    """M (L, P): (A y)^l = sum_p M[l, p] y^p, +1 for the pair's second label, -1 for its first;
    columns follow the pair ``order`` of the Wulff shape bank (which may leave redundant pairs out)."""
    pairs = [(i, j) for i in range(n_labels) for j in range(i + 1, n_labels)]
    M = torch.zeros(n_labels, len(order), device=device)
    for k, pair in enumerate(order):
        i, j = pairs[pair]
        M[i, k], M[j, k] = -1.0, 1.0
    return M


def project_simplex(v: torch.Tensor) -> torch.Tensor:
    """Euclidean projection of each column (labels along dim 0) onto the probability simplex."""
    u, _ = torch.sort(v, dim=0, descending=True)
    css = u.cumsum(0) - 1
    k = torch.arange(1, v.shape[0] + 1, device=v.device, dtype=v.dtype)[:, None]
    r = ((u - css / k) > 0).sum(0, keepdim=True).clamp_min(1)
    theta = css.gather(0, r - 1) / r.to(v.dtype)
    return (v - theta).clamp_min(0)


def initial_state(n_vertices, n_elements, n_labels, n_pairs, device) -> SolverState:
    x = torch.full((n_vertices, n_labels), 1.0 / n_labels, device=device)
    z = lambda *s: torch.zeros(*s, device=device)
    return SolverState(x, z(n_pairs, 3, n_elements), z(n_labels, 3, n_elements))


class _Operators:
    """grad and its adjoint on label-major fields: x (L, V), gradients (L, 3, E).

    Both are sparse CSR products with the (3E x V) stencil matrix and its transpose, built once per
    solve: about 2x faster on CPU than four gathers plus four index_add_ scatters (which serialise
    on repeated vertex ids), for 12 values and column indices per element and direction."""

    def __init__(self, el: Elements, M: torch.Tensor):
        self.el, self.M = el, M
        self.L, self.P = M.shape
        E, dev = el.n, el.idx.device
        rows = (torch.arange(3, device=dev)[:, None, None] * E + torch.arange(E, device=dev)[None, :, None])
        index = torch.stack([rows.expand(3, E, 4).reshape(-1), el.idx[None].expand(3, E, 4).reshape(-1)])
        G = torch.sparse_coo_tensor(index, el.g.permute(2, 0, 1).reshape(-1), (3 * E, el.n_vertices),
                                    check_invariants=False).coalesce()
        with warnings.catch_warnings():       # "sparse CSR support is in beta": the products used here are stable
            warnings.simplefilter("ignore", UserWarning)
            self.G = G.to_sparse_csr()
            self.Gt = G.t().coalesce().to_sparse_csr()

    def grad(self, x):
        return (self.G @ x.T).T.reshape(self.L, 3, -1)

    def grad_adjoint(self, lam, weight):
        return (self.Gt @ (lam * weight).reshape(self.L, -1).T).T

    def jumps(self, y):
        """(A y): (P, 3, E) -> (L, 3, E)."""
        return (self.M @ y.reshape(self.P, -1)).reshape(self.L, 3, -1)

    def jumps_adjoint(self, lam):
        """A^T lambda = lambda^j - lambda^i per pair: (L, 3, E) -> (P, 3, E)."""
        return (self.M.T @ lam.reshape(self.L, -1)).reshape(self.P, 3, -1)


def solve(el: Elements, rho: torch.Tensor, shapes: ShapeBank, max_iterations: int, state: Optional[SolverState] = None,
          tol_gap: float = 1e-3, tol_energy: float = 2e-4, check_every: int = 25, progress=None) -> SolverResult:
    """Run at most ``max_iterations`` preconditioned primal-dual steps on data ``rho`` (V, L)."""
    progress = as_progress(progress)
    dev = rho.device
    V, L = rho.shape
    ops = _Operators(el, incidence(L, shapes.order, dev))
    if state is None:
        state = initial_state(V, el.n, L, ops.P, dev)
    rho_t = rho.T.contiguous()
    x, y, lam = state.x.T.contiguous(), state.y, state.lam
    # Diagonal preconditioning (Pock-Chambolle, alpha = 1); the element volumes cancel in the steps of
    # lambda and y (every y^ij enters the two constraints of labels i and j: tau_y = 1/2).
    sigma = (1.0 / (el.g.abs().sum(1) + (L - 1))).T[None].contiguous()
    tau_acc = torch.zeros(V, device=dev)
    tau_acc.index_add_(0, el.idx.reshape(-1), (el.vol[:, None] * el.g.abs().sum(2)).reshape(-1))
    tau = 1.0 / tau_acc.clamp_min(1e-12)
    tau_y = 0.5
    vol = el.vol
    x_bar, y_bar = x.clone(), y.clone()
    history = []
    gap, energy = float("inf"), float("inf")
    it = 0
    while it < max_iterations:
        lam.addcmul_(sigma, ops.grad(x_bar) - ops.jumps(y_bar))
        x_new = project_simplex(x - tau * (rho_t + ops.grad_adjoint(lam, vol)))
        y_new = y + tau_y * ops.jumps_adjoint(lam)
        w = y_new / tau_y
        shapes.project_(w)
        y_new.sub_(w, alpha=tau_y)
        torch.sub(2 * x_new, x, out=x_bar)
        torch.sub(2 * y_new, y, out=y_bar)
        x, y = x_new, y_new
        it += 1
        if it % check_every == 0 or it == max_iterations:
            energy, dual = _bounds(ops, rho_t, shapes, x, y, lam, vol)
            gap = (energy - dual) / max(abs(energy), abs(dual), 1e-9)
            progress(it / max_iterations, f"primal-dual iteration {it}, gap {gap:.2e}")
            if stopped(history, it, energy, gap, tol_gap, tol_energy):
                break
    return SolverResult(SolverState(x.T.contiguous(), y, lam), it, float(gap), float(energy), history)


def stopped(history: list, it: int, energy: float, gap: float, tol_gap: float, tol_energy: float) -> bool:
    """Record a check in ``history``; stop on a small relative primal-dual gap or a stalled energy."""
    stalled = bool(history) and abs(energy - history[-1][1]) < tol_energy * max(abs(energy), 1e-9)
    history.append((it, energy, gap))
    return gap < tol_gap or stalled


def _bounds(ops, rho, shapes, x, y, lam, vol):
    """A feasible primal energy and a dual lower bound.

    Primal: y is corrected by the least-norm fix A^T r / L of the residual r = grad x - A y (A A^T
    is the complete-graph Laplacian and r sums to zero over labels), so (x, y') is feasible.
    Dual: lambda is scaled per element into the Wulff constraints (they contain 0), which makes
    sum_v min_l (rho + G* lambda)_v a valid lower bound.
    """
    r = ops.grad(x) - ops.jumps(y)
    y_feasible = y + ops.jumps_adjoint(r) / ops.L
    energy = (rho * x).sum() + (vol * shapes.support(y_feasible)).sum()
    scale = 1.0 / shapes.gauge(ops.jumps_adjoint(lam)).clamp_min(1.0)
    dual = (rho + ops.grad_adjoint(lam, vol * scale)).min(0).values.sum()
    return float(energy), float(dual)
