"""Texture SR core: rasteriser, operator adjoint, UV layout, super-resolution of a shifted-view quad."""
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

torch = pytest.importorskip("torch")

from hifi3d.core.errors import InputError  # noqa: E402
from hifi3d.core.colour import decode_curve, encode_curve, linear_to_srgb  # noqa: E402
from hifi3d.core.synth.textures import procedural_texture  # noqa: E402
from hifi3d.core.texture import TextureSettings, super_resolve  # noqa: E402
from hifi3d.core.texture.formation import (EDGE_WEIGHT, BlackmanHarris, build_view_operator, rasterize_view,  # noqa: E402
                                           render_view)
from hifi3d.core.texture.layout import push_pull, uv_layout, xatlas_unwrap  # noqa: E402
from hifi3d.core.texture.network import srgb_decode, srgb_encode  # noqa: E402
from hifi3d.core.texture.raster import rasterize  # noqa: E402
from hifi3d.core.types import Camera, TriMesh, View, look_at  # noqa: E402


def quad(uv=True) -> TriMesh:
    v = np.array([[-.5, -.5, 0], [.5, -.5, 0], [.5, .5, 0], [-.5, .5, 0]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    return TriMesh(v, f, (v[:, :2] + 0.5)[f] if uv else None)


def frontal_camera(texels: int, scale: int, dx=0.0, dy=0.0) -> Camera:
    """Looks at the unit quad from z = 2; one pixel covers ``scale`` texels of a ``texels``² texture."""
    w = texels // scale + 4
    f = 2.0 * texels / scale
    return Camera(np.array([[f, 0, (w - 1) / 2 + dx], [0, f, (w - 1) / 2 + dy], [0, 0, 1]]),
                  look_at(np.array([0, 0, 2.0]), np.zeros(3), up=(0, 1, 0)), w, w)


def psnr(a, b, mask):
    err = ((np.round(linear_to_srgb(a, clip=True) * 255) - np.round(linear_to_srgb(b, clip=True) * 255)) ** 2)[mask].mean()
    return 10 * np.log10(255 ** 2 / err)


def test_rasteriser_depth_test_and_perspective_barycentrics():
    # Two overlapping triangles: the nearer one wins; barycentrics interpolate 1/z correctly.
    xy = np.array([[0, 0], [20, 0], [0, 20], [0, 0], [20, 0], [0, 20]], float)
    z = np.array([1, 1, 1, 2, 2, 2], float)
    ras = rasterize(xy, z, np.array([[3, 4, 5], [0, 1, 2]]), 24, 24)
    assert ras.face[5, 5] == 1 and ras.depth[5, 5] == pytest.approx(1.0)
    assert not ras.hit[20, 20]
    # A single triangle with depths 1 and 3: at the screen midpoint of the edge, depth = 1.5.
    ras = rasterize(np.array([[0, 0], [20, 0], [0, 20]], float), np.array([1.0, 3.0, 1.0]),
                    np.array([[0, 1, 2]]), 24, 24)
    assert ras.depth[0, 10] == pytest.approx(1.5, rel=1e-5)
    assert ras.bary[0, 10] == pytest.approx([0.75, 0.25, 0.0], abs=1e-6)


def test_operator_orientation_and_adjoint(rng):
    mesh, size = quad(), 32
    cam = frontal_camera(size, 2)
    op = build_view_operator(mesh, cam, size, 2)
    tex = np.zeros((size, size), np.float32)
    tex[:size // 2] = 1.0                           # top half of the image = v > 0.5 = world +y
    img = np.zeros(cam.height * cam.width, np.float32)
    img[op.pixels] = op.A @ tex.reshape(-1)
    img = img.reshape(cam.height, cam.width)
    assert img[5, cam.width // 2] == pytest.approx(1.0) and img[-6, cam.width // 2] == pytest.approx(0.0)
    assert np.allclose(op.A.sum(1), 1.0, atol=1e-5)          # each LR pixel averages texels
    x = rng.random(size * size).astype(np.float32)
    y = rng.random(op.A.shape[0]).astype(np.float32)
    lhs, rhs = float((op.A @ x) @ y), float(x @ (op.A.T @ y))
    assert abs(lhs - rhs) <= 1e-5 * np.linalg.norm(op.A @ x) * np.linalg.norm(y)


@pytest.mark.parametrize("q", [2, 4])
def test_a_slanted_plane_keeps_its_pixels_but_an_occluding_step_is_cut(q):
    # The quad turned 60 degrees about x, 20 pixels wide and 10 high in the photo: neighbouring
    # samples differ in depth by over 1 % of z even at q = 4, yet no pixel inside is an occlusion edge.
    tilt = np.radians(60)
    rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    base = quad()
    slanted = TriMesh(base.vertices @ rot.T.astype(np.float32), base.faces, base.uv)
    cam = Camera(np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]]),
                 look_at(np.array([0, 0, 2.0]), np.zeros(3), up=(0, 1, 0)), 32, 32)
    ras, _ = rasterize_view(slanted, cam)
    inside = binary_erosion(ras.hit, iterations=3)   # clear of the silhouette's own band
    op = build_view_operator(slanted, cam, 64, q)
    valid = np.zeros(32 * 32, bool)
    valid[op.pixels] = True
    assert inside.sum() > 40 and valid.reshape(32, 32)[inside].all()
    # A small square 0.3 in front of the quad's middle: the pixels across its outline are dropped
    # or, next to it, count for EDGE_WEIGHT of the others.
    square = base.vertices * np.float32(0.3) + np.float32([0, 0, 0.3])
    both = TriMesh(np.concatenate([base.vertices, square]), np.concatenate([base.faces, base.faces + 4]),
                   np.concatenate([base.uv, base.uv]))
    op = build_view_operator(both, frontal_camera(64, 2), 64, q)
    weight = np.zeros(op.shape[0] * op.shape[1], np.float32)
    weight[op.pixels] = op.weight
    weight = weight.reshape(op.shape)
    c = op.shape[0] // 2
    edge = int(c + 0.15 * 64 / 1.7)   # the square's outline at depth 1.7 (f = 64 pixels)
    assert weight[c, c] > 0.99 and weight[c, c + 10] > 0.99
    assert weight[c, edge] <= EDGE_WEIGHT and weight[c, 2 * c - edge] <= EDGE_WEIGHT


def _lat_long_sphere(rings=24, segments=48) -> TriMesh:
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    ring = 0.5 * np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    idx = np.arange(len(ring)).reshape(rings - 1, segments)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    n = len(ring)
    caps = [np.stack([np.full(segments, n), idx[0, (np.arange(segments) + 1) % segments], idx[0]], 1),
            np.stack([np.full(segments, n + 1), idx[-1], idx[-1, (np.arange(segments) + 1) % segments]], 1)]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)] + caps)
    return TriMesh(np.concatenate([ring, [[0, 0, 0.5], [0, 0, -0.5]]]).astype(np.float32), faces)


@pytest.mark.parametrize("blur", [0.0, "window"])
def test_a_smooth_silhouette_keeps_its_pixels(blur):
    # A small view of a sphere (48 pixels across, x4): inverse depth bends fast towards the silhouette,
    # which the depth-jump test reads as an occlusion edge, yet every sample there reads the sphere
    # itself, so the pixels keep their rows. (Dropping them cost 1.1-1.6 dB on Cycles views.)
    from hifi3d.core.texture.formation import GRAZING_DEG, BlackmanHarris, blur_reach

    blur = BlackmanHarris(1.5) if blur == "window" else blur
    mesh = xatlas_unwrap(_lat_long_sphere(), 256, padding=4)
    w = 60
    f = (w / 2) / np.tan(np.arcsin(1 / 2.4) * 1.05)
    cam = Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (w - 1) / 2], [0, 0, 1]]),
                 look_at(np.array([0.3, -0.4, 1.1]) / np.linalg.norm([0.3, -0.4, 1.1]) * 1.2, np.zeros(3),
                         up=(0, 0, 1)), w, w)
    q = 4
    op = build_view_operator(mesh, cam, 256, q, blur=blur)
    ras, _ = rasterize_view(mesh, cam.scaled(q))
    on = ras.hit.reshape(w, q, w, q).all(axis=(1, 3))
    reach = blur_reach(blur)
    if reach:
        on = binary_erosion(on, np.ones((2 * reach + 1,) * 2, bool), border_value=0)
    # Rays against the sphere's normals at the pixel centres: the grazing ones are left out on purpose.
    ys, xs = np.nonzero(on)
    rays = np.linalg.solve(cam.K, np.stack([xs, ys, np.ones_like(xs)]).astype(float)).T
    rays = rays @ cam.world_from_camera[:3, :3].T
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    o = cam.center
    t = -(rays @ o) - np.sqrt(np.maximum((rays @ o) ** 2 - (o @ o - 0.25), 0))
    cos = np.abs(np.einsum("ij,ij->i", rays, (o + t[:, None] * rays) / 0.5))
    expected = int((cos > np.cos(np.radians(GRAZING_DEG - 2))).sum())
    assert on.sum() > 1000 and len(op.pixels) >= expected


def test_uv_layout_gutter_and_push_pull():
    mesh = quad()
    mesh.uv = mesh.uv * 0.5 + 0.25                   # one chart in the middle of the texture
    lay = uv_layout(mesh, 32)
    assert lay.inside.sum() == 16 * 16
    assert lay.mask.sum() > lay.inside.sum()         # gutter texels around the chart
    tex = np.zeros((32, 32, 3), np.float32)
    tex[lay.inside] = 0.7
    filled = push_pull(tex, lay.inside)
    assert np.allclose(filled, 0.7, atol=1e-6)       # nothing outside reads background


def test_xatlas_unwrap_keeps_face_order():
    from scipy.spatial import ConvexHull

    k = np.arange(300) + 0.5          # dense near one pole: face areas vary by two orders of magnitude
    phi, theta = np.arccos(1 - 2 * (k / 300) ** 2), np.pi * (1 + 5 ** 0.5) * k
    pts = np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)
    mesh = TriMesh(pts, ConvexHull(pts).simplices)
    out = xatlas_unwrap(mesh, 512, 4)
    assert out.uv.shape == (len(mesh.faces), 3, 2)
    assert out.uv.min() >= 0 and out.uv.max() <= 1
    # UV triangle areas are proportional to the 3D areas (same face order, roughly uniform texel density).
    uv_area = 0.5 * np.abs(np.cross(out.uv[:, 1] - out.uv[:, 0], out.uv[:, 2] - out.uv[:, 0]))
    assert np.corrcoef(uv_area, mesh.face_areas())[0, 1] > 0.7
    lay = uv_layout(out, 512)
    assert 0.2 < lay.inside.mean() < 0.9


def _shifted_views(gt, size, scale):
    mesh = quad()
    shifts = [(0, 0), (0.5, 0), (0, 0.5), (0.5, 0.5)]
    return mesh, [View(str(i), c, image=render_view(mesh, c, gt, 8))
                  for i, c in enumerate(frontal_camera(size, scale, dx, dy) for dx, dy in shifts)]


def test_shifted_views_super_resolve_above_bicubic():
    torch.set_num_threads(1)
    size, scale = 64, 4
    gt = procedural_texture(size, 3, "text")
    mesh, views = _shifted_views(gt, size, scale)
    mask = np.zeros((size, size), bool)
    mask[2 * scale:-2 * scale, 2 * scale:-2 * scale] = True
    blend = super_resolve(mesh, views, size, "blend")
    assert blend.scale == pytest.approx(4.0, rel=0.05)
    assert blend.observed[mask].all()
    tv = super_resolve(mesh, views, size, "variational")
    # Four half-pixel-shifted views at x4: the TV solution gains ≥ 0.8 dB over blend + bicubic.
    assert psnr(tv.texture, gt, mask) > psnr(blend.texture, gt, mask) + 0.8
    learned = super_resolve(mesh, views, size, "learned")
    assert psnr(learned.texture, gt, mask) > psnr(blend.texture, gt, mask) + 0.8


def test_bad_input_raises_input_error():
    size, scale = 64, 4
    gt = procedural_texture(size, 1)
    mesh, views = _shifted_views(gt, size, scale)
    with pytest.raises(InputError, match="method 'magic'"):
        super_resolve(mesh, views, size, "magic")
    with pytest.raises(InputError, match="no photo"):
        super_resolve(mesh, [View("a", views[0].camera)], size, "blend")
    with pytest.raises(InputError, match="camera is"):
        super_resolve(mesh, [View("a", views[0].camera, image=np.zeros((3, 3, 3), np.float32))], size, "blend")
    with pytest.raises(InputError, match="already resolve"):
        super_resolve(mesh, views, 16, "blend")
    with pytest.raises(InputError, match=r"see too little.*x64.*texture size of about 64"):   # a pixel spans 64² texels
        super_resolve(mesh, views, 1024, "blend")
    collapsed = TriMesh(mesh.vertices, mesh.faces, np.full_like(mesh.uv, 0.5))
    with pytest.raises(InputError, match="UV map has no area"):
        super_resolve(collapsed, views, size, "blend")
    flat = TriMesh(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(InputError, match="zero surface area"):
        super_resolve(flat, views, size, "blend")
    fan = TriMesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], np.float32),
                  np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]]))
    with pytest.raises(InputError, match="non-manifold"):
        super_resolve(fan, views, size, "blend")
    pose = look_at(np.array([0, 0, 2.0]), np.array([0, 0, 4.0]), up=(0, 1, 0))
    away = View("away", Camera(views[0].camera.K, pose, views[0].camera.width, views[0].camera.height),
                image=views[0].image)
    with pytest.raises(InputError, match="none of the 1 views sees"):
        super_resolve(mesh, [away], size, "blend")


def test_learned_network_is_view_order_invariant_and_tiles_exactly():
    """The MVSR + Refiner only sums over views, and tiled inference (halo) equals the untiled pass."""
    from hifi3d.core.texture.formation import StackedOperator
    from hifi3d.core.texture.network import MVSR, SparseViews

    torch.manual_seed(0)
    size, scale = 192, 4
    gt = procedural_texture(size, 5)
    mesh, views = _shifted_views(gt, size, scale)
    ops = [build_view_operator(mesh, v.camera, size, scale, v.image) for v in views[:3]]
    model = MVSR(scale, prior=True).eval()
    for layer in (model.prior.tail, model.correction.net[-1]):   # zero-init layers: make them act
        torch.nn.init.normal_(layer.weight, std=0.05)

    def run(order, tile=None):
        st = StackedOperator.of([ops[i] for i in order])
        sv = SparseViews(st.A, st.weight, st.y, (1, size, size))
        t0 = torch.from_numpy(gt).permute(2, 0, 1)[None] * 0.5
        with torch.no_grad():
            return model.refine(t0, sv, torch.ones(1, 1, size, size), tile=tile)

    ref = run([0, 1, 2])
    assert float((ref - run([2, 0, 1])).abs().max()) < 1e-3   # float32 summation order only
    assert float((ref - run([0, 1, 2], tile=64)).abs().max()) < 1e-4


def test_conjugate_gradient_in_place_at_inference_is_the_autograd_iteration():
    from hifi3d.core.texture.network import conjugate_gradient

    g = torch.Generator().manual_seed(0)
    M = torch.rand(48, 48, generator=g, dtype=torch.float64)
    H = M @ M.T + 4 * torch.eye(48, dtype=torch.float64)

    def apply(v):                                    # one system per batch item over its (3, 4, 4) values
        return (v.reshape(2, -1) @ H).reshape(v.shape)

    b = torch.rand(2, 3, 4, 4, generator=g, dtype=torch.float64)
    x0 = torch.zeros_like(b)
    m_inv = (1 / torch.diagonal(H)).reshape(1, 3, 4, 4)
    with torch.no_grad():
        fast = conjugate_gradient(apply, b, x0, m_inv, 30)
    assert float(x0.abs().max()) == 0.0              # the start is not overwritten
    b.requires_grad_(True)
    plain = conjugate_gradient(apply, b, x0, m_inv, 30)
    torch.testing.assert_close(fast, plain.detach(), rtol=1e-8, atol=1e-10)   # rounding only
    exact = torch.linalg.solve(H, b.detach().reshape(2, -1).T).T.reshape(b.shape)
    torch.testing.assert_close(fast, exact, rtol=1e-6, atol=1e-8)
    plain.sum().backward()
    assert b.grad is not None and torch.isfinite(b.grad).all()


def test_dead_leaves_textures_have_a_natural_spectrum_and_keep_seeds():
    """Dead leaves: power spectrum ∝ f^-2..-4 like photographs; asked for by name only."""
    from hifi3d.core.synth.textures import FAMILIES

    def spectrum_slope(img):
        g = img.mean(2) - img.mean()
        power = np.abs(np.fft.fftshift(np.fft.fft2(g))) ** 2
        n = g.shape[0]
        y, x = np.mgrid[:n, :n] - n // 2
        r = np.hypot(x, y).astype(int)
        profile = np.bincount(r.ravel(), power.ravel()) / np.bincount(r.ravel())
        k = np.arange(4, n // 2)
        return np.polyfit(np.log(k), np.log(profile[k]), 1)[0]

    images = [procedural_texture(256, s, "deadleaves") for s in range(5)]
    assert all(im.dtype == np.float32 and im.min() >= 0 and im.max() <= 1 for im in images)
    assert np.array_equal(images[0], procedural_texture(256, 0, "deadleaves"))
    assert all(-4.2 < spectrum_slope(im) < -1.8 for im in images)
    assert "deadleaves" not in FAMILIES   # seeds of earlier training runs keep their families


def test_cli_leaves_out_views_without_a_photo(tmp_path):
    from hifi3d.core import ViewSet, cli, io
    from hifi3d.core.io.images import read_image

    size, scale = 64, 4
    gt = procedural_texture(size, 5)
    mesh, views = _shifted_views(gt, size, scale)
    io.write_obj(tmp_path / "quad.obj", mesh)
    blank = np.zeros((views[0].camera.height, views[0].camera.width), np.float32)     # no depth measured
    stored = [View(v.name, v.camera, depth=blank, image=v.image) for v in views]
    io.write_views_folder(tmp_path / "views", ViewSet(stored + [View("no_photo", views[0].camera, depth=blank)]))
    out = tmp_path / "t.png"
    assert cli.main(["--quiet", "texture", str(tmp_path / "quad.obj"), str(tmp_path / "views"), "--size", str(size),
                     "--method", "blend", "--output", str(out)]) == 0
    alone = super_resolve(mesh, views, size, "blend").texture
    back = read_image(out)[..., :3]
    assert back.shape == alone.shape and np.abs(back - alone).mean() < 0.005


def test_network_srgb_is_the_colour_module_curve():
    """The network's differentiable sRGB pair is core.colour's curve on tensors, with finite gradients."""
    x = np.linspace(-0.1, 1.1, 1201)
    t = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    encoded = srgb_encode(t)
    np.testing.assert_allclose(encoded.detach().numpy(), encode_curve(np.clip(x, 0.0, 1.0)), rtol=1e-12, atol=0)
    np.testing.assert_allclose(srgb_decode(t).detach().numpy(), decode_curve(x), rtol=1e-12, atol=0)
    np.testing.assert_allclose(linear_to_srgb(x, clip=True), encoded.detach().numpy(), rtol=1e-6)
    encoded.sum().backward()
    assert torch.isfinite(t.grad).all()
    assert float(t.grad[np.searchsorted(x, 0.5)]) == pytest.approx((0.5 ** (1 / 2.4 - 1)) * 1.055 / 2.4, rel=1e-3)


# -- mesh and cameras that do not agree ------------------------------------------------------------

def _block(extent=(1.0, 0.5, 0.3), n=4) -> TriMesh:
    """A box resting on z = 0 (each side an n×n grid), unwrapped: an object whose up axis matters."""
    ex = np.asarray(extent) / 2
    g = np.linspace(-1, 1, n + 1)
    A, B = np.meshgrid(g, g)
    verts, faces = [], []
    for axis in range(3):
        for sign in (-1, 1):
            others = [a for a in range(3) if a != axis]
            P = np.zeros((n + 1, n + 1, 3))
            P[..., axis] = sign
            P[..., others[0]], P[..., others[1]] = (A, B) if sign > 0 else (B, A)
            i = np.arange((n + 1) ** 2).reshape(n + 1, n + 1) + sum(len(v) for v in verts)
            verts.append(P.reshape(-1, 3))
            a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
            f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
            faces.append(f if (axis != 1) == (sign > 0) else f[:, ::-1])
    mesh = TriMesh((np.concatenate(verts) * ex + [0, 0, ex[2]]).astype(np.float32), np.concatenate(faces))
    return xatlas_unwrap(mesh, 256, 4)


def _orbit_views(mesh, n=8, width=96, depth=True, seed=0):
    rng = np.random.default_rng(seed)
    gt = procedural_texture(256, 4)
    views = []
    for k in range(n):
        a, el = 2 * np.pi * k / n + rng.uniform(-.2, .2), rng.uniform(0.3, 1.0)
        eye = np.array([0, 0, 0.15]) + 2.2 * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        f = 1.1 * width
        cam = Camera(np.array([[f, 0, (width - 1) / 2], [0, f, (width - 1) / 2], [0, 0, 1]]),
                     look_at(eye, np.array([0, 0, 0.15])), width, width)
        ras, _ = rasterize_view(mesh, cam)
        d = np.where(ras.hit, ras.depth, 0).astype(np.float32) if depth else None
        views.append(View(f"v{k}", cam, depth=d, image=render_view(mesh, cam, gt, 2)))
    return views


def _exported_y_up(mesh: TriMesh) -> TriMesh:
    """What Blender's OBJ export with its default axes (Y up, forward -Z) writes: (x, z, -y)."""
    v = mesh.vertices
    return TriMesh(np.stack([v[:, 0], v[:, 2], -v[:, 1]], 1), mesh.faces, mesh.uv)


@pytest.mark.parametrize("depth", [True, False], ids=["depth-maps", "silhouettes"])
def test_a_mesh_exported_with_y_up_is_refused_naming_the_axes(depth):
    from hifi3d.core.texture.agreement import check_agreement

    mesh = _block()
    views = _orbit_views(mesh, depth=depth)
    kept, left_out, _ = check_agreement(mesh, views)
    assert len(kept) == len(views) and not left_out
    with pytest.raises(InputError, match=r"rotated by 90 degrees about X: was it exported with Y up\? Re-export it "
                                         r"with Z up"):
        check_agreement(_exported_y_up(mesh), views)
    with pytest.raises(InputError, match=r"exported with Y up"):
        super_resolve(_exported_y_up(mesh), views, 256, "blend")


def test_views_that_see_nothing_of_the_mesh_are_left_out_by_name():
    size, scale = 64, 4
    mesh, views = _shifted_views(procedural_texture(size, 1), size, scale)
    pose = look_at(np.array([0, 0, 2.0]), np.array([0, 0, 4.0]), up=(0, 1, 0))
    away = View("away", Camera(views[0].camera.K, pose, views[0].camera.width, views[0].camera.height),
                image=views[0].image)
    settings = TextureSettings(blur=0.0)
    with_away = super_resolve(mesh, views + [away], size, "blend", settings)
    assert list(with_away.left_out) == ["away"] and "nothing of the mesh is visible" in with_away.left_out["away"]
    np.testing.assert_array_equal(with_away.texture, super_resolve(mesh, views, size, "blend", settings).texture)
    # A pose that sees the mesh where its photo shows none of it (the others agree): left out too.
    wrong = View("wrong", views[1].camera, image=np.zeros_like(views[1].image))
    left_out = super_resolve(mesh, views + [wrong], size, "blend", settings).left_out
    assert list(left_out) == ["wrong"] and "silhouette does not match" in left_out["wrong"]


# -- camera blur -----------------------------------------------------------------------------------

def test_blur_setting():
    from hifi3d.core.texture import check_blur, parse_blur

    assert parse_blur("auto") == "auto" and parse_blur("box") == 0.0 and parse_blur("Gaussian:0.75") == 0.75
    for bad, message in (("gaussian:-1", "out of range"), ("gaussian:2.5", "out of range"), ("fuzzy", "not understood"),
                         ("gaussian:", "not understood"), ("gaussian:nan", "out of range")):
        with pytest.raises(InputError, match=f"blur .*{message}"):
            parse_blur(bad)
    with pytest.raises(InputError, match="blur"):
        check_blur(-0.5)


def test_blackman_harris_setting():
    from hifi3d.core.texture import check_blur, parse_blur
    from hifi3d.core.texture.formation import BlackmanHarris

    assert parse_blur("Blackman-Harris:1.5") == BlackmanHarris(1.5) == check_blur("blackman-harris:1.5")
    for bad, message in (("blackman-harris:0", "out of range"), ("blackman-harris:-1", "out of range"),
                         ("blackman-harris:nan", "out of range"), ("blackman-harris:4", "out of range"),
                         ("blackman-harris:", "not understood"), ("blackman-harris:wide", "not understood")):
        with pytest.raises(InputError, match=f"blur .*{message}"):
            parse_blur(bad)


def _point_sampled_window(width: float, n: int):
    """Cycles' window (its filter width doubled) at n points per pixel: (first offset, weights)."""
    k = np.arange(-int(np.ceil(width * n)), n + int(np.ceil(width * n)))
    x = (k + 0.5) / n - 0.5
    z = 2 * np.pi * (x / (2 * width) + 0.5)
    w = np.where(np.abs(x) < width, 0.35875 - 0.48829 * np.cos(z) + 0.14128 * np.cos(2 * z) - 0.01168 * np.cos(3 * z), 0)
    return int(k[0]), w / w.sum()


@pytest.mark.parametrize("width", [1.5, 0.8])
def test_blackman_harris_kernel_integrates_the_window(width):
    from hifi3d.core.texture.formation import BlackmanHarris, blur_kernel, blur_reach

    kernel = BlackmanHarris(width)
    first, w = blur_kernel(kernel, 4)
    assert abs(w.sum() - 1) < 1e-6 and np.allclose(w, w[::-1], atol=1e-7) and len(w) == 4 - 2 * first
    assert -first <= 4 * blur_reach(kernel)
    fine_first, fine = _point_sampled_window(width, 4 * 64)     # 64 points per cell, summed per cell
    on = fine > 0
    cells = np.bincount((fine_first + np.flatnonzero(on)) // 64 - first, weights=fine[on], minlength=len(w))
    np.testing.assert_allclose(w, cells, atol=2e-4)
    x = (fine_first + np.arange(len(fine)) + 0.5) / 256 - 0.5
    assert abs(kernel.sigma - np.sqrt(max((fine * x * x).sum() - 1 / 12, 0))) < 1e-3     # box ⊛ Gaussian as wide


def test_blackman_harris_operator_matches_a_supersampled_window():
    """A_i t with the window against the photo filtered by Cycles' window at 16×16 point samples."""
    from hifi3d.core.texture.formation import BlackmanHarris, bilinear_taps, texel_coords

    size, q = 128, 16
    gt = procedural_texture(size, 7, "bricks")
    mesh, cam = quad(), frontal_camera(size, 4, 0.3, 0.1)
    ras, _ = rasterize_view(mesh, cam.scaled(q))
    face = ras.face.reshape(-1)
    uv = np.einsum("ij,ijk->ik", ras.bary.reshape(-1, 3), mesh.uv[np.maximum(face, 0)])
    cols, wts = bilinear_taps(*texel_coords(uv, size), size)
    img = np.where((face >= 0)[:, None], np.einsum("ij,ijk->ik", wts, gt.reshape(-1, 3)[cols]), 0)
    img = img.reshape(cam.height * q, cam.width * q, 3)
    first, w = _point_sampled_window(1.5, q)
    for axis, n in ((1, cam.width), (0, cam.height)):
        pad = [(0, 0)] * 3
        pad[axis] = (-first, len(w))
        padded = np.moveaxis(np.pad(img, pad), axis, 0)
        img = np.moveaxis(sum(wk * padded[k:k + q * n:q] for k, wk in enumerate(w)), 0, axis)
    photo = img.reshape(-1, 3)
    op = build_view_operator(mesh, cam, size, 4, None, blur=BlackmanHarris(1.5))
    box = build_view_operator(mesh, cam, size, 4)
    assert len(op.pixels) > 200
    np.testing.assert_allclose(op.A @ np.ones(size * size, np.float32), 1.0, atol=1e-5)
    err = np.abs(op.A @ gt.reshape(-1, 3) - photo[op.pixels]).mean()
    rows = np.searchsorted(box.pixels, op.pixels)
    assert err < 0.1 * np.abs(box.A @ gt.reshape(-1, 3) - photo[box.pixels])[rows].mean() and err < 2e-3


@pytest.mark.parametrize("sigma", [0.4, 1.5])
def test_blurred_operator_predicts_blurred_photos(rng, sigma):
    """A_i t against our renderer's box ⊛ Gaussian at 8×8 samples; the chain's adjoint is its transpose."""
    from hifi3d.core.texture.formation import SparseChain

    size = 128
    gt = procedural_texture(size, 6, "bricks")
    mesh, cam = quad(), frontal_camera(size, 4, 0.3, 0.1)
    photo = render_view(mesh, cam, gt, 8, blur=sigma)
    op = build_view_operator(mesh, cam, size, 4, photo, blur=sigma)
    box = build_view_operator(mesh, cam, size, 4, photo)
    assert isinstance(op.A, SparseChain) and len(op.pixels) > 200
    np.testing.assert_allclose(op.A @ np.ones(size * size, np.float32), 1.0, atol=1e-5)
    err = np.abs(op.A @ gt.reshape(-1, 3) - op.y).mean()
    rows = np.searchsorted(box.pixels, op.pixels)
    assert err < 0.2 * np.abs(box.A @ gt.reshape(-1, 3) - photo.reshape(-1, 3)[box.pixels])[rows].mean()
    x = rng.random(size * size).astype(np.float32)
    y = rng.random(op.A.shape[0]).astype(np.float32)
    assert abs(float((op.A @ x) @ y) - float(x @ (op.A.T @ y))) <= 1e-5 * np.linalg.norm(op.A @ x) * np.linalg.norm(y)

def _framed_camera(texels: int, scale: int, eye=(0.0, 0.0, 2.0), margin: int = 16) -> Camera:
    """Looks at the unit quad from ``eye``, one pixel for ``scale`` texels, with ``margin`` pixels of
    background around it."""
    w = texels // scale + 2 * margin
    f = 2.0 * texels / scale
    return Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (w - 1) / 2], [0, 0, 1]]),
                  look_at(np.array(eye), np.zeros(3), up=(0, 1, 0)), w, w)


@pytest.mark.parametrize("blur", [1.0, "window"])
def test_kernels_reaching_off_the_silhouette_keep_rows_that_predict_the_photo(blur):
    """Pixels whose kernel reaches partly off the surface keep a row (the background on the data
    side); in front of a black world the truth through them predicts the photo as well as inside."""
    from hifi3d.core.texture.formation import MIN_SHARE, BlackmanHarris, blur_reach

    blur = BlackmanHarris(1.5) if blur == "window" else blur
    size, scale = 64, 4
    gt = procedural_texture(size, 6, "bricks")
    mesh, cam = quad(), _framed_camera(size, scale)
    photo = render_view(mesh, cam, gt, 8, blur=blur)
    op = build_view_operator(mesh, cam, size, 4, photo, blur=blur)
    share = op.A @ np.ones(size * size, np.float32)
    ring = share < 0.99
    # Every pixel on the 16-pixel quad, not only those the kernel's reach keeps off its silhouette.
    assert len(op.pixels) >= 0.95 * 16 ** 2 > (16 - 2 * blur_reach(blur)) ** 2 + 40
    assert share.min() >= MIN_SHARE - 1e-4
    err = np.abs(op.A @ gt.reshape(-1, 3) - op.y).mean(1)
    assert err[ring].mean() < 2e-3 and err[ring].mean() < 2 * err[~ring].mean() + 5e-4
    # Their rows weigh by the share on the surface.
    assert op.weight[ring].max() <= np.median(op.weight[~ring]) * share[ring].max() + 1e-6


def test_a_textured_background_behind_the_silhouette_costs_little():
    """A bright textured plane behind the quad, seen with parallax: the background read from the
    photos stands in for it, and the bake loses little against the same views on a black world."""
    size, scale, s2 = 64, 4, 128
    gt = procedural_texture(size, 8, "bricks")
    behind = 0.3 + 0.7 * procedural_texture(s2, 9, "text")
    # One texture for both: the quad's in the top-left quarter (its edge texels repeated once, so that
    # bilinear taps clamp as on its own), the plane's in the bottom-right quarter.
    both = np.zeros((2 * size, 2 * size, 3), np.float32)
    both[:size, :size] = gt
    both[size, :size], both[:size, size] = gt[-1], gt[:, -1]
    both[size + 2:, size + 2:] = behind[:size - 2, :size - 2]
    q = quad()
    plane = np.array([[-2, -2, -0.6], [2, -2, -0.6], [2, 2, -0.6], [-2, 2, -0.6]], np.float32)
    lo = (size + 2.5) / (2 * size)
    plane_uv = np.array([[lo, 0.5 - 2.5 / (2 * size)], [0.999, 0.5 - 2.5 / (2 * size)], [0.999, 0.001],
                         [lo, 0.001]], np.float32)
    scene = TriMesh(np.concatenate([q.vertices, plane]), np.concatenate([q.faces, q.faces + 4]),
                    np.concatenate([q.uv * 0.5 + [0, 0.5], plane_uv[q.faces]]))
    eyes = [(0, 0, 2), (0.15, 0, 2), (0, 0.15, 2), (-0.1, -0.12, 2)]
    settings = TextureSettings(blur=1.0, register=False)
    scores = []
    for world in (q, scene):
        views = [View(str(i), c, image=render_view(world, c, both if world is scene else gt, 8, blur=1.0))
                 for i, c in enumerate(_framed_camera(size, scale, eye) for eye in eyes)]
        scores.append(psnr(super_resolve(q, views, size, "variational", settings).texture, gt,
                           np.ones((size, size), bool)))
    assert scores[1] > scores[0] - 0.1, scores      # measured: 0.013 dB



@pytest.mark.parametrize("span", [50, 10 ** 9])
def test_unique_inverse_matches_numpy(rng, span):
    """The lookup over a narrow span and the sort fallback over a wide one give numpy's answer."""
    from hifi3d.core.texture.formation import _unique_inverse

    values = rng.integers(-7, span, (400, 12))
    unique, inverse = _unique_inverse(values)
    expected, expected_inverse = np.unique(values, return_inverse=True)
    np.testing.assert_array_equal(unique, expected)
    np.testing.assert_array_equal(inverse.reshape(-1), expected_inverse.reshape(-1))
    np.testing.assert_array_equal(unique[inverse].reshape(values.shape), values)


@pytest.mark.parametrize("scale, sigma, factors", [(2, 0.4, 1), (4, 0.4, 2), (4, 1.5, 3)])
def test_blurred_operator_is_multiplied_out_where_smaller(rng, scale, sigma, factors):
    """A narrow kernel over few texels per pixel becomes one matrix (without its faint texels), a
    wide one stays factored; either way the operator is the chain's product."""
    from hifi3d.core.texture.formation import (SparseChain, cell_matrix, kernel_matrices, multiplied_out, pruned,
                                               rasterize_view, usable_pixels)

    size, q = 128, 4
    mesh, cam = quad(), frontal_camera(size, scale, 0.3, 0.1)
    op = build_view_operator(mesh, cam, size, q, blur=sigma)
    assert len(getattr(op.A, "factors", [op.A])) == factors
    ras, _ = rasterize_view(mesh, cam.scaled(q))
    pixels, _ = usable_pixels(mesh, cam, ras, q, sigma)
    p = 4 if sigma < 1 else 2
    Ky, Kx, cells = kernel_matrices(pixels, cam.width, p, sigma)
    chain = SparseChain([Ky, Kx, cell_matrix(mesh, ras, cells, (cam.height * p, cam.width * p), q // p, size)])
    assert op.A.nnz <= chain.nnz
    x = rng.random((size * size, 3)).astype(np.float32)
    exact = multiplied_out(chain)
    np.testing.assert_allclose(exact @ x, chain @ x, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(op.A @ x, (exact if factors > 1 else pruned(exact)) @ x, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(op.A @ x, chain @ x, rtol=5e-3)      # pruning moves at most 0.5 % of a row


def _summed_operator(mesh, cam, size, q, blur):
    """A view's operator as the plain sum over each pixel's kernel cells, their samples and the
    samples' bilinear taps (float64, duplicates summed by scipy): the reference for the fast build."""
    import scipy.sparse as sp

    from hifi3d.core.texture.formation import (bilinear_taps, blur_kernel, cells_per_pixel, texel_coords,
                                               usable_pixels)

    ras, _ = rasterize_view(mesh, cam.scaled(q))
    pixels, _ = usable_pixels(mesh, cam, ras, q, blur)
    p = cells_per_pixel(blur, q)
    m, (first, w) = q // p, blur_kernel(blur, p)
    taps, i = first + np.arange(len(w)), np.arange(m)
    py, px = np.divmod(pixels, cam.width)
    rows = ((p * py)[:, None, None, None, None] + taps[:, None, None, None]) * m + i[:, None]     # (n, L, 1, m, 1)
    cols = ((p * px)[:, None, None, None, None] + taps[:, None, None]) * m + i                    # (n, 1, L, 1, m)
    sample = (rows * cam.width * q + cols).reshape(-1)
    weight = np.broadcast_to((np.outer(w, w) / m ** 2)[:, :, None, None].astype(np.float64),
                             (len(pixels), len(w), len(w), m, m)).reshape(-1)
    face = ras.face.reshape(-1)[sample]
    uv = np.einsum("ij,ijk->ik", ras.bary.reshape(-1, 3)[sample], mesh.uv[np.maximum(face, 0)])
    tap_cols, tap_weights = bilinear_taps(*texel_coords(uv, size), size)
    tap_weights[face < 0] = 0.0        # a sample off the surface reads the background, not the texture
    row = np.repeat(np.arange(len(sample)) // (len(w) ** 2 * m * m), 4)       # 4 taps per sample
    A = sp.csr_matrix(((weight[:, None] * tap_weights).reshape(-1), (row, tap_cols.reshape(-1))),
                      shape=(len(pixels), size * size))
    A.sum_duplicates()
    A.eliminate_zeros()
    return pixels, A


@pytest.mark.parametrize("q, blur, distance", [(4, 0.5, 1.2), (4, 1.2, 1.2), (4, 0.0, 1.2), (2, 0.0, 1.2),
                                               (4, "window", 1.2), (4, 0.5, 2.0), (4, 1.2, 2.0)])
def test_operator_build_is_the_plain_sum_of_its_taps(q, blur, distance):
    """The fast build (CSR without COO sorts, products over compact texels, pruning after them) gives
    the plainly summed operator of an unwrapped sphere with seams: the same non-zeros, values to 1e-6.
    From 2.0 the sphere leaves background around it, and kernels reach off its silhouette."""
    import scipy.sparse as sp

    from hifi3d.core.texture.formation import BlackmanHarris, SparseChain, is_box, pruned

    blur = BlackmanHarris(1.5) if blur == "window" else blur
    mesh, size, w = xatlas_unwrap(_lat_long_sphere(), 256, padding=4), 256, 40 if distance < 2 else 60
    f = 20 / np.tan(np.arcsin(1 / 2.4) * 1.05)
    cam = Camera(np.array([[f, 0, (w - 1) / 2], [0, f, (w - 1) / 2], [0, 0, 1]]),
                 look_at(np.array([0.3, -0.4, 1.1]) / np.linalg.norm([0.3, -0.4, 1.1]) * distance, np.zeros(3),
                         up=(0, 0, 1)), w, w)
    op = build_view_operator(mesh, cam, size, q, blur=blur)
    pixels, expected = _summed_operator(mesh, cam, size, q, blur)
    np.testing.assert_array_equal(op.pixels, pixels)
    assert len(pixels) > (300 if distance < 2 else 150)
    if distance >= 2 and not is_box(blur):
        assert (np.asarray(expected.sum(1)).ravel() < 0.99).sum() > 20     # rows reaching off the silhouette
    chain = isinstance(op.A, SparseChain)
    if not chain and not is_box(blur):
        expected = pruned(expected)
    got = op.A.factors[0] if chain else op.A
    for factor in getattr(op.A, "factors", [])[1:]:
        got = got @ factor
    got = sp.csr_matrix(got, dtype=np.float64)
    got.eliminate_zeros()
    got.sort_indices()
    np.testing.assert_array_equal(got.indptr, expected.indptr)
    np.testing.assert_array_equal(got.indices, expected.indices)
    np.testing.assert_allclose(got.data, expected.data, rtol=0, atol=1e-6)


def test_pruning_drops_only_faint_texels_and_keeps_each_rows_weight(rng):
    """Entries below PRUNE of their row's largest go, the rest of the row is rescaled to its sum;
    on a narrow blur's product that removes the corners of the kernel's square support."""
    import scipy.sparse as sp

    from hifi3d.core.texture.formation import (PRUNE, cell_matrix, kernel_matrices, pruned, rasterize_view,
                                               usable_pixels)

    raw = sp.csr_matrix((rng.random(60).astype(np.float32) ** 6, rng.integers(0, 40, 60), [0, 20, 20, 60]),
                        shape=(3, 40))
    raw.sum_duplicates()
    dense, out = raw.toarray(), pruned(raw).toarray()
    np.testing.assert_allclose(out.sum(1), dense.sum(1), rtol=1e-6)
    np.testing.assert_array_equal(out > 0, (dense > 0) & (dense >= PRUNE * dense.max(1, keepdims=True)))
    assert (out > 0).sum() < (dense > 0).sum()
    for row in (0, 2):                              # the kept entries, scaled by one factor per row
        kept = out[row] > 0
        ratio = out[row, kept] / dense[row, kept]
        np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)

    size = 128
    mesh, cam = quad(), frontal_camera(size, 2, 0.3, 0.1)
    ras, _ = rasterize_view(mesh, cam.scaled(4))
    pixels, _ = usable_pixels(mesh, cam, ras, 4, 0.5)
    Ky, Kx, cells = kernel_matrices(pixels, cam.width, 4, 0.5)
    product = Ky @ (Kx @ cell_matrix(mesh, ras, cells, (cam.height * 4, cam.width * 4), 1, size))
    assert build_view_operator(mesh, cam, size, 4, blur=0.5).A.nnz < 0.8 * product.nnz


@pytest.mark.parametrize("blur", [0.0, 0.3, 1.0, BlackmanHarris(1.5)])
def test_operator_size_estimate_bounds_the_operators_closely(blur):
    """From the faces each view sees: at least the built operators' non-zeros, at most 2.6x (counting
    every pixel of the photo at the chain's taps asked 3-8x)."""
    from hifi3d.core.texture.agreement import visible_faces
    from hifi3d.core.texture.formation import SparseChain, operator_nnz_estimate

    mesh = xatlas_unwrap(_lat_long_sphere(), 512, 4)
    cams = [v.camera for v in _orbit_views(mesh, n=3, width=128, depth=False, seed=2)]
    built = sum(sum(f.nnz for f in A.factors) if isinstance(A, SparseChain) else A.nnz
                for A in (build_view_operator(mesh, c, 512, 4, None, blur).A for c in cams))
    seen = operator_nnz_estimate(mesh, cams, 512, 4, blur, [visible_faces(mesh, c) for c in cams])
    assert built <= seen <= 2.6 * built
    assert built <= operator_nnz_estimate(mesh, cams, 512, 4, blur) <= 3 * seen     # before any rasterisation


def test_auto_blur_is_checked_against_memory_with_the_blur_it_reads(monkeypatch):
    """The estimate first counts the box, the narrowest blur "auto" may choose, and again with the blur
    read, before any full-size operator is built."""
    from hifi3d.core import memory
    from hifi3d.core.texture import pipeline
    from hifi3d.core.texture.blur import BlurEstimate

    mesh = xatlas_unwrap(_lat_long_sphere(), 256, 4)
    views = _orbit_views(mesh, n=3, width=64, depth=False, seed=3)
    box = pipeline._estimate_bytes(mesh, views, 256, 4, "variational", 0.0)
    wide = pipeline._estimate_bytes(mesh, views, 256, 4, "variational", 2.0)
    assert pipeline._estimate_bytes(mesh, views, 256, 4, "variational", "auto") == box < wide
    monkeypatch.setattr(memory, "available_bytes", lambda: int((box + wide) / 2 / 0.8))
    monkeypatch.setattr(pipeline, "estimate_blur", lambda *a: BlurEstimate(2.0, "estimated"))
    build = pipeline.build_operators

    def full_size_last(mesh, views, size, *rest):
        assert size < 256, "the full-size operators were built before the memory check"
        return build(mesh, views, size, *rest)

    monkeypatch.setattr(pipeline, "build_operators", full_size_last)
    with pytest.raises(InputError, match="a 256x256 variational texture from 3 views needs about"):
        super_resolve(mesh, views, 256, "variational", TextureSettings(scale=4, register=False))


@pytest.mark.parametrize("sigma", [0.0, 1.2])
def test_blur_estimate_recovers_a_known_sigma(sigma):
    """Eight views of a relief patch at x4 from varied distances and angles, blurred by a known Gaussian."""
    from hifi3d.core.training.texture_scenes import add_noise, patch_geometry

    seed = 8310 + int(10 * sigma)
    gt, mesh, cams, rng = patch_geometry(seed, 256, 4, 8, procedural_texture(256, seed, "bricks"))
    views = [View(str(k), c, image=add_noise(render_view(mesh, c, gt, 8, blur=sigma), rng)) for k, c in enumerate(cams)]
    result = super_resolve(mesh, views, 256, "variational", TextureSettings(iterations=1))
    assert result.blur_how == "estimated" and abs(result.blur - sigma) <= 0.15


def test_cli_reports_blur_and_left_out_views(tmp_path, capfd):
    """The texture's statistics .json and stderr name the camera blur and the views left out."""
    import json

    from hifi3d.core import ViewSet, cli, io

    size = 64
    mesh, views = _shifted_views(procedural_texture(size, 5), size, 4)
    pose = look_at(np.array([0, 0, 2.0]), np.array([0, 0, 4.0]), up=(0, 1, 0))
    away = View("away", Camera(views[0].camera.K, pose, views[0].camera.width, views[0].camera.height),
                image=views[0].image)
    io.write_obj(tmp_path / "quad.obj", mesh)
    blank = np.zeros((away.camera.height, away.camera.width), np.float32)     # no depth measured
    io.write_views_folder(tmp_path / "views", ViewSet([View(v.name, v.camera, depth=blank, image=v.image)
                                                       for v in views + [away]]))
    out = tmp_path / "t.png"
    assert cli.main(["texture", str(tmp_path / "quad.obj"), str(tmp_path / "views"), "--size", str(size),
                     "--method", "variational", "--blur", "gaussian:0.5", "--output", str(out)]) == 0
    err = capfd.readouterr().err
    assert "hifi3d texture: warning: view 'away' left out: nothing of the mesh is visible in it" in err
    assert "camera blur: Gaussian sigma 0.50 px over the pixel's box (given)" in err
    stats = json.loads(out.with_suffix(".json").read_text())
    assert stats["blur_sigma"] == 0.5 and stats["blur"] == "given" and stats["views"] == 4
    assert list(stats["views_left_out"]) == ["away"] and stats["method"] == "variational"


def test_texture_help_names_both_scene_formats_and_the_blur(capsys):
    from hifi3d.core import cli

    with pytest.raises(SystemExit):
        cli.main(["texture", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "views folder (views.json) or COLMAP workspace" in text and "gaussian:SIGMA" in text
