"""Tiles of one lattice: the split into equal cores with an overlap, one tile's surface, and the weld.

Every tile is solved on the job's lattice (domain.Lattice) over its core widened by an overlap and
keeps only its core. A tile owns the marching cubes (between cell centres) whose lower corner lies
in its core, and the centres beyond its core that those cubes reach come from the neighbour that
owns them. So an edge point on a lattice plane two tiles share is computed from the same numbers,
in the same global lattice coordinates, on both sides, and the weld merges the two copies by their
lattice edge (its two end cells' global ids), as the untiled extraction merges the points of one
edge; no cube (so no face) belongs to two tiles. The domain's outer border
is padded by one free layer, as the untiled extraction (grid.extract_grid) pads it, so the welded
surface is closed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import numpy as np

from ..errors import InputError
from ..types import SemanticMesh

# A tile's own core and the neighbours whose core centres its cubes reach: +x, +y and the diagonal.
NEIGHBOURS = ((0, 0), (1, 0), (0, 1), (1, 1))
MAX_TILES = 64


@dataclass(frozen=True)
class Tile:
    """Tile ``index`` (i, j) of a split: its ``core`` and ``solved`` cell ranges [lo, hi) in x and y of the
    job's lattice (every tile spans the lattice's whole height)."""
    index: Tuple[int, int]
    core: Tuple[Tuple[int, int], Tuple[int, int]]
    solved: Tuple[Tuple[int, int], Tuple[int, int]]

    @property
    def name(self) -> str:
        return f"tile ({self.index[0]}, {self.index[1]})"

    def crop(self) -> Tuple[slice, slice]:
        """The core's cells within the solved block."""
        return tuple(slice(c[0] - s[0], c[1] - s[0]) for c, s in zip(self.core, self.solved))


def split(size: Sequence[int], counts: Tuple[int, int], overlap: int) -> List[Tile]:
    """``counts`` (N, M) tiles over a lattice of ``size`` cells, their cores as equal as whole cells allow
    (they differ by one cell at most, so the lattice stays the untiled job's), each solved over its
    core widened by ``overlap`` cells, clipped to the lattice."""
    nx, ny = int(size[0]), int(size[1])
    (n, m), k = counts, int(overlap)
    if n > nx or m > ny:
        raise ValueError(f"a lattice of {nx} x {ny} cells has too few cells for {n} x {m} tiles")
    cuts_x = np.linspace(0, nx, n + 1).round().astype(int)
    cuts_y = np.linspace(0, ny, m + 1).round().astype(int)
    tiles = []
    for i in range(n):
        for j in range(m):
            core = ((int(cuts_x[i]), int(cuts_x[i + 1])), (int(cuts_y[j]), int(cuts_y[j + 1])))
            solved = tuple((max(0, lo - k), min(total, hi + k)) for (lo, hi), total in zip(core, (nx, ny)))
            tiles.append(Tile((i, j), core, solved))
    return tiles


def neighbours(tiles: Sequence[Tile]):
    """needs(tile): the indices of the tile's own and :data:`NEIGHBOURS` cores its surface takes (None
    beyond the split)."""
    indices = {t.index for t in tiles}

    def needs(tile):
        i, j = tile.index
        return [(i + di, j + dj) if (i + di, j + dj) in indices else None for di, dj in NEIGHBOURS]
    return needs


def parse_tiles(value) -> object:
    """'auto', or (N, M) from 'NxM' / a pair of positive whole numbers."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text == "auto":
            return "auto"
        parts = text.split("x")
        if len(parts) == 2 and all(p.strip().isdigit() for p in parts):
            value = tuple(int(p) for p in parts)
    if (isinstance(value, (tuple, list)) and len(value) == 2 and all(isinstance(v, int) for v in value)
            and all(1 <= v <= MAX_TILES for v in value)):
        return tuple(value)
    raise InputError(f"tiles must be 'auto' or NxM with N, M from 1 to {MAX_TILES} (e.g. 2x2), got {value!r}")


def _owned_cubes(core: Tuple[int, int], cells: int) -> Tuple[int, int]:
    """The cube range [a, b) a core [lo, hi) owns along one axis, in padded coordinates (padded index =
    centre index + 1): the first tile also owns the cube from the padding, the last one the cube into it."""
    lo, hi = core
    return (0 if lo == 0 else lo + 1), (hi + 1 + (hi == cells))


def tile_surface(tile: Tile, size: Sequence[int], blocks: Sequence[Tuple[Tuple[int, int], np.ndarray, np.ndarray]],
                 class_names, h: float, origin: np.ndarray):
    """The surface of the cubes ``tile`` owns, in the lattice's frame, its faces' class shares (see
    extraction.marching_tetrahedra) and its vertices' lattice edges as keys (for :func:`weld`).

    ``blocks``: the cores of the tile and of its :data:`NEIGHBOURS` within the lattice, each as (its
    lower cell (x, y), solution x (cx, cy, nz, L), mean band distance (cx, cy, nz), NaN =
    unobserved), the tile's own first. ``origin``: the lower corner of the lattice's cell (0, 0, 0)."""
    from .extraction import _EDGES, marching_tetrahedra
    from .grid import _KUHN

    nx, ny, nz = (int(s) for s in size)
    L = blocks[0][1].shape[-1]
    ax, bx = _owned_cubes(tile.core[0], nx)
    ay, by = _owned_cubes(tile.core[1], ny)
    shape = (bx - ax + 1, by - ay + 1, nz + 2)             # the centres those cubes reach, padded
    field = np.zeros((*shape, L), np.float32)
    field[..., 0] = 1.0
    sdf = np.full(shape, np.nan)
    for corner, x, d in blocks:
        lo = (corner[0] + 1, corner[1] + 1)                 # the block's padded corner
        src, dst = [], []
        for axis, start, n_cells in ((0, ax, x.shape[0]), (1, ay, x.shape[1])):
            a = max(lo[axis], start)
            b = min(lo[axis] + n_cells, start + shape[axis])
            if b <= a:
                break
            src.append(slice(a - lo[axis], b - lo[axis]))
            dst.append(slice(a - start, b - start))
        else:
            field[dst[0], dst[1], 1:-1] = x[src[0], src[1]]
            sdf[dst[0], dst[1], 1:-1] = d[src[0], src[1]]
    occ = 1.0 - field[..., 0]
    inside = occ > 0.5
    corners = np.stack([inside[i:shape[0] - 1 + i, j:shape[1] - 1 + j, k:shape[2] - 1 + k]
                        for i in (0, 1) for j in (0, 1) for k in (0, 1)], -1)
    mixed = np.argwhere(corners.any(-1) & ~corners.all(-1))
    if len(mixed) == 0:
        return (SemanticMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), face_labels=np.zeros(0, np.int32),
                             class_names=class_names), np.zeros((0, L - 1)), np.zeros(0, np.int64))
    pts = mixed[:, None, None, :] + _KUHN[None]
    flat = np.ravel_multi_index(pts.reshape(-1, 3).T, shape).reshape(-1, 4)
    used, tets = np.unique(flat, return_inverse=True)
    tets = tets.reshape(-1, 4)
    # Global padded lattice coordinates, so both sides of a seam compute its points from equal numbers.
    cells = np.stack(np.unravel_index(used, shape), -1) + [ax, ay, 0]
    flat_occ = occ.reshape(-1)[used]
    mesh, shares = marching_tetrahedra(cells.astype(np.float64), tets, flat_occ, field.reshape(-1, L)[used, 1:],
                                       class_names, scale=h, offset=origin - 0.5 * h, sdf=sdf.reshape(-1)[used])
    # marching_tetrahedra makes one point per tet edge whose ends differ (inside / outside), in the order
    # of (lower, higher) end: the same edges here, keyed by their ends' global ids.
    ends = tets[:, _EDGES]
    lo, hi = ends.min(2), ends.max(2)
    crossing = (flat_occ[lo] > 0.5) != (flat_occ[hi] > 0.5)
    edges = np.unique(lo[crossing] * np.int64(len(used)) + hi[crossing])
    gid = np.ravel_multi_index(cells.T, (nx + 2, ny + 2, nz + 2)).astype(np.int64)
    keys = gid[edges // len(used)] * np.int64((nx + 2) * (ny + 2) * (nz + 2)) + gid[edges % len(used)]
    if len(keys) != len(mesh.vertices):
        raise RuntimeError(f"{tile.name}: {len(keys)} crossing edges but {len(mesh.vertices)} surface points")
    return mesh, shares, keys


def weld(pieces: Sequence[Tuple[SemanticMesh, np.ndarray, np.ndarray]], class_names):
    """One mesh (and its faces' shares) from the tiles' surfaces, their shares and their vertices' keys:
    vertices of one key are one vertex (the first tile's copy), ordered by key."""
    pieces = [p for p in pieces if len(p[0].faces)]
    if not pieces:
        return (SemanticMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), face_labels=np.zeros(0, np.int32),
                             class_names=class_names), np.zeros((0, len(class_names) - 1)))
    offsets = np.cumsum([0] + [len(m.vertices) for m, _, _ in pieces[:-1]])
    keys = np.concatenate([k for _, _, k in pieces])
    unique, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    vertices = np.concatenate([m.vertices for m, _, _ in pieces])[first]
    faces = inverse.reshape(-1)[np.concatenate([m.faces + o for (m, _, _), o in zip(pieces, offsets)])]
    labels = np.concatenate([m.face_labels for m, _, _ in pieces])
    return (SemanticMesh(vertices, faces, face_labels=labels, class_names=class_names),
            np.concatenate([s for _, s, _ in pieces]))
