"""Preconditioned primal-dual (Chambolle-Pock) solver for the lifted multi-label energy (§5.1).

The discretisation enters only through :class:`Elements`: every element has 4 vertices, a
constant gradient ``grad x = sum_a x[idx[a]] g[a]`` and a volume. P1 tetrahedra fill it with the
barycentric gradients; the voxel grid fills it with forward-difference stencils (a voxel, its
+x, +y, +z neighbours, g = (-1,-1,-1), e_x, e_y, e_z; zero rows at the border = Neumann). So grid
and FEM run this one function. A grid also gives its ``grid_shape``: its stencil is then applied
by slicing (forward differences and their adjoint), equal to the sparse product to round-off.
A narrow band laid out in ``bricks`` of cells (:class:`Bricks`) is applied by shifts of its flat
field, the bricks' last layer's differences reaching into the neighbouring brick by one gather per axis.
Elements may mark ``fixed`` vertices (a narrow band's neighbours outside it): their x stays at the
initial state's value, and the dual bound takes that value there instead of the simplex minimum.

Unknowns: x (V, L) on the simplex, jump fields y (P, 3, E); duals lambda (L, 3, E) for the
constraint grad x^i = (A y)^i. The surface cost phi(y) is handled by its proximal map (Moreau:
prox_{t phi}(v) = v - t Pi_W(v / t)) instead of a stored dual p in the Wulff shapes (§5.1 as
written), which saves P * 3 floats per element and one extrapolation. Stops when the relative
primal-dual gap or the relative energy change per check falls under its tolerance.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Optional, Tuple

import torch

from ..progress import as_progress
from .wulff import ShapeBank


@dataclass
class Bricks:
    """A lattice in cubes of ``size``^3 cells, vertex = element = brick cell in (brick, i, j, k) order;
    an element's differences are those of ``mask`` (3, B, s, s, s) (0 = left out), the +axis
    neighbour of a brick's last layer the first layer of brick ``next[axis]`` (itself where there is none)."""
    size: int
    next: torch.Tensor     # (3, B) int64
    mask: torch.Tensor     # (3, B, s, s, s) float


@dataclass
class Elements:
    idx: torch.Tensor      # (E, 4) int64 vertex ids
    g: torch.Tensor        # (E, 4, 3) gradient coefficients
    vol: torch.Tensor      # (E,) element volume (normalised units, finest cell = 1)
    n_vertices: int
    grid_shape: Optional[Tuple[int, int, int]] = None   # the voxel grid's (nx, ny, nz): vertex = element = voxel
    fixed: Optional[torch.Tensor] = None    # (V,) bool: vertices whose x stays as the initial state gives it
    fixed_energy: float = 0.0   # the constant energy of the cells left out, so the gap is relative to the whole
    bricks: Optional[Bricks] = None     # the band's brick layout, applied by slicing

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


def state_bytes(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int, sliced: bool = False) -> int:
    """Bytes the solver holds (float32 state, its extrapolations and temporaries, the elements, and
    the two CSR stencil matrices, which the grid and the band's bricks replace by slicing: ``sliced``)."""
    per_vertex = 4 * n_labels * 6
    per_element = 4 * (n_labels * 3 * 3 + n_pairs * 3 * 4 + 12 + 1 + 3) + 8 * 4 + 4 * 4 * n_labels
    stencil = 0 if sliced else 2 * 12 * 12
    return n_vertices * per_vertex + n_elements * (per_element + stencil)


def bytes_per_iteration(n_cells: int, n_labels: int, n_pairs: int) -> int:
    """Estimated memory traffic of one iteration of :func:`solve` on a grid of ``n_cells`` as written
    (each torch op streams its operands and its result; the simplex network's rows stay in cache):
    about 72 floats per cell and label, 46 per cell and pair."""
    return 4 * n_cells * (72 * n_labels + 46 * n_pairs + 4)


def floor_bytes_per_iteration(n_vertices: int, n_elements: int, n_labels: int, n_pairs: int) -> int:
    """The memory-bandwidth floor of one iteration: every array it must touch streamed once (x and its
    extrapolation read and written, rho and tau read; lambda, y and its extrapolation read and
    written, sigma read)."""
    return 4 * (n_vertices * (5 * n_labels + 1) + n_elements * (6 * n_labels + 12 * n_pairs + 3))


def incidence(n_labels: int, order, device) -> torch.Tensor:
    """M (L, P): (A y)^l = sum_p M[l, p] y^p, +1 for the pair's second label, -1 for its first;
    columns follow the pair ``order`` of the Wulff shape bank (which may leave redundant pairs out)."""
    pairs = [(i, j) for i in range(n_labels) for j in range(i + 1, n_labels)]
    M = torch.zeros(n_labels, len(order), device=device)
    for k, pair in enumerate(order):
        i, j = pairs[pair]
        M[i, k], M[j, k] = -1.0, 1.0
    return M


def project_simplex(v: torch.Tensor, out: Optional[torch.Tensor] = None,
                    keep: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Euclidean projection of each column (labels along dim 0) onto the probability simplex (into
    ``out``, which may be ``v``); the columns ``keep`` marks (non-negative) come back as they are.

    The projection is (v - theta)_+ with theta = max_k (u_1 + ... + u_k - 1) / k over the values u
    sorted in decreasing order (that mean rises while u_k lies above it, then falls). The few labels
    are sorted by a bubble network of row-wise max / min: each row is small enough to stay in cache,
    where torch.sort along the short axis streams the whole field many times (14x slower on CPU for
    5 labels)."""
    u = list(v.unbind(0))
    n = len(u)
    for i in range(n - 1):
        for j in range(n - 1 - i):
            u[j], u[j + 1] = torch.maximum(u[j], u[j + 1]), torch.minimum(u[j], u[j + 1])
    total = u[0] - 1
    theta = total.clone()
    for k in range(1, n):
        theta = torch.maximum(theta, total.add_(u[k]) / (k + 1))
    if keep is not None:      # one flag per column: a pass over theta instead of torch.where over the field
        theta.masked_fill_(keep, 0)
    return torch.sub(v, theta, out=out).clamp_(min=0)


def initial_state(n_vertices, n_elements, n_labels, n_pairs, device) -> SolverState:
    x = torch.full((n_vertices, n_labels), 1.0 / n_labels, device=device)
    z = lambda *s: torch.zeros(*s, device=device)
    return SolverState(x, z(n_pairs, 3, n_elements), z(n_labels, 3, n_elements))


class _SparseGradient:
    """grad on label-major fields, x (L, V) -> (L, 3, E), as sparse CSR products with the (3E x V)
    stencil matrix and its transpose, built once per solve: about 2x faster on CPU than four gathers
    plus four index_add_ scatters (which serialise on repeated vertex ids)."""

    def __init__(self, el: Elements):
        E, dev = el.n, el.idx.device
        rows = (torch.arange(3, device=dev)[:, None, None] * E + torch.arange(E, device=dev)[None, :, None])
        index = torch.stack([rows.expand(3, E, 4).reshape(-1), el.idx[None].expand(3, E, 4).reshape(-1)])
        G = torch.sparse_coo_tensor(index, el.g.permute(2, 0, 1).reshape(-1), (3 * E, el.n_vertices),
                                    check_invariants=False).coalesce()
        with warnings.catch_warnings():       # "sparse CSR support is in beta": the products used here are stable
            warnings.simplefilter("ignore", UserWarning)
            self.G = G.to_sparse_csr()
            self.Gt = G.t().coalesce().to_sparse_csr()

    def apply(self, x, out=None):
        return (self.G @ x.T).T.reshape(x.shape[0], 3, -1)

    def adjoint(self, w, out=None, plus=None):
        g = (self.Gt @ w.reshape(w.shape[0], -1).T).T
        return g if plus is None else g.add_(plus)


class _GridGradient:
    """grad on a voxel grid: x (L, V) seen as (L, nx, ny, nz), three forward differences, zero in the
    last layer of each axis (Neumann); the adjoint is the negative backward difference. Pure slicing
    into preallocated buffers: no index reads, no sparse products."""

    def __init__(self, shape):
        self.shape = tuple(int(n) for n in shape)

    def apply(self, x, out=None):
        L = x.shape[0]
        out = torch.empty(L, 3, x.shape[1], device=x.device, dtype=x.dtype) if out is None else out
        v, o = x.view(L, *self.shape), out.view(L, 3, *self.shape)
        for axis, n in enumerate(self.shape):
            oa, d = o[:, axis], axis + 1
            torch.sub(v.narrow(d, 1, n - 1), v.narrow(d, 0, n - 1), out=oa.narrow(d, 0, n - 1))
            oa.narrow(d, n - 1, 1).zero_()
        return out

    def adjoint(self, w, out=None, plus=None):
        """plus + G^T w, (L, 3, E) -> (L, V): per axis, w[s - e] - w[s], the last layer's w left out."""
        L = w.shape[0]
        out = torch.empty(L, w.shape[2], device=w.device, dtype=w.dtype) if out is None else out
        o, wv = out.view(L, *self.shape), w.view(L, 3, *self.shape)
        out.zero_() if plus is None else out.copy_(plus)
        for axis, n in enumerate(self.shape):
            if n < 2:
                continue
            wa, d = wv[:, axis], axis + 1
            o.narrow(d, 0, n - 1).sub_(wa.narrow(d, 0, n - 1))
            o.narrow(d, 1, n - 1).add_(wa.narrow(d, 0, n - 1))
        return out


class _BrickGradient:
    """grad on a lattice in bricks (:class:`Bricks`), x (L, V) in brick order. Per axis one forward
    difference over the whole flat field at the axis's stride inside a brick (s^2, s, 1: one long
    contiguous pass, where slicing inside the bricks runs on rows of s - 1 floats that barely
    vectorise), then the last layer's, which reached into the next block, redone against the next
    brick's first layer (one gather per axis). The adjoint slices inside the bricks (a flat shift
    there would need the last layer taken back out: one pass more) and scatters the last layer to
    the next brick (one index_add_ per axis; each brick has one next brick).

    Masking would cost the iteration a pass over its differences and one over the duals; most of the
    mask's zeros lie on the brick cells that are no element, whose jumps and duals the solver keeps
    at 0 by a zero step size there. So
    :meth:`differences` zeroes only the few masked differences of elements (the lattice's border,
    ``border``), and :meth:`adjoint` takes w zero on the cells that are no element and takes the
    border's terms back out; :meth:`apply` is the masked operator."""

    def __init__(self, bricks: Bricks):
        self.b = bricks
        B, s = bricks.next.shape[1], bricks.size
        self.shape = (B,) + (s,) * 3
        mask = bricks.mask.reshape(3, -1)
        V = mask.shape[1]
        self.elements = mask.amax(0) > 0                     # (V,) cells with a difference
        self.border = torch.nonzero(((mask == 0) & self.elements).reshape(-1))[:, 0]     # into (3, V)
        axis, cell = self.border // V, self.border % V
        stride = s ** (2 - axis)
        layer = (cell % s ** 3) // stride % s
        ahead = bricks.next[axis, cell // s ** 3] * s ** 3 + cell % s ** 3 - (s - 1) * stride
        self.border_cells, self.border_ahead = cell, torch.where(layer == s - 1, ahead, cell + stride)

    def differences(self, x, out=None):
        """The forward differences, masked only at ``border``: on the cells that are no element they hold
        finite values of no meaning."""
        L, s, V = x.shape[0], self.b.size, x.shape[1]
        out = torch.empty(L, 3, V, device=x.device, dtype=x.dtype) if out is None else out
        v, o = x.view(L, *self.shape), out.view(L, 3, *self.shape)
        for axis in range(3):
            stride, d = s ** (2 - axis), axis + 2
            torch.sub(x[:, stride:], x[:, :V - stride], out=out[:, axis, :V - stride])
            torch.sub(v.narrow(d, 0, 1).index_select(1, self.b.next[axis]), v.narrow(d, s - 1, 1),
                      out=o[:, axis].narrow(d, s - 1, 1))
        return out.view(L, -1).index_fill_(1, self.border, 0).view(L, 3, V)

    def apply(self, x, out=None):
        return self.differences(x, out).view(x.shape[0], 3, *self.shape).mul_(self.b.mask).view(x.shape[0], 3, -1)

    def adjoint(self, w, out=None, plus=None):
        """plus + G^T w for w (L, 3, V) that is 0 on the cells that are no element."""
        L, s = w.shape[0], self.b.size
        out = torch.empty(L, w.shape[2], device=w.device, dtype=w.dtype) if out is None else out
        torch.neg(w[:, 0], out=out) if plus is None else torch.sub(plus, w[:, 0], out=out)
        out.sub_(w[:, 1]).sub_(w[:, 2])
        o, wv = out.view(L, *self.shape), w.view(L, 3, *self.shape)
        for axis in range(3):
            wa, d = wv[:, axis], axis + 2
            o.narrow(d, 1, s - 1).add_(wa.narrow(d, 0, s - 1))
            o.narrow(d, 0, 1).index_add_(1, self.b.next[axis], wa.narrow(d, s - 1, 1))
        border = w.reshape(L, -1).index_select(1, self.border)
        return out.index_add_(1, self.border_cells, border).index_add_(1, self.border_ahead, border, alpha=-1)


class _Operators:
    """grad, its adjoint and the jump map A on label-major fields: x (L, V), gradients (L, 3, E)."""

    def __init__(self, el: Elements, M: torch.Tensor):
        self.el, self.M = el, M
        self.L, self.P = M.shape
        if el.bricks is not None:
            self.stencil = _BrickGradient(el.bricks)
        else:
            self.stencil = _SparseGradient(el) if el.grid_shape is None else _GridGradient(el.grid_shape)
        # The iteration's differences: the bricks' cells that are no element left unmasked (no step there).
        self.stepped_grad = self.stencil.differences if el.bricks is not None else self.stencil.apply

    def grad(self, x, out=None):
        """``out``: an (L, 3, E) buffer the result may be written into."""
        return self.stencil.apply(x, out)

    def grad_adjoint(self, lam, weight=None, out=None, plus=None):
        """plus + G^T (weight * lam); ``weight`` None = unit volumes, ``plus`` None = 0."""
        return self.stencil.adjoint(lam if weight is None else lam * weight, out, plus)

    def residual_(self, r, y):
        """r -= A y, in place."""
        r.view(self.L, -1).addmm_(self.M, y.reshape(self.P, -1), alpha=-1)
        return r

    def jumps_adjoint(self, lam, out=None):
        """A^T lambda = lambda^j - lambda^i per pair: (L, 3, E) -> (P, 3, E), into ``out`` when given."""
        out = torch.empty(self.P, *lam.shape[1:], device=lam.device, dtype=lam.dtype) if out is None else out
        torch.mm(self.M.T, lam.reshape(self.L, -1), out=out.view(self.P, -1))
        return out

    def dual_step(self, y, lam, t, out=None):
        """y + t A^T lambda, into ``out`` when given."""
        out = torch.empty_like(y) if out is None else out
        torch.addmm(y.reshape(self.P, -1), self.M.T, lam.reshape(self.L, -1), alpha=t, out=out.view(self.P, -1))
        return out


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
    if el.bricks is not None:
        # The brick cells that are no element hold no jumps and duals: 0 from the start and, with no
        # step, kept 0 (:class:`_BrickGradient`).
        live = ops.stencil.elements.to(sigma.dtype)
        sigma, y, lam = sigma * live, y * live, lam * live
    tau_acc = torch.zeros(V, device=dev)
    tau_acc.index_add_(0, el.idx.reshape(-1), (el.vol[:, None] * el.g.abs().sum(2)).reshape(-1))
    tau = 1.0 / tau_acc.clamp_min(1e-12)
    if el.fixed is not None:      # Dirichlet: no step, and the projection keeps the fixed vertices' x
        tau.masked_fill_(el.fixed, 0)
    tau_y = 0.5
    # Unit volumes (the grid) weigh nothing: lambda enters the adjoint as it is.
    weight = None if bool((el.vol == 1).all()) else el.vol
    vol = el.vol
    x_bar, y_bar = x.clone(), y.clone()
    # Every iteration writes into these buffers (fresh large tensors cost page faults on CPU).
    x_new, y_new = torch.empty_like(x), torch.empty_like(y)
    r, a = torch.empty_like(lam), torch.empty_like(x)
    history = []
    gap, energy = float("inf"), float("inf")
    it = 0
    while it < max_iterations:
        lam.addcmul_(sigma, ops.residual_(ops.stepped_grad(x_bar, out=r), y_bar))
        v = ops.grad_adjoint(lam, weight, out=a, plus=rho_t)
        x_new = project_simplex(torch.addcmul(x, tau, v, value=-1, out=x_new), out=x_new, keep=el.fixed)
        shapes.prox_(ops.dual_step(y, lam, tau_y, out=y_new), tau_y)
        torch.lerp(x, x_new, 2.0, out=x_bar)
        torch.lerp(y, y_new, 2.0, out=y_bar)
        x, x_new = x_new, x
        y, y_new = y_new, y
        it += 1
        if it % check_every == 0 or it == max_iterations:
            energy, dual = (b + el.fixed_energy for b in _bounds(ops, rho_t, shapes, x, y, lam, vol, (r, y_new, a),
                                                                 el.fixed))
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


def _bounds(ops, rho, shapes, x, y, lam, vol, scratch=(None, None, None), fixed=None):
    """A feasible primal energy and a dual lower bound (``scratch``: free (L, 3, E), (P, 3, E) and
    (L, V) buffers, or None; ``fixed``: vertices whose x is given, where the bound takes x's value
    instead of the minimum over the simplex).

    Primal: y is corrected by the least-norm fix A^T r / L of the residual r = grad x - A y (A A^T
    is the complete-graph Laplacian and r sums to zero over labels), so (x, y') is feasible.
    Dual: lambda is scaled per element into the Wulff constraints (they contain 0), which makes
    sum_v min_l (rho + G* lambda)_v a valid lower bound.
    """
    r_buf, y_buf, v_buf = scratch
    r = ops.residual_(ops.grad(x, out=r_buf), y)
    y_feasible = ops.dual_step(y, r, 1.0 / ops.L, out=y_buf)
    energy = (rho * x).sum() + (vol * shapes.support(y_feasible)).sum()
    scale = shapes.gauge(ops.jumps_adjoint(lam, out=y_buf)).clamp_min_(1.0).reciprocal_()
    v = ops.grad_adjoint(lam, vol * scale, out=v_buf, plus=rho)
    lower = v.amin(0)
    if fixed is not None:
        lower = torch.where(fixed, (v * x).sum(0), lower)
    dual = lower.sum()
    return float(energy), float(dual)
