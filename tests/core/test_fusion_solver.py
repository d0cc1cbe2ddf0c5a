"""The solver's structured-grid path against its sparse (FEM) path, and its in-place pieces."""
import dataclasses

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # shared cores: threads only add contention in tests

from hifi3d.core.fusion.grid import grid_elements  # noqa: E402
from hifi3d.core.fusion.solver import _Operators, incidence, project_simplex, solve  # noqa: E402
from hifi3d.core.fusion.wulff import URBAN_PRIORS, ShapeBank, ball, cylinder, pair_shapes, redundant_pairs  # noqa: E402

LABELS = ["free", "ground", "building", "roof", "vegetation"]


def _urban_bank(dtype=torch.float32):
    shapes = pair_shapes(LABELS, URBAN_PRIORS, 0.3)
    return ShapeBank(shapes, "cpu", dtype, skip=redundant_pairs(shapes, len(LABELS)))


def _sparse(el):
    """The same elements without their grid shape: the solver's CSR path, as for tetrahedra."""
    return dataclasses.replace(el, grid_shape=None)


def test_grid_stencil_and_its_adjoint_equal_the_sparse_products(rng):
    el = grid_elements((5, 4, 3), "cpu")
    el = dataclasses.replace(el, g=el.g.double(), vol=el.vol.double())
    bank = _urban_bank(torch.float64)
    grid, sparse = (_Operators(e, incidence(5, bank.order, "cpu").double()) for e in (el, _sparse(el)))
    x = torch.tensor(rng.normal(size=(5, el.n_vertices)))
    lam = torch.tensor(rng.normal(size=(5, 3, el.n)))
    w = torch.tensor(rng.uniform(0.5, 2.0, el.n))
    rho = torch.tensor(rng.normal(size=(5, el.n_vertices)))
    assert torch.allclose(grid.grad(x, out=torch.empty_like(lam)), sparse.grad(x), atol=1e-12)
    for weight, plus in ((None, None), (w, rho)):
        assert torch.allclose(grid.grad_adjoint(lam, weight, out=torch.empty_like(x), plus=plus),
                              sparse.grad_adjoint(lam, weight, plus=plus), atol=1e-12)
    # <G x, lam> = <x, G^T lam>: the adjoint is the transpose, border rows included.
    assert float((grid.grad(x) * lam).sum()) == pytest.approx(float((x * grid.grad_adjoint(lam)).sum()), rel=1e-12)


def test_a_grid_solve_equals_the_sparse_solve_to_round_off():
    """The same urban 5-label problem by slicing and by CSR products: equal to float32 round-off."""
    shape = (9, 8, 7)
    el = grid_elements(shape, "cpu")
    z = np.indices(shape)[2].reshape(-1)
    g = torch.Generator().manual_seed(3)
    rho = torch.randn(el.n_vertices, 5, generator=g) * 0.5
    rho[:, 1] += torch.tensor(np.where(z < 3, -1.0, 1.0), dtype=torch.float32)
    runs = [solve(e, rho, _urban_bank(), 150, tol_gap=0, tol_energy=0, check_every=50) for e in (el, _sparse(el))]
    grid, sparse = runs
    assert grid.iterations == sparse.iterations == 150
    assert (grid.state.x - sparse.state.x).abs().max() < 2e-6
    assert (grid.state.y - sparse.state.y).abs().max() < 4e-6
    assert grid.energy == pytest.approx(sparse.energy, rel=1e-5) and grid.gap == pytest.approx(sparse.gap, abs=1e-6)


def test_the_in_place_prox_is_the_moreau_residual_of_the_projection(rng):
    shapes = [ball(0.6, (0, 0, -0.3)), cylinder(1.0, 0.3, (0, 0, -0.25)), cylinder(0.3, 1.0), ball(1.0),
              ball(0.5, (0.1, -0.2, 0.0))]
    bank = ShapeBank(shapes, "cpu", torch.float64)
    q = torch.tensor(rng.normal(0, 1, (len(shapes), 3, 400)))
    q[:, :, :5] = 0.0                                          # zero vectors stay zero
    t = 0.5
    w = q / t
    bank.project_(w)
    prox = q.clone()
    bank.prox_(prox, t)
    assert torch.allclose(prox, q - t * w, atol=1e-12)


def test_simplex_projection_into_itself_equals_the_copy(rng):
    v = torch.tensor(rng.normal(0, 2, (5, 200)), dtype=torch.float64)
    v[:, :3] = 0.7                                            # ties
    copy = project_simplex(v)
    assert project_simplex(v, out=v) is v and torch.equal(v, copy)
    assert torch.allclose(copy.sum(0), torch.ones(200, dtype=torch.float64))


def test_a_coarse_state_prolongs_to_a_fine_one_that_keeps_the_constraint_and_the_data(rng):
    """Cells twice as large: their data sum the children's / 4, and a coarse state with grad x = A y
    becomes a fine one with grad x = A y (x copied, y on the block faces)."""
    from hifi3d.core.fusion.grid import coarse_costs, coarse_shape, prolong_state
    from hifi3d.core.fusion.solver import SolverState

    shape = (7, 6, 5)
    coarse = coarse_shape(shape)
    assert coarse == (4, 3, 3)
    rho = rng.normal(size=(int(np.prod(shape)), 5)).astype(np.float32)
    rc = coarse_costs(rho, shape)
    assert rc.shape == (36, 5) and np.allclose(rc.sum(0), rho.sum(0) / 4, atol=1e-4)
    assert np.allclose(rc[0], rho.reshape(*shape, 5)[:2, :2, :2].sum((0, 1, 2)) / 4, atol=1e-5)

    bank = ShapeBank(pair_shapes(LABELS, URBAN_PRIORS, 0.3), "cpu")          # every pair: A A^T = 5 I - 1 1^T
    M = incidence(5, bank.order, "cpu")
    labels = torch.tensor(rng.integers(0, 5, int(np.prod(coarse))))
    x = torch.nn.functional.one_hot(labels, 5).float()
    ops = _Operators(grid_elements(coarse, "cpu"), M)
    y = ops.jumps_adjoint(ops.grad(x.T.contiguous())) / 5
    assert torch.allclose(ops.residual_(ops.grad(x.T.contiguous()), y), torch.zeros(1), atol=1e-6)
    fine = prolong_state(SolverState(x, y, torch.zeros(5, 3, x.shape[0])), shape)
    assert fine.x.shape == (210, 5) and torch.equal(fine.x.reshape(*shape, 5)[1, 3, 4], x.reshape(*coarse, 5)[0, 1, 2])
    fine_ops = _Operators(grid_elements(shape, "cpu"), M)
    residual = fine_ops.residual_(fine_ops.grad(fine.x.T.contiguous()), fine.y)
    assert residual.abs().max() < 1e-6 and fine.y.abs().sum() > 0
