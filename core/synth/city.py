"""A seeded procedural city block (terrain, buildings with flat/gabled/hipped roofs, trees) and
aerial cameras around it: the labelled scene that tests, the demo and the fusion benchmark use.

Every object is a closed, outward-oriented triangle mesh with one urban class. Buildings, roofs,
trunks and crowns are convex solids, so their surfaces come from ``scipy.spatial.ConvexHull`` of a
few corner points; only the terrain slab (a height field, not convex) is triangulated by hand.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, NamedTuple, Sequence, Tuple

import numpy as np
from scipy.spatial import ConvexHull

from ..classes import URBAN_CLASS_NAMES
from ..errors import InputError
from ..types import Camera, SemanticMesh, TriMesh, look_at

ROOF_SHAPES = ("flat", "gabled", "hipped")


@dataclass(frozen=True)
class CitySize:
    """Layout of one city size: a grid of lots separated by streets."""
    lots: Tuple[int, int]
    lot_size: float        # metres
    street_width: float
    max_height: float      # tallest eave
    recommended_views: int


CITY_SIZES = {
    "SMALL": CitySize(lots=(2, 2), lot_size=10.0, street_width=5.0, max_height=9.0, recommended_views=4),
    "MEDIUM": CitySize(lots=(3, 3), lot_size=12.0, street_width=6.0, max_height=15.0, recommended_views=20),
    "LARGE": CitySize(lots=(6, 5), lot_size=12.0, street_width=7.0, max_height=24.0, recommended_views=60),
}

_STREET_TREE_OFFSET = 2.0  # street trees stand this far outside the outer lots, metres
_TERRAIN_MARGIN = 0.3      # terrain beyond the outer lots, as a fraction of the block's larger side
_GROUND_THICKNESS = 1.0
_TERRAIN_RELIEF = 0.25    # peak height of the terrain undulation, metres
_FOUNDATION = 0.5         # walls start this far below the terrain so no gap shows on slopes


class CityObject(NamedTuple):
    name: str
    mesh: TriMesh
    class_name: str


@dataclass
class City:
    """The generated block: objects, the bounds of all of them, and the bounds of what cameras should
    frame (everything but the outer terrain, which only fills the images' edges)."""
    objects: List[CityObject]
    bounds: np.ndarray          # (2, 3): min and max corner
    focus_bounds: np.ndarray    # (2, 3)
    size: CitySize

    @property
    def center(self) -> np.ndarray:
        return self.bounds.mean(axis=0)

    def as_semantic_mesh(self) -> SemanticMesh:
        """All objects in one mesh whose face labels index :data:`URBAN_CLASS_NAMES`."""
        vertices, faces, labels, offset = [], [], [], 0
        for obj in self.objects:
            vertices.append(obj.mesh.vertices)
            faces.append(obj.mesh.faces + offset)
            labels.append(np.full(len(obj.mesh.faces), URBAN_CLASS_NAMES.index(obj.class_name), np.int32))
            offset += len(obj.mesh.vertices)
        return SemanticMesh(np.concatenate(vertices), np.concatenate(faces), face_labels=np.concatenate(labels),
                            class_names=URBAN_CLASS_NAMES)


# -- solids -----------------------------------------------------------------------------------------
def convex_solid(points: np.ndarray) -> TriMesh:
    """The closed, outward-oriented hull of ``points`` (every point must be a hull vertex)."""
    points = np.asarray(points, np.float64)
    hull = ConvexHull(points)
    faces = hull.simplices.copy()
    v = points[faces]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    inward = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    faces[inward] = faces[inward][:, ::-1]
    used = np.unique(faces)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return TriMesh(points[used], remap[faces])


def _footprint(center, length, depth, angle) -> np.ndarray:
    """(4, 2) corners of a rotated rectangle, counter-clockwise; the first edge runs along ``length``."""
    local = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64) * [length / 2, depth / 2]
    c, s = np.cos(angle), np.sin(angle)
    return local @ np.array([[c, s], [-s, c]]) + center


def _extrude(corners2d, z0, z1) -> np.ndarray:
    return np.vstack([np.column_stack([corners2d, np.full(len(corners2d), z)]) for z in (z0, z1)])


def roof_points(shape: str, center, length, depth, angle, eave, rise) -> np.ndarray:
    """Corner points of a roof solid on a ``length`` x ``depth`` footprint (ridge along ``length``)."""
    base = _footprint(center, length, depth, angle)
    if shape == "flat":
        return _extrude(base, eave, eave + rise)
    axis = np.array([np.cos(angle), np.sin(angle)])
    if shape == "gabled":
        half = length / 2
    elif shape == "hipped":
        # The ridge stops short of the ends; keep it a real edge even on square footprints.
        half = max((length - depth) / 2, 0.15 * length)
    else:
        raise InputError(f"roof shape must be one of {', '.join(ROOF_SHAPES)}, got '{shape}'")
    ridge = np.array([center - half * axis, center + half * axis])
    return np.vstack([np.column_stack([base, np.full(4, eave)]), np.column_stack([ridge, np.full(2, eave + rise)])])


def _icosphere() -> np.ndarray:
    """Vertices of a once-subdivided icosahedron on the unit sphere (42 points)."""
    t = (1 + 5 ** 0.5) / 2
    v = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], np.float64)
    faces = ConvexHull(v).simplices
    mids = {tuple(sorted((a, b))) for f in faces for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))}
    v = np.vstack([v] + [(v[a] + v[b])[None] / 2 for a, b in sorted(mids)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


_SPHERE = _icosphere()


def tree_mesh(base, trunk_height, trunk_radius, crown_radius, crown_height) -> TriMesh:
    """A trunk (octagonal prism) and an ellipsoidal crown resting on it: two closed parts, one mesh."""
    ring = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    circle = np.column_stack([np.cos(ring), np.sin(ring)]) * trunk_radius + base[:2]
    trunk = convex_solid(_extrude(circle, base[2] - _FOUNDATION, base[2] + trunk_height + 0.3 * crown_height))
    centre = np.array([base[0], base[1], base[2] + trunk_height + crown_height / 2])
    crown = convex_solid(centre + _SPHERE * [crown_radius, crown_radius, crown_height / 2])
    return TriMesh(np.vstack([trunk.vertices, crown.vertices]),
                   np.vstack([trunk.faces, crown.faces + len(trunk.vertices)]))


# -- terrain ----------------------------------------------------------------------------------------
def terrain_height(xy: np.ndarray, extent: Sequence[float], phases: np.ndarray) -> np.ndarray:
    """A smooth, low undulation (a few long sine waves) so the ground is a terrain, not a plane."""
    x, y = xy[..., 0] / extent[0], xy[..., 1] / extent[1]
    return _TERRAIN_RELIEF * 0.5 * (np.sin(2 * np.pi * x + phases[0]) * np.cos(np.pi * y + phases[1])
                                    + np.sin(np.pi * (x + y) + phases[2]))


def terrain_mesh(lo, hi, resolution, phases) -> TriMesh:
    """A closed slab: height-field top, flat bottom, vertical sides (hand-made: it is not convex)."""
    n = resolution
    xs, ys = np.linspace(lo[0], hi[0], n + 1), np.linspace(lo[1], hi[1], n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([gx, gy], -1)
    top_z = terrain_height(xy, np.subtract(hi, lo), phases)
    top = np.column_stack([xy.reshape(-1, 2), top_z.reshape(-1)])
    bottom = np.column_stack([xy.reshape(-1, 2), np.full(top_z.size, top_z.min() - _GROUND_THICKNESS)])
    vertices = np.vstack([top, bottom])
    index = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]  # CCW seen from +z
    top_faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    bottom_faces = top_faces[:, ::-1] + (n + 1) ** 2
    # Boundary loop, counter-clockwise seen from +z; each boundary edge becomes an outward quad.
    loop = np.concatenate([index[:, 0], index[-1, 1:], index[-2::-1, -1], index[0, -2:0:-1]])
    p, q = loop, np.roll(loop, -1)
    pb, qb = p + (n + 1) ** 2, q + (n + 1) ** 2
    side_faces = np.concatenate([np.stack([p, pb, qb], -1), np.stack([p, qb, q], -1)])
    return TriMesh(vertices, np.concatenate([top_faces, bottom_faces, side_faces]))


# -- the block --------------------------------------------------------------------------------------
def generate_city(seed: int = 0, size: str = "SMALL") -> City:
    """A city block of ``size`` (see :data:`CITY_SIZES`); the same seed gives the same block."""
    if size not in CITY_SIZES:
        raise InputError(f"city size must be one of {', '.join(CITY_SIZES)}, got '{size}'")
    spec = CITY_SIZES[size]
    rng = np.random.default_rng(seed)
    nx, ny = spec.lots
    pitch = spec.lot_size + spec.street_width
    block = np.array([nx * pitch - spec.street_width, ny * pitch - spec.street_width])
    margin = max(_TERRAIN_MARGIN * block.max(), 2 * _STREET_TREE_OFFSET)
    lo, hi = -block / 2 - margin, block / 2 + margin
    phases = rng.uniform(0, 2 * np.pi, 3)

    objects = [CityObject("ground", terrain_mesh(lo, hi, 4 * max(nx, ny), phases), "ground")]
    n_lots = nx * ny
    parks = set(rng.choice(n_lots, size=max(1, n_lots // 4), replace=False).tolist())
    roof_cycle = list(rng.permutation(ROOF_SHAPES))
    n_buildings = n_trees = 0
    for lot in range(n_lots):
        i, j = divmod(lot, ny)
        lot_center = -block / 2 + spec.lot_size / 2 + np.array([i, j]) * pitch
        if lot in parks:
            for _ in range(int(rng.integers(2, 4))):
                objects.append(_random_tree(rng, lot_center, spec.lot_size, phases, lo, hi, n_trees))
                n_trees += 1
            continue
        shape = roof_cycle[n_buildings % len(roof_cycle)]
        objects.extend(_random_building(rng, lot_center, spec, shape, phases, lo, hi, n_buildings))
        n_buildings += 1
    for _ in range(nx + ny):  # street trees along the outer edge of the block
        side = rng.integers(4)
        t = rng.uniform(-0.45, 0.45)
        edge = block / 2 + _STREET_TREE_OFFSET
        pos = [np.array([t * block[0], -edge[1]]), np.array([edge[0], t * block[1]]),
               np.array([t * block[0], edge[1]]), np.array([-edge[0], t * block[1]])][side]
        objects.append(_random_tree(rng, pos, 0.0, phases, lo, hi, n_trees))
        n_trees += 1

    everything = np.vstack([o.mesh.vertices for o in objects])
    above_ground = np.vstack([o.mesh.vertices for o in objects[1:]])
    bounds = np.stack([everything.min(0), everything.max(0)]).astype(np.float64)
    focus = np.stack([above_ground.min(0), above_ground.max(0)]).astype(np.float64)
    focus[0, 2] = objects[0].mesh.vertices[:, 2].min() + _GROUND_THICKNESS  # lowest street level, not foundations
    return City(objects, bounds, focus, spec)


def _ground_z(xy, phases, lo, hi) -> float:
    return float(terrain_height(np.asarray(xy, np.float64), np.subtract(hi, lo), phases))


def _random_building(rng, lot_center, spec: CitySize, shape, phases, lo, hi, index):
    length = rng.uniform(0.55, 0.85) * spec.lot_size
    depth = rng.uniform(0.45, 0.75) * spec.lot_size
    angle = rng.uniform(-0.3, 0.3)
    center = lot_center + rng.uniform(-0.08, 0.08, 2) * spec.lot_size
    z = _ground_z(center, phases, lo, hi)
    eave = z + rng.uniform(0.35, 1.0) * spec.max_height
    walls = convex_solid(_extrude(_footprint(center, length, depth, angle), z - _FOUNDATION, eave))
    rise = 0.4 if shape == "flat" else np.tan(rng.uniform(np.radians(25), np.radians(40))) * depth / 2
    roof = convex_solid(roof_points(shape, center, length, depth, angle, eave, rise))
    name = f"building_{index:02d}"
    return [CityObject(f"{name}_walls", walls, "building"), CityObject(f"{name}_roof_{shape}", roof, "roof")]


def _random_tree(rng, center, spread, phases, lo, hi, index) -> CityObject:
    xy = center + rng.uniform(-0.35, 0.35, 2) * spread
    crown = rng.uniform(1.2, 2.2)
    mesh = tree_mesh(np.array([xy[0], xy[1], _ground_z(xy, phases, lo, hi)]), trunk_height=rng.uniform(1.5, 3.0),
                     trunk_radius=rng.uniform(0.12, 0.25), crown_radius=crown, crown_height=crown * rng.uniform(1.2, 1.8))
    return CityObject(f"tree_{index:02d}", mesh, "vegetation")


# -- cameras ----------------------------------------------------------------------------------------
# Near-vertical views keep north up (world +z would give them an arbitrary roll).
_NADIR_UP = ((0.0, 1.0, 0.0), 0.95)


def _frames(K, width, height, pose, corners, margin) -> bool:
    """Whether the camera ``pose`` sees every corner, ``margin`` (a fraction of the image) inside the frame."""
    local = (corners - pose[:3, 3]) @ pose[:3, :3]  # camera coordinates
    if (local[:, 2] <= 0).any():
        return False
    uv = (local @ K.T)[:, :2] / local[:, 2:3]
    size = np.array([width, height])
    return bool((uv >= margin * size - 0.5).all() and (uv <= (1 - margin) * size - 0.5).all())


def _closest_framing(K, width, height, target, direction, corners, margin) -> np.ndarray:
    """The pose on the ray ``target + t * direction`` closest to the target that still frames every
    corner (bisection on t: a camera looking at the target frames more the farther it stands)."""
    def frames(t):
        pose = look_at(target + t * direction, target, fallback=_NADIR_UP)
        return _frames(K, width, height, pose, corners, margin)

    near, far = 0.0, 1.0
    while not frames(far):
        near, far = far, 2 * far
    for _ in range(30):
        mid = 0.5 * (near + far)
        near, far = (near, mid) if frames(mid) else (mid, far)
    return look_at(target + far * direction, target, fallback=_NADIR_UP)


def aerial_cameras(n_views: int, width: int, height: int, bounds, seed: int = 0,
                   horizontal_fov_deg: float = 60.0, margin: float = 0.03) -> List[Camera]:
    """Aerial photogrammetry-style views of the block: nadir shots plus oblique rings around it.

    About a fifth of the views look (nearly) straight down, the rest are obliques at two elevations
    with evenly spread, jittered headings; every camera aims near the block centre and stands as
    close as it can while the whole block (its bounding box) stays inside the frame, ``margin`` (a
    fraction of the image size) from the edges.
    """
    if n_views < 1:
        raise InputError(f"n_views must be at least 1, got {n_views}")
    bounds = np.asarray(bounds, np.float64).reshape(2, 3)
    rng = np.random.default_rng(seed)
    centre = bounds.mean(axis=0)
    extent = bounds[1] - bounds[0]
    corners = np.array([[x, y, z] for x in bounds[:, 0] for y in bounds[:, 1] for z in bounds[:, 2]])
    fx = 0.5 * width / np.tan(np.radians(horizontal_fov_deg) / 2)
    K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]])

    n_nadir = max(1, round(n_views / 5))
    n_oblique = n_views - n_nadir
    cameras = []
    for k in range(n_views):
        target = centre + np.append(rng.normal(0, 0.02, 2) * extent[:2], 0)
        if k < n_nadir:
            tilt = np.append(rng.normal(0, 0.03, 2), 1.0)  # a few degrees off vertical
            direction = tilt / np.linalg.norm(tilt)
        else:
            m = k - n_nadir
            elevation = np.radians(55 if m % 2 == 0 else 35) + rng.normal(0, np.radians(3))
            heading = 2 * np.pi * m / n_oblique + rng.normal(0, np.radians(5))
            direction = np.array([np.cos(elevation) * np.cos(heading), np.cos(elevation) * np.sin(heading),
                                  np.sin(elevation)])
        cameras.append(Camera(K, _closest_framing(K, width, height, target, direction, corners, margin),
                              width, height))
    return cameras


# -- districts --------------------------------------------------------------------------------------
def translated_city(city: City, offset) -> City:
    """``city`` moved by ``offset`` (x, y) metres."""
    shift = np.array([offset[0], offset[1], 0.0])
    objects = [CityObject(o.name, TriMesh(o.mesh.vertices + shift, o.mesh.faces), o.class_name) for o in city.objects]
    return City(objects, city.bounds + shift, city.focus_bounds + shift, city.size)


def generate_district(seed: int = 0, blocks: Tuple[int, int] = (4, 4), size: str = "MEDIUM") -> List[City]:
    """``blocks`` (nx, ny) city blocks of ``size`` side by side, their terrains edge to edge: block (i, j) is
    ``generate_city(seed + i * ny + j, size)`` moved by (i, j) terrain widths, so a district of 4 x 4
    blocks covers 16 times the area of one block. Object names carry their block."""
    nx, ny = (int(b) for b in blocks)
    if nx < 1 or ny < 1:
        raise InputError(f"a district needs at least 1 x 1 blocks, got {blocks}")
    out = []
    for i in range(nx):
        for j in range(ny):
            block = generate_city(seed + i * ny + j, size)
            terrain = block.objects[0].mesh.vertices
            pitch = terrain[:, :2].max(0) - terrain[:, :2].min(0)
            moved = translated_city(block, (i * pitch[0], j * pitch[1]))
            out.append(City([CityObject(f"block_{i}_{j}_{o.name}", o.mesh, o.class_name) for o in moved.objects],
                            moved.bounds, moved.focus_bounds, moved.size))
    return out
