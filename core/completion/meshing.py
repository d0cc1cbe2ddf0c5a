"""Screened Poisson surface reconstruction of a (completed) point cloud, via pymeshlab.

Used by "Also mesh the result" and, in the benchmark, as the classical hole-filling baseline.
Normals are estimated from k nearest neighbours (pymeshlab orients them consistently), so
unoriented clouds are fine. Callers that also use bpy must import it before this module.
"""
from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..types import TriMesh


def poisson_mesh(points: np.ndarray, depth: int = 8, neighbours: int = 10) -> TriMesh:
    """A watertight-ish mesh through ``points`` (screened Poisson at octree ``depth``)."""
    import pymeshlab

    points = np.asarray(points, np.float64)
    if len(points) < neighbours + 1:
        raise InputError(f"meshing needs at least {neighbours + 1} points, got {len(points)}")
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points))
    ms.compute_normal_for_point_clouds(k=neighbours)
    # one thread: OpenMP's busy-waiting makes the multi-threaded solver crawl on a shared, busy CPU
    ms.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=True, threads=1)
    mesh = ms.current_mesh()
    return TriMesh(mesh.vertex_matrix(), mesh.face_matrix())
