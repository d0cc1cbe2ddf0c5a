"""The KAPLAN descriptor: cell contents, the nearest-layer rule and the back-projection round trip."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hifi3d.core.completion import descriptor


def _grid_plane(z=0.0, spacing=0.004, extent=0.3):
    a = np.arange(-extent, extent, spacing)
    x, y = np.meshgrid(a, a)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1).astype(np.float32)


def test_plane_fills_its_parallel_grid_with_its_depth():
    cfg = descriptor.DescriptorConfig()
    points = _grid_plane(z=0.02)
    query = np.array([[0.0, 0.0, 0.0]], np.float32)
    V, D = descriptor.compute(points, cKDTree(points), query, 0.1, cfg)
    disk = descriptor.disk_mask(cfg.grid)
    z_plane = 2                                   # plane normals are x, y, z
    assert V[0, z_plane][disk].mean() > 0.95      # (cells cut by the sphere's rim may fail alpha)
    assert np.allclose(D[0, z_plane][V[0, z_plane]], 0.2, atol=1e-5)   # depth / r
    assert not V[0, :, ~disk].any()
    assert V[0, 0].sum() < 3 * cfg.grid           # a plane seen edge-on is a line


def test_nearest_layer_keeps_two_sheets_apart():
    cfg = descriptor.DescriptorConfig()
    points = np.concatenate([_grid_plane(z=0.01), _grid_plane(z=0.05)])
    V, D = descriptor.compute(points, cKDTree(points), np.zeros((1, 3), np.float32), 0.1, cfg)
    assert np.allclose(D[0, 2][V[0, 2]], 0.1, atol=1e-5)       # the nearer sheet, not the mean 0.3


def test_back_projection_reproduces_a_sphere():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60000, 3))
    sphere = (0.3 * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    cfg = descriptor.DescriptorConfig()
    r = 0.1
    cloud = sphere[descriptor.voxel_subsample(sphere, descriptor.level_spacing(r, cfg))]
    queries = cloud[descriptor.voxel_subsample(cloud, r / 2)]
    V, D = descriptor.compute(cloud, cKDTree(cloud), queries, r, cfg, max_pairs=50_000)  # forces chunking
    b, j, i, l = np.nonzero(V)
    frames, centres = descriptor.plane_frames(3), descriptor.cell_centres(cfg.grid)
    x = queries[b] + r * (centres[i, l, 0, None] * frames[j, 0] + centres[i, l, 1, None] * frames[j, 1]
                          + D[b, j, i, l, None] * frames[j, 2])
    err = np.abs(np.linalg.norm(x, axis=1) - 0.3)
    assert len(x) > 20 * len(queries)
    assert err.mean() < 0.002 and np.quantile(err, 0.99) < 0.008


def test_frames_are_orthonormal():
    for k in (3, 6):
        f = descriptor.plane_frames(k)
        assert np.allclose(np.einsum("kij,kmj->kim", f, f), np.eye(3)[None], atol=1e-12)


def test_voxel_subsample_keeps_one_point_per_voxel_in_order():
    points = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.5, 0, 0], [0.015, 0.001, 0]], np.float32)
    assert descriptor.voxel_subsample(points, 0.1).tolist() == [0, 2]


@pytest.mark.parametrize("count", [0, 1])
def test_empty_neighbourhoods(count):
    cfg = descriptor.DescriptorConfig()
    points = np.array([[5.0, 5.0, 5.0]], np.float32)
    V, D = descriptor.compute(points, cKDTree(points), np.zeros((count, 3), np.float32), 0.1, cfg)
    assert V.shape == (count, 3, 16, 16) and not V.any() and not D.any()
