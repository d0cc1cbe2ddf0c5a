"""The narrow-band grid: a band solve with the cells outside it fixed, against the full fine grid."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)   # shared cores: threads only add contention in tests

from hifi3d.core import InputError  # noqa: E402
from hifi3d.core.fusion import FusionSettings, fuse  # noqa: E402
from hifi3d.core.fusion.grid import (band_elements, brick_elements, coarse_shape, grid_elements,  # noqa: E402
                                     prolong_state, prolong_to_bricks)
from hifi3d.core.fusion.solver import SolverState, _BrickGradient, _SparseGradient, solve  # noqa: E402
from hifi3d.core.fusion.wulff import URBAN_PRIORS, ShapeBank, pair_shapes, redundant_pairs  # noqa: E402
from hifi3d.core.synth.primitive_views import box_on_ground  # noqa: E402

LABELS = ["free", "ground", "building", "roof", "vegetation"]
SHAPE = (9, 8, 7)


def _bank():
    shapes = pair_shapes(LABELS, URBAN_PRIORS, 0.3)
    return ShapeBank(shapes, "cpu", skip=redundant_pairs(shapes, len(LABELS)))


def _layered_costs():
    """Ground under z = 3, free above, noise: a plane the solver must find."""
    z = np.indices(SHAPE)[2].reshape(-1)
    g = torch.Generator().manual_seed(5)
    rho = torch.randn(int(np.prod(SHAPE)), 5, generator=g) * 0.5
    rho[:, 1] += torch.tensor(np.where(z < 3, -1.0, 1.0), dtype=torch.float32)
    return rho, z


def test_a_band_over_every_cell_is_the_full_grid_solve():
    rho, _ = _layered_costs()
    el, vertices, cells = band_elements(SHAPE, torch.arange(rho.shape[0]))
    assert not el.fixed.any() and torch.equal(vertices, cells) and el.n == rho.shape[0]
    grid, band = (solve(e, rho, _bank(), 150, tol_gap=0, tol_energy=0, check_every=50)
                  for e in (grid_elements(SHAPE, "cpu"), el))
    assert (grid.state.x - band.state.x).abs().max() < 2e-6
    assert band.energy == pytest.approx(grid.energy, rel=1e-5) and band.gap == pytest.approx(grid.gap, abs=1e-6)


def test_cells_outside_the_band_stay_fixed_and_the_band_reaches_the_full_solution():
    """Fixed at the full solve's own values, a band around the plane comes back to that solution, and
    the dual bound (fixed cells at their value) closes on the band's energy."""
    rho, z = _layered_costs()
    bank = _bank()
    full = solve(grid_elements(SHAPE, "cpu"), rho, bank, 600, tol_gap=1e-5, tol_energy=0)
    free = torch.tensor(np.flatnonzero((z >= 1) & (z <= 4)))
    el, vertices, cells = band_elements(SHAPE, free)
    start = full.state.x[vertices].clone()
    start[~el.fixed] = 1.0 / 5
    fixed_rho = rho[vertices] * (~el.fixed)[:, None]     # the fixed cells' data add a constant
    state = SolverState(start, torch.zeros(len(bank.order), 3, el.n),
                        torch.zeros(5, 3, el.n))
    band = solve(el, fixed_rho, bank, 600, state, tol_gap=1e-5, tol_energy=0)
    assert torch.equal(band.state.x[el.fixed], start[el.fixed])
    assert (band.state.x - full.state.x[vertices]).abs().max() < 0.02
    assert 0 <= band.gap < 1e-4


@pytest.mark.parametrize("size", [3, 4])
def test_the_band_in_bricks_is_the_sparse_band_solve(size):
    """Sliced in bricks (which overhang the lattice: 13 x 11 x 10 cells), a band around the plane takes
    the sparse stencil's steps to round-off, fixed cells and energy included."""
    shape = (13, 11, 10)
    z = np.indices(shape)[2].reshape(-1)
    g = torch.Generator().manual_seed(7)
    n = int(np.prod(shape))
    rho = torch.randn(n, 5, generator=g) * 0.5
    rho[:, 1] += torch.tensor(np.where(z < 4, -1.0, 1.0), dtype=torch.float32)
    coarse = coarse_shape(shape)
    m, bank = int(np.prod(coarse)), _bank()
    state = SolverState(torch.softmax(torch.randn(m, 5, generator=g), 1),
                        torch.randn(len(bank.order), 3, m, generator=g) * 0.1, torch.randn(5, 3, m, generator=g) * 0.1)
    free = torch.tensor(np.flatnonzero((z >= 2) & (z <= 5)))
    band = torch.zeros(n, 1)
    band[free] = 1
    el, vertices, cells = band_elements(shape, free)
    bricks, gid, at = brick_elements(shape, free, size)
    assert torch.equal(gid[at], cells) and bricks.n > el.n
    sparse = solve(el, (rho * band)[vertices], bank, 150, prolong_state(state, shape, vertices, cells),
                   tol_gap=0, tol_energy=0, check_every=50)
    sliced = solve(bricks, (rho * band)[gid] * (~bricks.fixed)[:, None], bank, 150,
                   prolong_to_bricks(state, shape, gid, at), tol_gap=0, tol_energy=0, check_every=50)
    live = ~bricks.fixed
    assert torch.equal(torch.sort(gid[live]).values, free)
    at_vertex = torch.searchsorted(vertices, gid[live])
    assert (sliced.state.x[live] - sparse.state.x[at_vertex]).abs().max() < 2e-6
    assert (sliced.state.y[:, :, at] - sparse.state.y).abs().max() < 2e-6
    assert sliced.energy == pytest.approx(sparse.energy, rel=1e-5) and sliced.gap == pytest.approx(sparse.gap, abs=1e-6)


@pytest.mark.parametrize("size", [3, 4])
def test_the_brick_differences_are_the_sparse_stencil(size):
    """The bricks' flat differences with their last layer redone are the sparse stencil's (masked: at every
    cell; unmasked, as the iteration takes them: at every element, its border zero), and so is the adjoint
    of a field that is 0 off the elements; the lattice's border (13 x 11 x 10, bricks overhanging it)
    included, where an element's missing difference may hold a dual."""
    shape = (13, 11, 10)
    z = np.indices(shape)[2].reshape(-1)
    free = torch.tensor(np.flatnonzero(((z >= 2) & (z <= 5)) | (np.arange(z.size) % 17 == 0)))
    el, _, _ = brick_elements(shape, free, size)
    bricks, sparse = _BrickGradient(el.bricks), _SparseGradient(el)
    g = torch.Generator().manual_seed(3)
    x = torch.rand(5, el.n, generator=g)
    w = torch.randn(5, 3, el.n, generator=g) * bricks.elements
    plus = torch.randn(5, el.n, generator=g)
    assert len(bricks.border) > 0 and not bricks.elements.all()
    expected = sparse.apply(x)
    assert torch.allclose(bricks.apply(x), expected, atol=1e-6)
    assert torch.allclose(bricks.differences(x)[:, :, bricks.elements], expected[:, :, bricks.elements], atol=1e-6)
    assert torch.allclose(bricks.adjoint(w, plus=plus), sparse.adjoint(w, plus=plus), atol=1e-6)


def test_a_partial_prolongation_is_the_full_one_at_those_cells(rng):
    coarse = coarse_shape(SHAPE)
    n, m = int(np.prod(SHAPE)), int(np.prod(coarse))
    sizes = ((m, 5), (4, 3, m), (5, 3, m))
    state = SolverState(*(torch.tensor(rng.normal(size=s), dtype=torch.float32) for s in sizes))
    full = prolong_state(state, SHAPE)
    vertices, elements = torch.tensor([0, 7, 100, n - 1]), torch.tensor([3, 50, n - 2])
    part = prolong_state(state, SHAPE, vertices, elements)
    assert torch.equal(part.x, full.x[vertices]) and torch.equal(part.y, full.y[:, :, elements])
    assert torch.equal(part.lam, full.lam[:, :, elements])


@pytest.fixture(scope="module")
def box_fusions():
    views = box_on_ground(8, 64, 48, depth_noise=0.005, wrong_class_fraction=0.1, seed=1)
    small = dict(resolution=4000, bounds=((-2.2, -2.2, -0.5), (2.2, 2.2, 2.0)), iterations=200, labels="volume")
    return {d: fuse(views, FusionSettings(discretisation=d, **small)) for d in ("grid", "band")}


def test_the_band_extracts_the_full_grids_surface_within_a_cell(box_fusions):
    from scipy.spatial import cKDTree

    grid, band = box_fusions["grid"], box_fusions["band"]
    h = grid.info["cell_size"]
    assert band.is_watertight() and band.info["h_min"] == pytest.approx(h)
    assert band.info["h_max"] == pytest.approx(2 * h)
    assert band.info["elements"] < grid.info["elements"] and band.info["unknowns"] < grid.info["unknowns"]
    assert 0 < band.info["band_share"] < 0.8
    d, idx = cKDTree(grid.vertices[grid.faces].mean(1)).query(band.vertices[band.faces].mean(1))
    assert np.percentile(d, 99) < h
    assert (grid.face_labels[idx] == band.face_labels).mean() > 0.97


def test_the_band_stops_within_the_grids_fine_iterations(box_fusions):
    """The band's gap is relative to the whole lattice's energy (the fixed cells' included), as the grid's
    is: relative to the band's own energy alone it reads larger and the finest level runs 1.5x as long
    (75 against 50 here; the gap is checked every 25 iterations). ``iterations`` counts the finest
    level on both, ``coarse_iterations`` the levels under it."""
    grid, band = box_fusions["grid"], box_fusions["band"]
    assert band.info["iterations"] == band.info["levels"][-1]["iterations"]
    assert band.info["coarse_iterations"] > band.info["levels"][0]["iterations"]    # its own warm start's too
    assert band.info["iterations"] < 1.5 * grid.info["iterations"]


@pytest.mark.parametrize("bad, word", [(dict(band_levels=0), "band_levels"), (dict(band_cells=-1), "band_cells"),
                                       (dict(band_cells=1.5), "band_cells"), (dict(band_share=0.4), "band_share"),
                                       (dict(prior_model="non-metric"), "prior_model")])
def test_bad_band_settings_are_refused_by_name(bad, word):
    with pytest.raises(InputError, match=word):
        FusionSettings(discretisation="band", **bad).validate()


def test_the_cpu_time_is_reported_per_stage(box_fusions):
    grid, band = (box_fusions[d].info["stage_cpu_seconds"] for d in ("grid", "band"))
    shared = {"data term", "coarser solves", "finest solve", "extraction", "smoothing", "decimation", "other"}
    assert set(grid) == shared and set(band) == shared | {"band set-up"}
    assert all(v >= -0.01 for v in (*grid.values(), *band.values()))
    assert band["finest solve"] > 0 and grid["finest solve"] > 0 and band["band set-up"] > 0
