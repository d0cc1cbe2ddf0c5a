"""Regular voxel grid (§4a): forward-difference elements for the shared solver, and extraction.

Unknowns live at voxel centres; voxel s is also the element whose stencil is (s, s+e_x, s+e_y,
s+e_z) with g = (-1,-1,-1), e_x, e_y, e_z (normalised units, cell size 1). At the upper border the
missing difference is dropped (Neumann). The elements carry the grid's shape, so the solver
applies that stencil by slicing. A solve is warm-started from the same problem on cells twice as
large (:func:`coarse_costs`, :func:`prolong_state`). A narrow band (:func:`band_elements`) is laid
out in small bricks of cells (:func:`brick_elements`) so that it too is sliced, not a sparse
product. Extraction Kuhn-splits the cubes between voxel centres (padded by one free layer so the
surface closes) and runs the shared marching tetrahedra.
"""
from __future__ import annotations

from itertools import permutations
from typing import Tuple

import numpy as np
import torch

from .extraction import marching_tetrahedra
from .solver import Bricks, Elements, SolverState


def grid_elements(shape, device) -> Elements:
    nx, ny, nz = shape
    ids = torch.arange(nx * ny * nz, device=device).reshape(nx, ny, nz)
    idx = ids.reshape(-1, 1).repeat(1, 4)
    g = torch.zeros(nx * ny * nz, 4, 3, device=device)
    for axis in range(3):
        has = torch.ones(shape, dtype=torch.bool, device=device)
        has.narrow(axis, shape[axis] - 1, 1).fill_(False)
        nb = torch.roll(ids, -1, dims=axis)
        idx[:, axis + 1] = torch.where(has, nb, ids).reshape(-1)
        hasf = has.reshape(-1).float()
        g[:, 0, axis] = -hasf
        g[:, axis + 1, axis] = hasf
    vol = torch.ones(nx * ny * nz, device=device)
    return Elements(idx, g, vol, nx * ny * nz, grid_shape=(nx, ny, nz))


def coarse_shape(shape):
    """The grid of cells twice as large that covers ``shape`` (odd sizes rounded up)."""
    return tuple(-(-int(n) // 2) for n in shape)


def coarse_costs(rho: np.ndarray, shape) -> np.ndarray:
    """Data (V, L) of the grid of cells twice as large: the 8 children's costs summed (a missing child
    adds 0), / 4 because a coarse unit face stands for 4 fine faces, so data and surface cost keep
    the fine problem's balance."""
    coarse, L = coarse_shape(shape), rho.shape[1]
    full = np.zeros((2 * coarse[0], 2 * coarse[1], 2 * coarse[2], L), np.float32)
    full[:shape[0], :shape[1], :shape[2]] = rho.reshape(*shape, L)
    return full.reshape(coarse[0], 2, coarse[1], 2, coarse[2], 2, L).sum((1, 3, 5)).reshape(-1, L) / 4


def parent_cells(shape, cells: torch.Tensor) -> torch.Tensor:
    """The flat ids on :func:`coarse_shape` (shape) of the cells twice as large that hold ``cells`` (flat ids)."""
    coarse = coarse_shape(shape)
    i, j, k = _unravel(cells, shape)
    return ((i // 2) * coarse[1] + j // 2) * coarse[2] + k // 2


def _unravel(cells: torch.Tensor, shape):
    return cells // (shape[1] * shape[2]), (cells // shape[2]) % shape[1], cells % shape[2]


def _marked(ids: torch.Tensor, n: int) -> torch.Tensor:
    """The distinct ids in [0, n), sorted: marked on a lattice of n flags (torch.unique sorts them, several
    times slower for millions)."""
    mark = torch.zeros(n, dtype=torch.bool, device=ids.device)
    mark[ids] = True
    return torch.nonzero(mark)[:, 0]


def prolong_state(state: SolverState, shape, vertices=None, elements=None) -> SolverState:
    """A solver state on ``shape`` from one on :func:`coarse_shape` (shape): x and lambda copied to
    the 8 children; the jumps y kept on the children whose forward difference crosses a block face
    (where the copied x jumps), 0 inside the blocks. ``vertices`` / ``elements``: flat cell ids to
    give x / (y, lambda) at (None = every cell)."""
    dev = state.x.device
    every = torch.arange(int(np.prod(shape)), device=dev)
    vertices = every if vertices is None else vertices
    elements = every if elements is None else elements
    x = state.x[parent_cells(shape, vertices)]
    at = parent_cells(shape, elements)
    # gathered along the last axis of a 2-D view: 2x faster than indexing the 3-D field
    gather = lambda f: f.reshape(-1, f.shape[2]).index_select(1, at).view(*f.shape[:2], -1)
    crossing = torch.stack([c % 2 == 1 for c in _unravel(elements, shape)]).to(state.y.dtype)
    return SolverState(x, gather(state.y).mul_(crossing), gather(state.lam))


def _band_stencil(shape, free: torch.Tensor):
    """The cells whose forward differences touch the ``free`` cells (the free cells and their -x, -y,
    -z neighbours), their (cells, 4) stencils and which of the 3 differences each has."""
    strides = (shape[1] * shape[2], shape[2], 1)
    ijk = _unravel(free, shape)
    cells = _marked(torch.cat([free, *(free[ijk[a] > 0] - strides[a] for a in range(3))]), int(np.prod(shape)))
    cijk = _unravel(cells, shape)
    has = [cijk[axis] < shape[axis] - 1 for axis in range(3)]
    stencil = torch.stack([cells] + [torch.where(has[a], cells + strides[a], cells) for a in range(3)], 1)
    return cells, stencil, has


def band_elements(shape, free: torch.Tensor) -> Tuple[Elements, torch.Tensor, torch.Tensor]:
    """The grid's elements that touch the ``free`` cells (flat ids), as a sparse stencil: their
    vertices renumbered compactly, the cells outside ``free`` marked fixed. Elements on fixed cells
    alone are left out: their x is given, so their jumps add a constant. Returns the elements,
    their vertices' and their own flat cell ids."""
    dev = free.device
    cells, stencil, has = _band_stencil(shape, free)
    g = torch.zeros(len(cells), 4, 3, device=dev)
    for axis in range(3):
        g[:, 0, axis] = -has[axis].float()
        g[:, axis + 1, axis] = has[axis].float()
    vertices, idx = torch.unique(stencil, return_inverse=True)
    fixed = torch.ones(len(vertices), dtype=torch.bool, device=dev)
    fixed[torch.searchsorted(vertices, free)] = False
    el = Elements(idx, g, torch.ones(len(cells), device=dev), len(vertices), fixed=fixed)
    return el, vertices, cells


def brick_elements(shape, free: torch.Tensor, size: int = 4) -> Tuple[Elements, torch.Tensor, torch.Tensor]:
    """The elements of :func:`band_elements` laid out in the bricks of ``size``^3 cells that hold its vertices, so the
    solver applies its stencil by slicing: every brick cell is a vertex and an element, the cells
    that are not the band's elements masked out (their jumps and duals start and stay 0), those
    that are not its free vertices fixed. Returns the elements, the flat cell id of every brick
    cell (clamped into the lattice; ``el.fixed`` marks those outside the band) and the brick cells
    that are the band's elements, in the band's element order."""
    dev, n = free.device, int(np.prod(shape))
    cells, stencil, _ = _band_stencil(shape, free)
    vertices = _marked(stencil.reshape(-1), n)
    counts = tuple(-(-int(m) // size) for m in shape)
    bijk = torch.stack(_unravel(vertices, shape), 1) // size
    bricks = _marked((bijk[:, 0] * counts[1] + bijk[:, 1]) * counts[2] + bijk[:, 2], int(np.prod(counts)))
    brick_of = torch.full((int(np.prod(counts)),), -1, dtype=torch.long, device=dev)
    brick_of[bricks] = torch.arange(len(bricks), device=dev)
    origin = torch.stack(_unravel(bricks, counts), 1) * size                    # (B, 3)
    local = torch.stack(torch.meshgrid(*(torch.arange(size, device=dev),) * 3, indexing="ij"), -1).reshape(-1, 3)
    ijk = (origin[:, None, :] + local[None]).reshape(-1, 3)                     # (B s^3, 3)
    extent = torch.tensor(shape, device=dev)
    inside = (ijk < extent).all(1)
    ijk_c = torch.minimum(ijk, extent - 1)
    gid = (ijk_c[:, 0] * shape[1] + ijk_c[:, 1]) * shape[2] + ijk_c[:, 2]
    is_free = torch.zeros(n, dtype=torch.bool, device=dev)
    is_free[free] = True
    is_element = torch.zeros(n, dtype=torch.bool, device=dev)
    is_element[cells] = True
    element = inside & is_element[gid]
    E, s3 = len(ijk), size ** 3
    own = torch.arange(E, device=dev)
    brick, within = own // s3, own % s3
    cb = origin // size
    stencil, nexts, masks = [own], [], []
    g = torch.zeros(E, 4, 3, device=dev)
    for axis in range(3):
        ahead = cb.clone()
        ahead[:, axis] += 1
        there = ahead[:, axis] < counts[axis]
        ahead[:, axis].clamp_(max=counts[axis] - 1)
        nb = torch.where(there, brick_of[(ahead[:, 0] * counts[1] + ahead[:, 1]) * counts[2] + ahead[:, 2]], -1)
        has = element & (ijk[:, axis] < shape[axis] - 1)
        stride = size ** (2 - axis)
        last = local[:, axis].repeat(len(bricks)) == size - 1
        assert bool((nb[brick[has & last]] >= 0).all()), "a band vertex outside the bricks"
        # a brick with no next brick is its own: its last layer's differences are masked, and the adjoint's
        # border terms (solver._BrickGradient) go back out of the brick they went into
        nexts.append(torch.where(nb >= 0, nb, torch.arange(len(bricks), device=dev)))
        masks.append(has.float())
        ahead_id = torch.where(last, nexts[-1][brick] * s3 + within - (size - 1) * stride, own + stride)
        stencil.append(torch.where(has, ahead_id, own))
        g[:, 0, axis] = -has.float()
        g[:, axis + 1, axis] = has.float()
    fixed = ~(inside & is_free[gid])
    layout = Bricks(size, torch.stack(nexts), torch.stack(masks).reshape(3, len(bricks), size, size, size))
    el = Elements(torch.stack(stencil, 1), g, torch.ones(E, device=dev), E, fixed=fixed, bricks=layout)
    position = torch.full((n,), -1, dtype=torch.long, device=dev)
    position[gid[element]] = own[element]
    return el, gid, position[cells]


def prolong_to_bricks(state: SolverState, shape, gid: torch.Tensor, at: torch.Tensor) -> SolverState:
    """:func:`prolong_state` onto the brick cells of :func:`brick_elements` (``gid``, ``at`` as it
    returns them): x at every brick cell, the jumps and duals at the band's elements, 0 elsewhere."""
    part = prolong_state(state, shape, gid, gid)
    element = torch.zeros(len(gid), device=gid.device, dtype=part.y.dtype)
    element[at] = 1
    return SolverState(part.x, part.y.mul_(element), part.lam.mul_(element))


def _kuhn_offsets():
    """The 6 Kuhn tetrahedra of the unit cube as corner offsets (6, 4, 3)."""
    out = []
    for perm in permutations(range(3)):
        corner = np.zeros(3, np.int64)
        tet = [corner.copy()]
        for axis in perm:
            corner[axis] = 1
            tet.append(corner.copy())
        out.append(tet)
    return np.array(out)


_KUHN = _kuhn_offsets()


def extract_grid(x: np.ndarray, shape, class_names, h: float, origin: np.ndarray, sdf: np.ndarray):
    """Interface mesh of a grid solution x (V, L) whose voxel centres are origin + (i + 1/2) h, and its
    faces' class shares (see :func:`marching_tetrahedra`); ``sdf`` (V,) places the interface inside
    the cells (NaN = unobserved)."""
    L = x.shape[1]
    vol = x.reshape(*shape, L)
    padded = np.zeros((shape[0] + 2, shape[1] + 2, shape[2] + 2, L), np.float32)
    padded[..., 0] = 1.0
    padded[1:-1, 1:-1, 1:-1] = vol
    occ = 1.0 - padded[..., 0]
    padded_sdf = np.full(padded.shape[:3], np.nan)
    padded_sdf[1:-1, 1:-1, 1:-1] = sdf.reshape(shape)
    inside = occ > 0.5
    ps = padded.shape[:3]
    corners = np.stack([inside[i:ps[0] - 1 + i, j:ps[1] - 1 + j, k:ps[2] - 1 + k]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)], -1)
    mixed = np.argwhere(corners.any(-1) & ~corners.all(-1))          # cube origins (M, 3)
    pts = mixed[:, None, None, :] + _KUHN[None]                       # (M, 6, 4, 3)
    flat = np.ravel_multi_index(pts.reshape(-1, 3).T, ps).reshape(-1, 4)
    used, tets = np.unique(flat, return_inverse=True)
    tets = tets.reshape(-1, 4)
    coords = np.stack(np.unravel_index(used, ps), -1).astype(np.float64)
    flat_occ = occ.reshape(-1)[used]
    scores = padded.reshape(-1, L)[used, 1:]
    return marching_tetrahedra(coords, tets, flat_occ, scores, class_names, scale=h,
                               offset=origin - 0.5 * h, sdf=padded_sdf.reshape(-1)[used])
