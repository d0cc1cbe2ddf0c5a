"""Procedural closed (and a few open) shapes for training and validating point-cloud completion.

Each shape is a signed-distance-like function built from primitives (boxes, cylinders, cones,
tori, capsules, superquadrics, swept tubes, surfaces of revolution, displaced blobs); only its
zero level set matters, so approximate distances are fine. ``skimage.measure.marching_cubes``
turns it into a mesh, which is then sampled area-uniformly. Every choice draws from the given
``numpy.random.Generator``, so a seed fixes the shape.

Families: ``cad`` (unions of primitives), ``furniture`` (slabs on thin legs), ``airplane``
(fuselage + thin wings), ``revolution`` (vases, rods), ``sweep`` (handles, tubes), ``blob``
(organic), ``superquadric``, ``shell`` (an open surface: any shape cut by a plane). ``torus_knot``
is held out of training as a generalisation check. ``deformed_primitive`` gives Blender-like
primitives (``PRIMITIVES``) under a random taper, twist, bend and displacement, for validation.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from skimage.measure import marching_cubes

from ..types import TriMesh, sample_surface  # noqa: F401  (the generators' callers sample through here)

TRAIN_FAMILIES = ("cad", "furniture", "airplane", "revolution", "sweep", "blob", "superquadric", "shell")
HELD_OUT_FAMILIES = ("torus_knot",)

_GRID = 96         # marching-cubes resolution over [-1.2, 1.2]^3
_EXTENT = 1.2


# -- primitives: functions of local coordinates (M, 3) -> (M,) ---------------------------------
def _round_box(x, half, radius):
    q = np.abs(x) - (half - radius)
    outside = np.linalg.norm(np.maximum(q, 0), axis=1)
    return outside + np.minimum(q.max(1), 0) - radius


def _cylinder(x, radius, half_height):
    d = np.stack([np.hypot(x[:, 0], x[:, 1]) - radius, np.abs(x[:, 2]) - half_height], 1)
    return np.minimum(d.max(1), 0) + np.linalg.norm(np.maximum(d, 0), axis=1)


def _cone(x, r_bottom, r_top, half_height):
    t = np.clip((x[:, 2] + half_height) / (2 * half_height), 0, 1)
    radius = r_bottom + (r_top - r_bottom) * t
    slope = np.sqrt(1 + ((r_top - r_bottom) / (2 * half_height)) ** 2)
    return np.maximum((np.hypot(x[:, 0], x[:, 1]) - radius) / slope, np.abs(x[:, 2]) - half_height)


def _torus(x, major, minor):
    return np.hypot(np.hypot(x[:, 0], x[:, 1]) - major, x[:, 2]) - minor


def _ellipsoid(x, axes):
    return (np.linalg.norm(x / axes, axis=1) - 1) * axes.min()


def _superquadric(x, axes, e1, e2):
    a = np.abs(x / axes) + 1e-9
    f = (a[:, 0] ** (2 / e2) + a[:, 1] ** (2 / e2)) ** (e2 / e1) + a[:, 2] ** (2 / e1)
    return (f ** (e1 / 2) - 1) * axes.min()


def _tube(x, curve, radius):
    """Distance to a densely sampled curve minus a radius (a KD-tree instead of per-segment maths).

    Distances are capped (only the sign near the surface matters), which keeps the query fast.
    """
    cap = radius + 0.2
    return np.minimum(cKDTree(curve).query(x, distance_upper_bound=cap)[0], cap) - radius


def _smooth_profile(rng, z, lo, hi, terms=3):
    value = np.full_like(z, rng.uniform(lo, hi))
    for k in range(1, terms + 1):
        value += rng.uniform(-0.5, 0.5) * (hi - lo) / k * np.sin(k * np.pi * z + rng.uniform(0, 2 * np.pi))
    return np.maximum(value, lo * 0.5)


# -- placed primitives ---------------------------------------------------------------------------
class _Placed:
    """A primitive with a rigid placement: sdf(x) = f((x - t) R)."""

    def __init__(self, fn, rotation=None, translation=(0.0, 0.0, 0.0)):
        self.fn = fn
        self.R = np.eye(3) if rotation is None else rotation
        self.t = np.asarray(translation, float)

    def __call__(self, x):
        return self.fn((x - self.t) @ self.R)


def _random_rotation(rng):
    return Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()


def _random_primitive(rng, scale=0.5):
    kind = rng.choice(["box", "cylinder", "cone", "torus", "ellipsoid", "capsule"])
    s = scale * rng.uniform(0.4, 1.0)
    if kind == "box":
        half = s * rng.uniform(0.2, 1.0, 3)
        radius = rng.uniform(0, 0.3) * half.min()
        fn = lambda x, h=half, r=radius: _round_box(x, h, r)
    elif kind == "cylinder":
        fn = lambda x, r=s * rng.uniform(0.15, 0.6), h=s * rng.uniform(0.3, 1.0): _cylinder(x, r, h)
    elif kind == "cone":
        fn = lambda x, a=s * rng.uniform(0.2, 0.7), b=s * rng.uniform(0.0, 0.3), h=s * rng.uniform(0.3, 1.0): \
            _cone(x, a, b, h)
    elif kind == "torus":
        major = s * rng.uniform(0.4, 0.8)
        fn = lambda x, R=major, r=major * rng.uniform(0.15, 0.45): _torus(x, R, r)
    elif kind == "ellipsoid":
        fn = lambda x, a=s * rng.uniform(0.2, 1.0, 3): _ellipsoid(x, a)
    else:
        length = s * rng.uniform(0.4, 1.2)
        fn = lambda x, h=length, r=s * rng.uniform(0.1, 0.35): _tube(
            x, np.linspace([0, 0, -h], [0, 0, h], 64), r)
    return _Placed(fn, _random_rotation(rng), rng.uniform(-0.45, 0.45, 3))


# -- families -------------------------------------------------------------------------------------
def _union(parts):
    return lambda x: np.min([p(x) for p in parts], axis=0)


def _cad(rng):
    return _union([_random_primitive(rng) for _ in range(rng.integers(2, 7))])


def _furniture(rng):
    w, d = rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.8)
    thick = rng.uniform(0.03, 0.08)
    height = rng.uniform(0.4, 0.9)
    leg = rng.uniform(0.025, 0.06)
    parts = [_Placed(lambda x, h=np.array([w, d, thick]): _round_box(x, h, 0.3 * thick), translation=(0, 0, height))]
    round_legs = rng.random() < 0.5
    for sx in (-1, 1):
        for sy in (-1, 1):
            t = (sx * (w - 2 * leg), sy * (d - 2 * leg), 0.0)
            if round_legs:
                parts.append(_Placed(lambda x, r=leg, h=height: _cylinder(x, r, h), translation=t))
            else:
                parts.append(_Placed(lambda x, h=np.array([leg, leg, height]): _round_box(x, h, 0), translation=t))
    if rng.random() < 0.5:  # chair back or shelf side
        back_h = rng.uniform(0.3, 0.7)
        parts.append(_Placed(lambda x, h=np.array([w, thick, back_h]): _round_box(x, h, 0.3 * thick),
                             translation=(0, d - thick, height + back_h)))
    if rng.random() < 0.3:  # lower shelf
        parts.append(_Placed(lambda x, h=np.array([w, d, thick * 0.8]): _round_box(x, h, 0),
                             translation=(0, 0, rng.uniform(-0.6, 0.0) * height)))
    return _union(parts)


def _airplane(rng):
    length = rng.uniform(0.8, 1.0)
    radius = rng.uniform(0.06, 0.14)
    span = rng.uniform(0.6, 1.0)
    chord = rng.uniform(0.12, 0.3)
    thick = rng.uniform(0.015, 0.04)
    sweep = rng.uniform(0, 0.4)
    fuselage = _Placed(lambda x: _tube(x, np.linspace([-length, 0, 0], [length, 0, 0], 96), radius))

    def wing(x):
        xs = x[:, 0] + sweep * np.abs(x[:, 1])  # swept back with distance from the fuselage
        return _round_box(np.stack([xs, x[:, 1], x[:, 2]], 1), np.array([chord, span, thick]), thick * 0.9)

    tail_span = span * rng.uniform(0.25, 0.45)
    parts = [fuselage, _Placed(wing, translation=(rng.uniform(-0.2, 0.2), 0, 0)),
             _Placed(lambda x: _round_box(x, np.array([chord * 0.5, tail_span, thick]), thick * 0.9),
                     translation=(-length * 0.85, 0, 0)),
             _Placed(lambda x: _round_box(x, np.array([chord * 0.5, thick, tail_span * 0.7]), thick * 0.9),
                     translation=(-length * 0.85, 0, tail_span * 0.6))]
    if rng.random() < 0.5:  # engines under the wing
        for side in (-1, 1):
            parts.append(_Placed(lambda x: _cylinder(x, radius * 0.45, chord * 0.8),
                                 rotation=Rotation.from_euler("y", 90, degrees=True).as_matrix(),
                                 translation=(0, side * span * 0.45, -radius * 0.8)))
    return _union(parts)


def _revolution(rng):
    half = rng.uniform(0.5, 1.0)
    coeff_seed = int(rng.integers(2**31))
    lo, hi = rng.uniform(0.05, 0.2), rng.uniform(0.25, 0.6)

    def fn(x):
        z = np.clip(x[:, 2] / half, -1, 1)
        radius = _smooth_profile(np.random.default_rng(coeff_seed), z, lo, hi)
        return np.maximum(np.hypot(x[:, 0], x[:, 1]) - radius, np.abs(x[:, 2]) - half)

    return _Placed(fn, _random_rotation(rng))


def _random_curve(rng, points=400):
    t = np.linspace(0, 1, points)[:, None]
    curve = np.zeros((points, 3))
    for k in range(1, 4):
        curve += rng.uniform(-0.6, 0.6, 3) / k * np.sin(np.pi * k * t + rng.uniform(0, 2 * np.pi, 3))
    return curve - curve.mean(0)


def _sweep(rng):
    parts = [_Placed(lambda x, c=_random_curve(rng), r=rng.uniform(0.04, 0.12): _tube(x, c, r))]
    if rng.random() < 0.5:
        parts.append(_random_primitive(rng))
    return _union(parts)


def _blob(rng):
    waves = [(rng.normal(size=3), rng.uniform(1, 4), rng.uniform(0, 2 * np.pi), rng.uniform(0.03, 0.15))
             for _ in range(rng.integers(2, 6))]
    axes = rng.uniform(0.4, 0.9, 3)

    def fn(x):
        unit = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-9)
        radius = 1.0 + sum(a * np.sin(f * unit @ (d / np.linalg.norm(d)) + p) for d, f, p, a in waves)
        return (np.linalg.norm(x / axes, axis=1) - radius) * axes.min()

    return fn


def _superquadric_shape(rng):
    axes = rng.uniform(0.3, 0.9, 3)
    e1, e2 = rng.uniform(0.4, 2.0, 2)
    return _Placed(lambda x: _superquadric(x, axes, e1, e2), _random_rotation(rng))


def _torus_knot(rng):
    p, q = [(2, 3), (3, 2), (2, 5), (3, 4)][rng.integers(4)]
    t = np.linspace(0, 2 * np.pi, 1500)
    radius = 0.5 + 0.25 * np.cos(q * t)
    curve = np.stack([radius * np.cos(p * t), radius * np.sin(p * t), 0.25 * np.sin(q * t)], 1)
    return _Placed(lambda x, r=rng.uniform(0.05, 0.1): _tube(x, curve, r), _random_rotation(rng))


_BUILDERS = {"cad": _cad, "furniture": _furniture, "airplane": _airplane, "revolution": _revolution,
             "sweep": _sweep, "blob": _blob, "superquadric": _superquadric_shape, "torus_knot": _torus_knot}


# -- meshing and sampling -------------------------------------------------------------------------
def _mesh_sdf(sdf) -> TriMesh:
    axis = np.linspace(-_EXTENT, _EXTENT, _GRID)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    values = sdf(grid).reshape(_GRID, _GRID, _GRID)
    values[[0, -1]] = values[:, [0, -1]] = values[:, :, [0, -1]] = 1.0  # close shapes at the domain edge
    verts, faces, _, _ = marching_cubes(values, 0.0, spacing=(axis[1] - axis[0],) * 3)
    return TriMesh(verts - _EXTENT, faces[:, ::-1])


def normalise_mesh(mesh: TriMesh) -> TriMesh:
    """Centre on the bounding-box centre and scale the bounding-box diagonal to 1."""
    lo, hi = mesh.bounds()
    diag = float(np.linalg.norm(hi - lo))
    return TriMesh((mesh.vertices - (lo + hi) / 2) / diag, mesh.faces)


def _cut_open(mesh: TriMesh, rng) -> TriMesh:
    """Keep the faces on one side of a random plane: an open surface with a real boundary."""
    centroids = mesh.vertices[mesh.faces].mean(1)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    heights = centroids @ normal
    keep = heights < np.quantile(heights, rng.uniform(0.5, 0.8))
    return TriMesh(mesh.vertices, mesh.faces[keep])


def random_shape(rng: np.random.Generator, family: str | None = None) -> TriMesh:
    """A random shape of ``family`` (default: any training family), normalised, randomly rotated."""
    family = family or str(rng.choice(TRAIN_FAMILIES))
    if family == "shell":
        mesh = _cut_open(_mesh_sdf(_BUILDERS[str(rng.choice(TRAIN_FAMILIES[:-1]))](rng)), rng)
    else:
        mesh = _mesh_sdf(_BUILDERS[family](rng))
    rotated = TriMesh(mesh.vertices @ _random_rotation(rng).T, mesh.faces)
    return normalise_mesh(rotated)


# -- Blender-like primitives, deformed at random (validation shapes no training set has seen) -------
PRIMITIVES = ("cube", "uv_sphere", "cylinder", "cone", "torus", "ico_sphere")


def _primitive_sdf(kind: str, rng):
    if kind == "cube":
        return lambda x: _round_box(x, np.full(3, 0.5), 0.0)
    if kind == "uv_sphere":
        return lambda x: np.linalg.norm(x, axis=1) - 0.6
    if kind == "ico_sphere":  # an icosphere of few subdivisions: a faceted sphere
        phi = (1 + np.sqrt(5)) / 2
        normals = np.array([[s1, s2 * phi, 0] for s1 in (-1, 1) for s2 in (-1, 1)], float)
        normals = np.concatenate([normals, np.roll(normals, 1, 1), np.roll(normals, 2, 1)])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return lambda x: (x @ normals.T).max(1) - 0.55
    if kind == "cylinder":
        return lambda x: _cylinder(x, 0.45, 0.5)
    if kind == "cone":
        return lambda x: _cone(x, 0.55, 0.0, 0.55)
    return lambda x: _torus(x, 0.55, rng.uniform(0.12, 0.25))


def _warp(vertices: np.ndarray, rng) -> np.ndarray:
    """A random smooth deformation like a modeller's: taper, twist and bend along z, then
    low-frequency displacement."""
    x, y, z = vertices.T
    taper = 1 + rng.uniform(-0.4, 0.4) * z
    twist = rng.uniform(-1.5, 1.5) * z
    c, s = np.cos(twist), np.sin(twist)
    x, y = taper * (c * x - s * y), taper * (s * x + c * y)
    bend = rng.uniform(-0.6, 0.6)
    x = x + bend * z ** 2
    out = np.stack([x, y, z], 1) * rng.uniform(0.6, 1.4, 3)
    for _ in range(3):
        direction = rng.normal(size=3)
        out += rng.normal(scale=0.03, size=3) * np.sin(rng.uniform(1, 4) * vertices @ direction
                                                       + rng.uniform(0, 2 * np.pi))[:, None]
    return out


def deformed_primitive(rng: np.random.Generator, kind: str | None = None) -> TriMesh:
    """A Blender-like primitive (``PRIMITIVES``) deformed at random, normalised, randomly rotated."""
    kind = kind or str(rng.choice(PRIMITIVES))
    mesh = _mesh_sdf(_primitive_sdf(kind, rng))
    warped = _warp(mesh.vertices.astype(np.float64), rng)
    return normalise_mesh(TriMesh(warped @ _random_rotation(rng).T, mesh.faces))
