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
    assert (grid.state.x - sparse.state.x).abs().max() < 1e-5
    assert (grid.state.y - sparse.state.y).abs().max() < 1e-5
    assert grid.energy == pytest.approx(sparse.energy, rel=1e-5) and grid.gap == pytest.approx(sparse.gap, abs=1e-5)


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
