"""Unit tests of the fusion building blocks: projections, Wulff shapes, solver, extraction, data term."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # shared cores: threads only add contention in tests

from hifi3d.core.fusion import fem  # noqa: E402
from hifi3d.core.fusion.data_term import DataTermParameters, sample_costs  # noqa: E402
from hifi3d.core.fusion.extraction import label_by_orientation, marching_tetrahedra  # noqa: E402
from hifi3d.core.fusion.grid import grid_elements  # noqa: E402
from hifi3d.core.fusion.solver import project_simplex, solve  # noqa: E402
from hifi3d.core.fusion.wulff import (URBAN_PRIORS, ShapeBank, ball, cylinder, free_interface_shapes,  # noqa: E402
                                      pair_shapes)
from hifi3d.core.synth.primitive_views import box_on_ground  # noqa: E402


def test_simplex_projection_matches_a_brute_force_minimiser(rng):
    v = torch.tensor(rng.normal(0, 2, (5, 300)), dtype=torch.float64)
    x = project_simplex(v)
    assert torch.allclose(x.sum(0), torch.ones(300, dtype=torch.float64)) and (x >= 0).all()
    # Optimality: no feasible random point is closer.
    cand = torch.tensor(rng.dirichlet(np.ones(5), (2000,)).T, dtype=torch.float64)
    for k in range(0, 300, 37):
        best = ((cand - v[:, k:k + 1]) ** 2).sum(0).min()
        assert ((x[:, k] - v[:, k]) ** 2).sum() <= best + 1e-12


def test_wulff_projection_support_and_gauge_are_consistent(rng):
    shapes = [ball(0.6, (0, 0, -0.3)), cylinder(1.0, 0.3, (0, 0, -0.25)), cylinder(0.3, 1.0), ball(1.0)]
    bank = ShapeBank(shapes, "cpu", torch.float64)
    q = torch.tensor(rng.normal(0, 2, (len(shapes), 3, 500)))
    p = q.clone()
    bank.project_(p)
    # Projected points lie in W: their gauge is <= 1, and projecting again changes nothing.
    p2 = p.clone()
    bank.project_(p2)
    assert torch.allclose(p, p2)
    for k in range(len(shapes)):
        single = ShapeBank([shapes[bank.order[k]]], "cpu", torch.float64)
        assert (single.gauge(p[k:k + 1]) <= 1 + 1e-9).all()
        scaled = q[k:k + 1] / single.gauge(q[k:k + 1])
        assert torch.allclose(single.gauge(scaled), torch.ones(500, dtype=torch.float64))
        # phi(n) = max_{p in W} <p, n> bounds <p, n> for every p in W, with equality somewhere.
        n = torch.tensor(rng.normal(0, 1, (1, 3, 1)))
        phi = single.support(n)
        assert ((p[k:k + 1] * n).sum(1) <= phi + 1e-9).all()
    # Upward ground normals are cheap, downward ones dear: phi(e_z) = 0.3 - 0.25, phi(-e_z) = 0.3 + 0.25.
    g = ShapeBank([URBAN_PRIORS[("ground", "free")]], "cpu", torch.float64)
    up, down = torch.tensor([[[0.0], [0.0], [1.0]]], dtype=torch.float64), torch.tensor([[[0.0], [0.0], [-1.0]]],
                                                                                         dtype=torch.float64)
    assert g.support(up).item() == pytest.approx(0.05) and g.support(down).item() == pytest.approx(0.55)


def test_pair_shapes_flip_reversed_pairs():
    shapes = pair_shapes(["free", "ground"], URBAN_PRIORS, 1.0)
    assert shapes[0].c == (0.0, 0.0, 0.25)          # stored (free, ground) = -(ground, free)


def _layered_problem(n_up, prior_strength=0.3):
    """A 2-label column of voxels: data says ground below z = n_up, free above (with noise)."""
    shape = (6, 6, 12)
    el = grid_elements(shape, "cpu")
    z = np.indices(shape)[2].reshape(-1)
    rho = np.zeros((el.n_vertices, 2))
    rho[:, 1] = np.where(z < n_up, -1.0, 1.0)
    return el, torch.tensor(rho, dtype=torch.float32), ShapeBank(
        pair_shapes(["free", "ground"], URBAN_PRIORS, prior_strength), "cpu")


def test_solver_converges_with_a_small_gap_and_the_right_layer():
    el, rho, bank = _layered_problem(5)
    res = solve(el, rho, bank, 2000, tol_gap=1e-4, tol_energy=0, check_every=5)
    assert res.gap < 1e-4 and res.iterations < 200
    x = res.state.x.numpy().reshape(6, 6, 12, 2)
    assert (x[..., :5, 1] > 0.99).all() and (x[..., 5:, 0] > 0.99).all()
    # The gap history decreases overall.
    assert res.history[-1][2] < res.history[0][2]


def test_orientation_prior_prefers_ground_below_free():
    """Same data magnitude, but an upside-down layer (free below ground) pays the dear side of the prior."""
    el, rho, bank = _layered_problem(5, prior_strength=1.0)
    up = solve(el, rho, bank, 1500, tol_gap=1e-5, tol_energy=0).energy
    down = solve(el, torch.flip(rho.reshape(6, 6, 12, 2), [2]).reshape(-1, 2), bank, 1500,
                 tol_gap=1e-5, tol_energy=0).energy
    area = 36
    assert down - up == pytest.approx(area * (0.55 - 0.05), rel=0.05)


def test_marching_tetrahedra_closes_and_orients_a_sphere():
    rng = np.random.default_rng(0)
    pts = np.stack(np.meshgrid(*[np.linspace(-1, 1, 13)] * 3, indexing="ij"), -1).reshape(-1, 3)
    mesh = fem.triangulate(pts, rng, np.full(len(pts), 1 / 6))
    r = np.linalg.norm(mesh.vertices, axis=1)
    occ = np.clip(0.5 + (0.7 - r) * 3, 0, 1)
    occ[mesh.boundary_vertices] = 0
    scores = np.c_[occ, 1 - occ]
    out, shares = marching_tetrahedra(mesh.vertices, mesh.tets, occ, scores, ["free", "a", "b"])
    assert out.is_watertight()                           # closed and consistently oriented
    c = out.vertices[out.faces].mean(1)
    outward = (out.face_normals() * c).sum(1) > 0         # slivers may tilt tiny faces
    assert out.face_areas()[outward].sum() > 0.99 * out.face_areas().sum()
    assert np.abs(np.linalg.norm(out.vertices, axis=1) - 0.7).max() < 0.05
    assert set(np.unique(out.face_labels)) == {1}
    assert shares.shape == (len(out.faces), 2) and np.allclose(shares.sum(1), 1)


def test_faces_of_a_mixed_cell_take_the_class_their_normal_prefers():
    from hifi3d.core import SemanticMesh

    names = ["free", "ground", "building", "roof", "vegetation"]
    shapes = free_interface_shapes(names, URBAN_PRIORS)
    up, side = np.array([[0.0, 0, 1]]), np.array([[1.0, 0, 0]])
    # phi^{c,free}(n), n from the class into free space: roofs and ground face up, walls sideways.
    assert np.allclose([w.support(up)[0] for w in shapes], [0.05, 1.0, 0.3, 0.5])
    assert np.allclose([w.support(side)[0] for w in shapes], [1.0, 0.3, 0.6, 0.5])
    # A roof-top face, a wall face and a wall-foot face whose cells hold two classes in equal
    # shares (argmax would tie-break all three to the lower class id), and a wall face whose cell
    # is all roof (a class absent around a face never wins, however cheap its orientation).
    tri = np.array([[0, 1, 2]])
    v_up = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    v_side = np.array([[0.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    vertices = np.concatenate([v_up, v_side, v_side + [0, 0, 2], v_side + [0, 0, 4]])
    faces = np.concatenate([tri, tri + 3, tri + 6, tri + 9])
    mesh = SemanticMesh(vertices, faces, face_labels=np.ones(4, np.int32), class_names=names)
    shares = np.array([[0, 0.5, 0.5, 0], [0, 0.5, 0.5, 0], [0.5, 0.5, 0, 0], [0, 0, 1.0, 0]])
    out = label_by_orientation(mesh, shares, shapes)
    assert out.face_labels.tolist() == [3, 2, 2, 3]
    assert np.array_equal(out.faces, mesh.faces) and np.array_equal(out.vertices, mesh.vertices)


def test_fem_transfer_is_exact_for_linear_fields():
    rng = np.random.default_rng(3)
    pts = np.stack(np.meshgrid(*[np.arange(0, 9.0, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    mesh = fem.triangulate(pts, rng, np.ones(len(pts)))
    lin = lambda p: np.c_[0.1 + 0.05 * p[:, 0], 0.9 - 0.05 * p[:, 0]]
    from hifi3d.core.fusion.solver import initial_state

    state = initial_state(len(mesh.vertices), len(mesh.tets), 2, 1, "cpu")
    state.x = torch.tensor(lin(mesh.vertices), dtype=torch.float32)
    marked = np.zeros(len(mesh.tets), bool)
    marked[:20] = True
    new, parents = fem.refine(mesh, marked, rng, min_edge=1.0)
    assert len(parents) > 0 and len(new.vertices) == len(mesh.vertices) + len(parents)
    assert np.array_equal(new.vertices[:len(mesh.vertices)], mesh.vertices)
    moved = fem.transfer(mesh, new, parents, state, "cpu")
    err = np.abs(moved.x.numpy() - lin(new.vertices)).max(1)
    assert err[:len(mesh.vertices)].max() < 1e-6
    # Midpoints: exact up to their jitter (slope 0.05 times at most 2 % of half the edge per axis).
    half = 0.5 * np.linalg.norm(mesh.vertices[parents[:, 0]] - mesh.vertices[parents[:, 1]], axis=1)
    assert np.all(err[len(mesh.vertices):] <= 0.05 * 0.02 * half + 1e-6)
    assert moved.lam.shape[2] == len(new.tets) and moved.y.shape[2] == len(new.tets)


def test_data_term_votes_free_in_front_and_occupied_behind():
    views = box_on_ground(2, 32, 24, seed=0)
    cam = views.views[0].camera
    o, d = cam.rays(normalize=False)
    u, v = 16, 12
    depth = views.views[0].depth[v, u]
    pts = np.array([o + d[v, u] * (depth * 0.5), o + d[v, u] * (depth - 0.02), o + d[v, u] * (depth + 0.02)])
    rho, count, sdf, sdf_count = sample_costs(pts, views, 5, 0.05, DataTermParameters())
    assert rho[0, 0] < 0 and np.all(rho[0, 1:] == 0)            # free vote on the visible ray
    assert np.all(rho[1, 1:] > 0) and np.all(rho[2, 1:] < rho[1, 1:])
    label = views.views[0].classes[v, u]
    assert rho[2, 1:].argmin() + 1 == label and count[2] >= 1
    # Truncated signed distance: negative in front of the surface, positive behind, none far away.
    assert sdf[1] < 0 < sdf[2] and sdf_count[1] >= 1 and sdf_count[0] == 0


def test_class_evidence_lies_in_a_half_cell_band_widened_by_the_sample_spacing():
    from hifi3d.core import ViewSet

    views = box_on_ground(2, 32, 24, seed=0)
    one = ViewSet(views.views[:1], views.class_names)
    o, d = one.views[0].camera.rays(normalize=False)
    u, v = 16, 12
    depth = one.views[0].depth[v, u]
    cell = 0.05
    behind = [0.4, 0.7, 0.7]                                   # cells behind the observed surface
    pts = np.array([o + d[v, u] * (depth + b * cell) for b in behind])
    rho, *_ = sample_costs(pts, one, 5, cell, DataTermParameters(), spacing=np.array([1.0, 1.0, 2.0]))
    cls = rho[:, 1:] - rho[:, 1:].mean(1, keepdims=True)        # class part (occupancy is equal for all)
    assert np.ptp(cls[0]) > 0.1                                # within half a cell: class evidence
    assert np.allclose(cls[1], 0)                              # 0.7 cells deep: none (a 1-cell band had it)
    assert np.allclose(cls[2], 0.5 * cls[0])                   # spacing 2: a band twice as deep, half weight
    assert np.allclose(rho[:, 1:].mean(1), rho[0, 1:].mean())


def test_non_metric_prior_pays_the_pair_cost_that_the_metric_model_routes_around():
    """free | b costs 2 per face, free | a and a | b 0.5 each, and label a is expensive everywhere: the
    metric relaxation puts an infinitely thin a layer between b and free (cost 1), the coupled
    non-metric one cannot (cost 2); both keep b below z = 5 and free above."""
    from hifi3d.core.fusion import nonmetric

    shape = (6, 6, 12)
    el = grid_elements(shape, "cpu")
    z = np.indices(shape)[2].reshape(-1)
    rho = np.zeros((el.n_vertices, 3))
    rho[:, 2] = np.where(z < 5, -1.0, 1.0)
    rho[:, 1] = 5.0
    rho = torch.tensor(rho, dtype=torch.float32)
    bank = ShapeBank([ball(0.5), ball(2.0), ball(0.5)], "cpu")       # pairs (free, a), (free, b), (a, b)
    data = -5 * 36.0
    area = 36
    for module, pair_cost in ((__import__("hifi3d.core.fusion.solver", fromlist=["solve"]), 1.0), (nonmetric, 2.0)):
        res = module.solve(el, rho, bank, 3000, tol_gap=1e-4, tol_energy=0)
        x = res.state.x.numpy().reshape(*shape, 3)
        assert (x[..., :5, 2] > 0.99).all() and (x[..., 5:, 0] > 0.99).all()
        assert res.energy == pytest.approx(data + area * pair_cost, abs=0.5)
        assert 0 <= res.gap < 1e-4 and res.iterations < 1000


def test_redundant_pairs_are_dropped_without_changing_the_metric_energy():
    from hifi3d.core.fusion.wulff import redundant_pairs

    labels = ["free", "ground", "building", "roof", "vegetation"]
    urban = pair_shapes(labels, URBAN_PRIORS, 0.3)
    assert redundant_pairs(urban, 5) == [5]                          # (ground, roof): routed via building
    assert redundant_pairs([ball(0.5), ball(0.99), ball(0.5)], 3) == []
    assert redundant_pairs([ball(0.5), ball(1.0), ball(0.5)], 3) == [1]
    # Cylinders: the sum is cylinder(2, 0.6) centred 0.1 below the origin, so it needs half height 0.7.
    assert redundant_pairs([cylinder(1.0, 0.3, (0, 0, -0.2)), cylinder(2.0, 0.7), cylinder(1.0, 0.3, (0, 0, 0.1))],
                           3) == [1]
    assert redundant_pairs([cylinder(1.0, 0.3, (0, 0, -0.2)), cylinder(2.0, 0.65), cylinder(1.0, 0.3, (0, 0, 0.1))],
                           3) == []
    el = grid_elements((6, 6, 12), "cpu")
    z = np.indices((6, 6, 12))[2].reshape(-1)
    rho = torch.tensor(np.c_[np.zeros(len(z)), np.full(len(z), 5.0), np.where(z < 5, -1.0, 1.0)], dtype=torch.float32)
    shapes = [ball(0.5), ball(2.0), ball(0.5)]
    full = solve(el, rho, ShapeBank(shapes, "cpu"), 3000, tol_gap=1e-5, tol_energy=0)
    pruned = solve(el, rho, ShapeBank(shapes, "cpu", skip=redundant_pairs(shapes, 3)), 3000, tol_gap=1e-5,
                   tol_energy=0)
    assert pruned.state.y.shape[0] == 2 and full.state.y.shape[0] == 3
    assert pruned.energy == pytest.approx(full.energy, abs=0.05) and full.energy == pytest.approx(-180 + 36, abs=0.5)
