"""Procedural shapes and hole cutting used to train and evaluate completion."""
import numpy as np
import pytest
from scipy.spatial import cKDTree

from hifi3d.core.synth import holes, shapes


@pytest.mark.parametrize("family", ["cad", "furniture", "torus_knot"])
def test_shapes_are_normalised_closed_and_seeded(family):
    mesh = shapes.random_shape(np.random.default_rng(3), family)
    lo, hi = mesh.bounds()
    assert np.linalg.norm(hi - lo) == pytest.approx(1.0, abs=1e-5)
    assert np.allclose((lo + hi) / 2, 0, atol=1e-5)
    assert mesh.is_watertight()
    again = shapes.random_shape(np.random.default_rng(3), family)
    assert np.array_equal(mesh.vertices, again.vertices)


def test_shell_is_open():
    mesh = shapes.random_shape(np.random.default_rng(4), "shell")
    _, counts = mesh.edge_counts()
    assert (counts == 1).sum() > 20   # a real boundary where the plane cut it


def test_surface_samples_lie_on_the_mesh_uniformly():
    rng = np.random.default_rng(0)
    mesh = shapes.random_shape(rng, "superquadric")
    points, normals = shapes.sample_surface(mesh, 5000, rng)
    assert points.dtype == np.float32 and points.shape == (5000, 3)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)
    # every sample is within a triangle's size of a vertex, and both halves of the shape get samples
    assert cKDTree(mesh.vertices).query(points)[0].max() < 0.03
    assert 0.3 < np.mean(points[:, 0] > 0) < 0.7


def test_ball_holes_remove_exactly_the_ball():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, (4000, 3)).astype(np.float32)
    centre = points[:1]
    removed = holes.ball_holes(points, rng, 1, (0.3, 0.3), centres=centre)
    assert np.array_equal(removed, np.linalg.norm(points - centre, axis=1) <= 0.3)


def test_visibility_sees_the_near_half_of_a_sphere():
    rng = np.random.default_rng(2)
    d = rng.normal(size=(3000, 3))
    sphere = d / np.linalg.norm(d, axis=1, keepdims=True)
    seen = holes.visible_from(sphere, np.array([0.0, 0.0, 10.0]))
    assert seen[sphere[:, 2] > 0.3].mean() > 0.9
    assert seen[sphere[:, 2] < -0.3].mean() < 0.02


def test_random_holes_remove_a_bounded_share():
    rng = np.random.default_rng(5)
    mesh = shapes.random_shape(rng, "blob")
    points, _ = shapes.sample_surface(mesh, 8000, rng)
    removed = holes.random_holes(points, rng)
    assert 0.01 * len(points) < removed.sum() <= 0.3 * len(points)
