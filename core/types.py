"""Plain data types shared by every pipeline (numpy only, no Blender).

Conventions: metres; cameras use OpenCV axes (x right, y down, z forward) and pixel centres at
integer coordinates (pixel (0, 0) covers [-0.5, 0.5]^2); ``world_from_camera`` maps camera to
world coordinates. Images are linear float32 in ``core``; sRGB happens at file/Blender boundaries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .errors import InputError

DEFAULT_CLASS_NAMES = ("free", "occupied")


def _as_matrix(a, shape, name) -> np.ndarray:
    m = np.asarray(a, dtype=np.float64)
    if m.shape != shape:
        raise InputError(f"{name} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise InputError(f"{name} contains NaN or infinite values")
    return m


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll: float = 0.0, fallback=None) -> np.ndarray:
    """OpenCV ``world_from_camera`` at ``eye`` looking at ``target``, image up towards ``up``, then
    turned by ``roll`` radians about the view axis. ``fallback = (other_up, cos)`` takes ``other_up``
    where the view direction's |cos| to ``up`` reaches ``cos`` (near ``up`` the roll is arbitrary)."""
    eye = np.asarray(eye, np.float64)
    z = np.asarray(target, np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, np.float64)
    if fallback is not None and abs(float(z @ up)) >= fallback[1]:
        up = np.asarray(fallback[0], np.float64)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, y, z], 1)
    pose[:3, 3] = eye
    return pose


@dataclass
class Camera:
    """A calibrated pinhole camera (no distortion)."""

    K: np.ndarray
    world_from_camera: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        self.K = _as_matrix(self.K, (3, 3), "K")
        self.world_from_camera = _as_matrix(self.world_from_camera, (4, 4), "world_from_camera")
        if not np.allclose(self.K[2], [0, 0, 1]) or self.K[1, 0] != 0:
            raise InputError(f"K must be upper triangular with last row [0, 0, 1], got {self.K.tolist()}")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise InputError(f"K must have positive focal lengths, got fx={self.K[0, 0]}, fy={self.K[1, 1]}")
        if not np.allclose(self.world_from_camera[3], [0, 0, 0, 1]):
            raise InputError("world_from_camera must have last row [0, 0, 0, 1]")
        R = self.world_from_camera[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
            raise InputError("world_from_camera must hold a rotation (orthonormal, det +1)")
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def camera_from_world(self) -> np.ndarray:
        R, t = self.world_from_camera[:3, :3], self.world_from_camera[:3, 3]
        out = np.eye(4)
        out[:3, :3] = R.T
        out[:3, 3] = -R.T @ t
        return out

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return self.world_from_camera[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        """Viewing direction (camera +z) in world coordinates."""
        return self.world_from_camera[:3, 2].copy()

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) to camera coordinates (N, 3)."""
        T = self.camera_from_world
        out = np.asarray(points, np.float64) @ T[:3, :3].T
        out += T[:3, 3]
        return out

    def project(self, points: np.ndarray):
        """World points (N, 3) -> (pixels (N, 2), z-depth (N,)). Points behind have z <= 0."""
        pc = self.to_camera(points)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc @ self.K[:2].T
            uv /= (pc @ self.K[2])[:, None]      # in place: this runs on millions of samples per view
        return uv, z

    def unproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) with z-depth (N,) -> world points (N, 3)."""
        pixels = np.asarray(pixels, np.float64)
        depth = np.asarray(depth, np.float64)
        ones = np.ones((pixels.shape[0], 1))
        rays_cam = np.hstack([pixels, ones]) @ np.linalg.inv(self.K).T  # z = 1
        pc = rays_cam * depth[:, None]
        W = self.world_from_camera
        return pc @ W[:3, :3].T + W[:3, 3]

    def pixel_grid(self) -> np.ndarray:
        """(H, W, 2) pixel-centre coordinates (u = column, v = row)."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        return np.stack([u, v], -1).astype(np.float64)

    def rays(self, normalize: bool = True):
        """Per-pixel rays: origin (3,) and world directions (H, W, 3).

        With ``normalize=False`` the directions have unit camera z, so ``origin + z * d`` is the
        point at z-depth ``z``.
        """
        grid = self.pixel_grid().reshape(-1, 2)
        d_cam = np.hstack([grid, np.ones((grid.shape[0], 1))]) @ np.linalg.inv(self.K).T
        d = d_cam @ self.world_from_camera[:3, :3].T
        if normalize:
            d /= np.linalg.norm(d, axis=1, keepdims=True)
        return self.center, d.reshape(self.height, self.width, 3)

    def scaled(self, factor: float) -> "Camera":
        """The same camera with an image ``factor`` times larger (pixel centres kept aligned)."""
        K = self.K.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 1] *= factor
        K[0, 2] = factor * K[0, 2] + (factor - 1) / 2
        K[1, 2] = factor * K[1, 2] + (factor - 1) / 2
        return Camera(K, self.world_from_camera, round(self.width * factor), round(self.height * factor))


@dataclass
class View:
    """One calibrated capture: a camera plus optional depth, class scores and photo.

    ``depth``: float32 (H, W) z-depth in metres, 0 or NaN where there is no measurement.
    ``classes``: float32 (H, W, C) probabilities over ``class_names[1:]``, or uint8 (H, W) labels
    indexing ``class_names`` (0 = free/sky, 255 = unknown).
    ``image``: float32 (H, W, 3) linear RGB.
    """

    name: str
    camera: Camera
    depth: Optional[np.ndarray] = None
    classes: Optional[np.ndarray] = None
    image: Optional[np.ndarray] = None

    def valid_depth(self) -> np.ndarray:
        """Boolean (H, W) mask of pixels with a depth measurement."""
        if self.depth is None:
            return np.zeros((self.camera.height, self.camera.width), bool)
        return np.isfinite(self.depth) & (self.depth > 0)

    def class_probabilities(self, n_classes: int) -> np.ndarray:
        """(H, W, n_classes) probabilities over the occupied classes.

        Label maps become one-hot rows; free/sky (0) and unknown (255) pixels get all-zero rows,
        which carry no class evidence. Without class maps every pixel is uniform.
        """
        H, W = self.camera.height, self.camera.width
        if self.classes is None:
            return np.full((H, W, n_classes), 1.0 / n_classes, np.float32)
        if self.classes.ndim == 3:
            return self.classes.astype(np.float32, copy=False)
        labels = self.classes.astype(np.int64)
        out = np.zeros((H, W, n_classes), np.float32)
        ok = (labels >= 1) & (labels <= n_classes)
        rows, cols = np.nonzero(ok)
        out[rows, cols, labels[ok] - 1] = 1.0
        return out

    def sky_mask(self) -> np.ndarray:
        """Pixels labelled free space / sky (label maps only)."""
        if self.classes is None or self.classes.ndim == 3:
            return np.zeros((self.camera.height, self.camera.width), bool)
        return self.classes == 0


@dataclass
class ViewSet:
    """Views of one scene plus the class names their class maps index (index 0 is free space)."""

    views: List[View]
    class_names: Optional[List[str]] = None

    def __post_init__(self):
        self.views = list(self.views)
        if self.class_names is not None:
            self.class_names = list(self.class_names)

    @property
    def labels(self) -> List[str]:
        """Effective label names: the class names, or free/occupied for geometry-only sets."""
        has_classes = any(v.classes is not None for v in self.views)
        if self.class_names is not None and has_classes:
            return list(self.class_names)
        return list(DEFAULT_CLASS_NAMES)

    def __len__(self) -> int:
        return len(self.views)

    def __iter__(self):
        return iter(self.views)

    def __getitem__(self, i) -> View:
        return self.views[i]


@dataclass
class TriMesh:
    """A triangle mesh; ``uv`` holds optional per-corner UVs (F, 3, 2), v up (OBJ convention)."""

    vertices: np.ndarray
    faces: np.ndarray
    uv: Optional[np.ndarray] = None
    vertex_attributes: Dict[str, np.ndarray] = field(default_factory=dict)
    face_attributes: Dict[str, np.ndarray] = field(default_factory=dict)
    # World position of the vertex frame (float64): geo-referenced results keep float32 vertices
    # near zero and their large coordinates here, as a Blender object keeps them in its location.
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        self.offset = np.asarray(self.offset, np.float64).reshape(3)
        self.vertices = np.ascontiguousarray(self.vertices, np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, np.int64).reshape(-1, 3)
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise InputError("mesh faces reference vertices that do not exist")
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, np.float32).reshape(-1, 3, 2)
            if len(self.uv) != len(self.faces):
                raise InputError(f"mesh has {len(self.faces)} faces but UVs for {len(self.uv)}")

    def face_normals(self, normalize: bool = True) -> np.ndarray:
        v = self.vertices.astype(np.float64)[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        if normalize:
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        return n

    def face_areas(self) -> np.ndarray:
        return 0.5 * np.linalg.norm(self.face_normals(normalize=False), axis=1)

    def _edge_keys(self, directed: bool) -> np.ndarray:
        """One int64 per face edge, a * V + b: 1-D keys sort in the rows' order, 10x faster than rows."""
        e = self.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        if not directed:
            e = np.sort(e, axis=1)
        return e[:, 0] * np.int64(len(self.vertices)) + e[:, 1]

    def edge_counts(self):
        """Undirected edges (E, 2), in lexicographic order, and how many faces use each."""
        keys, counts = np.unique(self._edge_keys(directed=False), return_counts=True)
        return np.stack(np.divmod(keys, np.int64(len(self.vertices))), 1), counts

    def is_watertight(self) -> bool:
        """Every edge is shared by exactly two faces, with opposite orientations."""
        if len(self.faces) == 0:
            return False
        _, counts = self.edge_counts()
        if not np.all(counts == 2):
            return False
        return len(np.unique(self._edge_keys(directed=True))) == 3 * len(self.faces)

    def bounds(self):
        return self.vertices.min(0), self.vertices.max(0)


def sample_surface(mesh: TriMesh, count: int, rng: np.random.Generator):
    """``count`` area-uniform surface samples (float32) and their unit face normals."""
    areas = mesh.face_areas()
    faces = rng.choice(len(areas), size=count, p=areas / areas.sum())
    a, b = rng.random((2, count, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    tri = mesh.vertices.astype(np.float64)[mesh.faces[faces]]
    points = tri[:, 0] + a * (tri[:, 1] - tri[:, 0]) + b * (tri[:, 2] - tri[:, 0])
    return points.astype(np.float32), mesh.face_normals()[faces].astype(np.float32)


@dataclass
class SemanticMesh(TriMesh):
    """A mesh whose faces carry a class (``face_labels`` indexes ``class_names``; 0 = free is never used)."""

    face_labels: Optional[np.ndarray] = None
    class_names: Sequence[str] = DEFAULT_CLASS_NAMES
    info: Dict[str, Any] = field(default_factory=dict)  # solver statistics (elements, gap, seconds, ...)

    def __post_init__(self):
        super().__post_init__()
        if self.face_labels is None:
            self.face_labels = np.ones(len(self.faces), np.int32)
        self.face_labels = np.asarray(self.face_labels, np.int32).reshape(-1)
        if len(self.face_labels) != len(self.faces):
            raise InputError("face_labels must have one entry per face")
        self.class_names = list(self.class_names)


def coordinate_dtype(points) -> np.dtype:
    """float64 for coordinates given in float64, else float32. Geo-referenced clouds (UTM: 5e6 m)
    keep millimetres only in double: in float32 their points fall onto a 0.5 m lattice."""
    return np.dtype(np.float64) if np.asarray(points).dtype == np.float64 else np.dtype(np.float32)


def local_origin(points: np.ndarray) -> np.ndarray:
    """A frame origin for float32 work near ``points``: zero, unless float32 would lose more than
    0.1 mm there (coordinates beyond about 1 km, e.g. UTM), then their centre rounded to 100 m."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0 or np.abs(points).max() < 1024.0:
        return np.zeros(3)
    return np.round((points.min(0) + points.max(0)) / 2, -2)


@dataclass
class PointCloud:
    """Points (N, 3), float32 or float64 (``coordinate_dtype``), with optional per-point attributes
    (normals, colours, is_new, ...)."""

    points: np.ndarray
    attributes: Dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, coordinate_dtype(self.points)).reshape(-1, 3)
        for k, a in self.attributes.items():
            if len(a) != len(self.points):
                raise InputError(f"point attribute '{k}' has {len(a)} entries for {len(self.points)} points")

    def __len__(self) -> int:
        return len(self.points)
