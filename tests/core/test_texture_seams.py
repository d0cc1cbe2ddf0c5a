"""Texture seams: texel pairs across UV seams, the seam-coupled gradient, surface-continuous content."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hifi3d.core.texture.layout import seam_pairs, uv_layout  # noqa: E402
from hifi3d.core.texture.variational import ChartGradient  # noqa: E402
from hifi3d.core.training.texture_scenes import solid_texture  # noqa: E402
from hifi3d.core.types import TriMesh  # noqa: E402


def split_quad(size: int) -> TriMesh:
    """The unit quad as two charts: its left and right halves side by side in UV, the right half's
    image moved down, so the shared edge x = 0 is a seam."""
    v = np.array([[-.5, -.5, 0], [0, -.5, 0], [.5, -.5, 0], [-.5, .5, 0], [0, .5, 0], [.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]])
    uv = np.zeros((4, 3, 2))
    for k, face in enumerate(f):
        p = v[face, :2] + 0.5                       # x, y in [0, 1]
        left = k < 2
        uv[k] = np.stack([0.05 + 0.8 * p[:, 0] if left else 0.55 + 0.8 * (p[:, 0] - 0.5),
                          0.5 + 0.45 * p[:, 1] if left else 0.05 + 0.45 * p[:, 1]], 1)
    return TriMesh(v, f, uv)


def test_seam_pairs_join_the_texels_of_a_shared_edge():
    size = 64
    mesh = split_quad(size)
    pairs = seam_pairs(mesh, size)
    assert len(pairs) >= 0.45 * size                 # about one pair per texel along the 0.45-long seam
    y, x = np.divmod(pairs, size)
    # One end on the left chart's right border (u = 0.45), the other on the right chart's left border (u = 0.55).
    u = (x + 0.5) / size
    assert np.all(np.abs(np.sort(u, axis=1) - [0.45, 0.55]) <= 1.0 / size)
    # The same height along the edge: v in the left chart is the right chart's v + 0.45.
    v = 1 - (y + 0.5) / size
    left = np.argmin(u, axis=1)
    dv = v[np.arange(len(v)), left] - v[np.arange(len(v)), 1 - left]
    assert np.all(np.abs(dv - 0.45) <= 1.0 / size)
    lay = uv_layout(mesh, size)
    assert lay.mask.reshape(-1)[pairs].all()         # both ends are unknowns of the solve
    # A mesh without seams has none.
    one = TriMesh(mesh.vertices, mesh.faces, (mesh.vertices[:, :2] + 0.5)[mesh.faces])
    assert len(seam_pairs(one, size)) == 0


def _split_quad_gradient(size):
    """The layout of :func:`split_quad` and its seam-coupled gradient."""
    lay = uv_layout(split_quad(size), size)
    return lay, ChartGradient(torch.from_numpy(lay.same_chart_right())[None, None],
                              torch.from_numpy(lay.same_chart_down())[None, None], torch.from_numpy(lay.seams))


def test_seam_gradient_is_minus_the_adjoint_of_its_divergence():
    size = 32
    _, D = _split_quad_gradient(size)
    g = torch.Generator().manual_seed(0)
    t = torch.rand((1, 3, size, size), generator=g, dtype=torch.float64)
    gi, gs = D.grad(t)
    # div acts on fields that vanish off the same-chart pairs (as the gradient's do)
    p = torch.rand(gi.shape, generator=g, dtype=torch.float64) * D.mask
    ps = torch.rand(gs.shape, generator=g, dtype=torch.float64)
    lhs = float((gi * p).sum() + (gs * ps).sum())
    rhs = -float((t * D.div(p, ps)).sum())
    assert lhs == pytest.approx(rhs, rel=1e-5)
    # ∇ᵀ∇ ≼ 2·diag(degree), the bound the per-texel steps rely on, also for the worst direction.
    deg = D.degree()
    v = torch.rand((1, 3, size, size), generator=g)
    for _ in range(100):
        v = -D.div(*D.grad(v)) / (2 * deg).clamp_min(1)
        v = v / v.norm()
    for w in (v, torch.rand((1, 3, size, size), generator=g)):
        assert float((-D.div(*D.grad(w)) * w).sum()) <= float((2 * deg * w * w).sum()) * (1 + 1e-5)


def test_tv_solver_matches_the_plain_condat_vu_iteration():
    """The solver's in-place, buffered iteration is the textbook one, written out of place here."""
    import scipy.sparse as sp

    from hifi3d.core.texture.network import SparseViews
    from hifi3d.core.texture.variational import DUAL_STEP, solve_tv

    size = 32
    lay, D = _split_quad_gradient(size)
    rng = np.random.default_rng(5)
    texels = np.flatnonzero(lay.mask)
    rows = 400
    A = sp.csr_matrix((rng.random(rows * 6), (np.repeat(np.arange(rows), 6), rng.choice(texels, rows * 6))),
                      shape=(rows, size * size), dtype=np.float32)
    A = sp.diags(1 / np.asarray(A.sum(1)).ravel()) @ A
    views = SparseViews(A.tocsr().astype(np.float32), rng.uniform(0.5, 1, rows).astype(np.float32),
                        rng.random((rows, 3)).astype(np.float32), (1, size, size))
    t0 = torch.rand((1, 3, size, size), generator=torch.Generator().manual_seed(1))
    lam, iterations = 0.02, 12
    out = solve_tv(views, t0, D, lam, iterations, tol=0.0)

    omega = views.omega
    sigma = DUAL_STEP * float(omega[omega > 0].mean())
    tau = 0.99 / (0.5 * omega + 2 * sigma * D.degree()).clamp_min(1e-12)
    t, t_bar = t0.clone(), t0.clone()
    p, ps = torch.zeros_like(D.grad(t)[0]), torch.zeros_like(D.grad(t)[1])
    for _ in range(iterations):
        gi, gs = D.grad(t_bar)
        p = p + sigma * gi
        p = p / torch.clamp(p.square().sum((1, 2), keepdim=True).sqrt() / lam, min=1.0)
        ps = ps + sigma * gs
        ps = ps / torch.clamp(ps.square().sum(1, keepdim=True).sqrt() / lam, min=1.0)
        t_new = (t - tau * (views.data_grad(t) - D.div(p, ps))).clamp(0, 1)
        t_bar, t = 2 * t_new - t, t_new
    assert float((out - t).abs().max()) < 1e-5
    assert float((out - t0).abs().max()) > 0.01            # it moved


def test_solid_texture_is_continuous_across_seams():
    size = 64
    mesh = split_quad(size)
    tex = solid_texture(mesh, size, seed=3)
    assert tex.shape == (size, size, 3) and 0 <= tex.min() and tex.max() <= 1
    pairs = uv_layout(mesh, size).seams
    flat = tex.reshape(-1, 3)
    across = np.abs(flat[pairs[:, 0]] - flat[pairs[:, 1]]).mean()
    shuffled = np.abs(flat[pairs[:, 0]] - flat[np.random.default_rng(0).permutation(pairs[:, 1])]).mean()
    inside = uv_layout(mesh, size).inside
    neighbours = np.abs(np.diff(tex, axis=1))[inside[:, 1:] & inside[:, :-1]].mean()
    assert across < 0.5 * shuffled and across < 2 * neighbours   # as smooth as within a chart


def test_only_seams_the_photos_show_continuous_are_coupled():
    from hifi3d.core.texture.layout import agreeing_seams

    size = 64
    mesh = split_quad(size)
    lay = uv_layout(mesh, size)
    surface = solid_texture(mesh, size, seed=4)
    # An image that ignores the surface: the right chart (u > 0.5) shows another pattern, so the
    # texture jumps along the seam as a photo wrapped over a UV layout does.
    right = np.arange(size)[None, :] >= size // 2
    wrapped = np.where(right[..., None], solid_texture(mesh, size, seed=9), surface)
    kept = {name: len(agreeing_seams(lay.seams, tex, lay.inside)) / len(lay.seams)
            for name, tex in (("surface", surface), ("wrapped", wrapped))}
    assert kept["surface"] > 0.9 and kept["wrapped"] < kept["surface"] - 0.1, kept
