"""Texture super-resolution benchmark: views rendered by Blender (Cycles, emission shader), one table.

    python bench/texture.py                 # quality table (bunny, Suzanne, sphere; x2, x4; 1/8/16 views)
    python bench/texture.py --timing        # seconds vs texture size and number of views
    python bench/texture.py --validate      # Blender-rendered validation on generated content -> weight cards
    python bench/texture.py --blur          # camera blur: estimates and PSNR with the box / estimated / true blur
    python bench/texture.py --reference     # against a plain TV solver with the exact camera; seams (x4, 8 views)

Evaluation data only: pymeshlab's bunny10k_textured.obj + TextureDouble_A.png (own UVs), Blender's
Suzanne and UV sphere unwrapped by xatlas with textures cut from Blender's studio-light HDRIs.
Views: Cycles CPU, emission shader on the ground-truth texture, black world, Standard view
transform, 1 px box filter (pixel-area sampling), no denoising, linear EXR. PSNR / SSIM on 8-bit
sRGB over observed in-chart texels (an s-texel band at chart borders removed).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import sys
import time
from pathlib import Path

import bpy  # noqa: F401  (must precede anything that loads pymeshlab)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from emission_render import blender_render  # noqa: E402

from hifi3d.addon import convert  # noqa: E402
from hifi3d.core.io import read_image, read_obj  # noqa: E402
from hifi3d.core.colour import linear_to_srgb
from hifi3d.core.synth.textures import procedural_texture  # noqa: E402
from hifi3d.core.texture import TextureSettings, super_resolve  # noqa: E402
from hifi3d.core.texture.blur import blur_setting  # noqa: E402
from hifi3d.core.texture.formation import render_view  # noqa: E402
from hifi3d.core.texture.layout import uv_layout, xatlas_unwrap  # noqa: E402
from hifi3d.core.texture.pipeline import TV_WEIGHT, WEIGHTS_DIR, native_scale  # noqa: E402
from hifi3d.core.training.texture_scenes import PATCH_UP, PATCH_UP_FALLBACK, relief_patch  # noqa: E402
from hifi3d.core.types import Camera, TriMesh, View, look_at  # noqa: E402

METHODS = (("blend+bicubic", "blend", False), ("variational", "variational", False),
           ("learned", "learned", False), ("SIP only", "learned", True))
TEXELS = 512


# -- evaluation data ---------------------------------------------------------------------------

def _pymeshlab_samples() -> Path:
    spec = importlib.util.find_spec("pymeshlab")
    return Path(spec.submodule_search_locations[0]) / "tests" / "sample_meshes"


def _hdr_crop(name: str, size: int, seed: int) -> np.ndarray:
    """A square crop of one of Blender's studio-light HDRIs, exposure-normalised into [0, 1]."""
    folder = Path(bpy.utils.system_resource('DATAFILES')) / "studiolights" / "world"
    img = bpy.data.images.load(str(folder / name))
    hdr = convert.image_to_linear(img)
    bpy.data.images.remove(img)
    rng = np.random.default_rng(seed)
    side = min(hdr.shape[:2]) // 2
    idx = (np.arange(size) * side / size).astype(int)   # nearest resize; the crop is larger than size
    best, best_detail = None, -1.0
    for _ in range(8):  # the most detailed of 8 random crops (skies and walls test nothing)
        y0 = int(rng.integers(0, hdr.shape[0] - side + 1))
        x0 = int(rng.integers(0, hdr.shape[1] - side + 1))
        crop = hdr[y0:y0 + side, x0:x0 + side][idx][:, idx]
        crop = np.clip(crop / max(np.percentile(crop, 98), 1e-6), 0, 1)
        detail = float(np.abs(np.diff(linear_to_srgb(crop, clip=True), axis=1)).mean())
        if detail > best_detail:
            best, best_detail = crop, detail
    crop = best
    return crop.astype(np.float32)


def _blender_primitive(kind: str) -> TriMesh:
    bpy.ops.wm.read_homefile(use_empty=True)
    if kind == "suzanne":
        bpy.ops.mesh.primitive_monkey_add(size=1.0)
    else:
        bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, segments=48, ring_count=24)
    obj = bpy.context.active_object
    mesh = convert.mesh_to_trimesh(obj, bpy.context.evaluated_depsgraph_get(), uv=False)
    return TriMesh(mesh.vertices, mesh.faces)


def evaluation_cases():
    samples = _pymeshlab_samples()
    bunny = read_obj(samples / "bunny10k_textured.obj")
    tex = read_image(samples / "TextureDouble_A.png")
    yield "bunny", bunny, tex
    for kind, hdr, seed in (("suzanne", "forest.exr", 1), ("sphere", "courtyard.exr", 2)):
        mesh = xatlas_unwrap(_blender_primitive(kind), TEXELS, padding=8)
        yield kind, mesh, _hdr_crop(hdr, TEXELS, seed)


# -- cameras and Blender rendering --------------------------------------------------------------

def orbit_cameras(mesh: TriMesh, n: int, width: int, seed: int, hemisphere=False):
    """``n`` cameras on a Fibonacci sphere around the mesh (random order), bounding sphere in view."""
    lo, hi = mesh.bounds()
    centre = (lo + hi) / 2
    radius = float(np.linalg.norm(mesh.vertices - centre, axis=1).max())
    k = np.arange(n) + 0.5
    z = 1 - (k / n if hemisphere else 2 * k / n)
    phi = np.pi * (1 + 5 ** 0.5) * k
    dirs = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    rng = np.random.default_rng(seed)
    dirs = dirs[rng.permutation(n)]
    d = 2.4 * radius
    f = (width / 2) / np.tan(np.arcsin(radius / d) * 1.05)
    cams = []
    for v in dirs:
        K = np.array([[f, 0, (width - 1) / 2 + rng.uniform(-.5, .5)], [0, f, (width - 1) / 2 + rng.uniform(-.5, .5)],
                      [0, 0, 1]])
        pose = look_at(centre + d * v, centre, PATCH_UP, rng.uniform(-np.pi, np.pi), PATCH_UP_FALLBACK)
        cams.append(Camera(K, pose, width, width))
    return cams


def cameras_at_scale(mesh, n, size, scale, seed, hemisphere=False):
    """Cameras whose photos resolve the texture ``scale`` times coarser than ``size`` (median)."""
    probe = orbit_cameras(mesh, n, 128, seed, hemisphere)
    eff = native_scale(mesh, probe, size)
    width = max(16, int(round(128 * eff / scale)))
    return orbit_cameras(mesh, n, width, seed, hemisphere)


# -- metrics -----------------------------------------------------------------------------------

def region(result, mesh, scale):
    """Observed in-chart texels with an s-texel band at chart borders removed."""
    from scipy.ndimage import binary_erosion

    inside = uv_layout(mesh, result.texture.shape[0]).inside
    return result.observed & binary_erosion(inside, iterations=scale)


def psnr_ssim(texture, gt, mask):
    from skimage.metrics import structural_similarity

    a = np.round(linear_to_srgb(texture, clip=True) * 255)
    b = np.round(linear_to_srgb(gt, clip=True) * 255)
    mse = ((a - b) ** 2)[mask].mean()
    _, smap = structural_similarity(b, a, channel_axis=2, data_range=255, gaussian_weights=True, sigma=1.5,
                                    use_sample_covariance=False, full=True)
    return 10 * np.log10(255 ** 2 / max(mse, 1e-10)), float(smap[mask].mean())


VARIATIONAL_ITERATIONS = 300
WEIGHTS = None  # folder with mvsr_x{2,4}.pt; None: the shipped weights


def evaluate(mesh, gt, views, scale, methods=METHODS):
    out = {}
    for label, method, sip_only in methods:
        t = time.perf_counter()
        settings = TextureSettings(scale=scale, iterations=VARIATIONAL_ITERATIONS, weights_dir=WEIGHTS)
        res = super_resolve(mesh, views, gt.shape[0], method, settings, sip_only=sip_only)
        seconds = time.perf_counter() - t
        mask = region(res, mesh, scale)
        p, s = psnr_ssim(res.texture, gt, mask)
        out[label] = (p, s, seconds)
    out["texels"] = int(mask.sum())
    return out


# -- the three reports -------------------------------------------------------------------------

def quality(view_counts=(1, 8, 16), scales=(2, 4)):
    rows = []
    for name, mesh, gt in evaluation_cases():
        for scale in scales:
            cams = cameras_at_scale(mesh, max(view_counts), gt.shape[0], scale, seed=7)
            images = blender_render(mesh, gt, cams)
            views = [View(str(i), c, image=im) for i, (c, im) in enumerate(zip(cams, images))]
            for n in view_counts:
                res = evaluate(mesh, gt, views[:n], scale)
                rows.append((name, scale, n, cams[0].width, res))
                print(_row(rows[-1]), flush=True)
    print_table(rows)
    return rows


def _row(r):
    name, scale, n, width, res = r
    cells = " | ".join(f"{res[m][0]:5.2f} / {res[m][1]:.3f}" for m, _, _ in METHODS)
    secs = " / ".join(f"{res[m][2]:.1f}" for m, _, _ in METHODS)
    photo = f"{width}²" if isinstance(width, int) else width
    return f"| {name} | x{scale} | {n} | {photo} | {res.get('texels', '-')} | {cells} | {secs} |"


def print_table(rows):
    print(f"\nTexture SR, {TEXELS}² ground truth, Blender-rendered views; PSNR dB / SSIM over observed texels; "
          f"seconds per method in the last column; variational: {VARIATIONAL_ITERATIONS} iterations")
    print("| case | scale | views | photo | texels | " + " | ".join(m for m, _, _ in METHODS) +
          " | seconds (same order) |")
    print("|---|---|---|---|---|" + "---|" * (len(METHODS) + 1))
    for r in rows:
        print(_row(r))
    for scale in sorted({r[1] for r in rows}):
        for n in sorted({r[2] for r in rows}):
            sel = [r[4] for r in rows if r[1] == scale and r[2] == n]
            mean = {m: tuple(np.mean([s[m][k] for s in sel]) for k in range(3)) for m, _, _ in METHODS}
            print(_row(("**mean**", scale, n, "-", mean)))


def timing(sizes=(512, 1024, 2048), view_counts=(1, 8, 16)):
    """Seconds vs texture size (8 views, photos size/4 wide) and vs number of views (2048², photos 512²).

    Photos by our renderer (only time is measured). The variational solver is timed up to 1024² only
    (300 primal-dual iterations at 2048² take minutes on the shared CPU).
    """
    sphere = xatlas_unwrap(_blender_primitive("sphere"), 2048, padding=8)
    gt = procedural_texture(2048, 12345)
    print("| texture | views | photo | blend | variational | learned |")
    print("|---|---|---|---|---|---|")
    cases = [(s, 8) for s in sizes] + [(2048, n) for n in view_counts if n != 8]
    for size, n in cases:
        cams = orbit_cameras(sphere, n, size // 4, seed=3)
        views = [View(str(i), c, image=render_view(sphere, c, gt, 2)) for i, c in enumerate(cams)]
        cells = []
        for method in ("blend", "variational", "learned"):
            if method == "variational" and size > 1024:
                cells.append("-")
                continue
            t = time.perf_counter()
            super_resolve(sphere, views, size, method, TextureSettings(scale=4, weights_dir=WEIGHTS))
            cells.append(f"{time.perf_counter() - t:.1f} s")
        print(f"| {size}² | {n} | {size // 4}² | " + " | ".join(cells) + " |", flush=True)


def bumpy_sphere(rng, rings=24, segments=48) -> TriMesh:
    """A generated latitude-longitude sphere with smooth random radial bumps (no UVs)."""
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    r = 0.5 * (1 + 0.08 * np.sin(3 * T + rng.uniform(0, 6)) * np.cos(2 * P + rng.uniform(0, 6)))
    ring = np.stack([r * np.sin(T) * np.cos(P), r * np.sin(T) * np.sin(P), r * np.cos(T)], -1).reshape(-1, 3)
    V = np.concatenate([ring, [[0, 0, 0.5], [0, 0, -0.5]]])
    idx = np.arange(len(ring)).reshape(rings - 1, segments)
    a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)
    c, d = np.roll(idx[1:], -1, axis=1), idx[1:]
    quads = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    top = np.stack([np.full(segments, len(ring)), idx[0, (np.arange(segments) + 1) % segments], idx[0]], 1)
    bottom = np.stack([np.full(segments, len(ring) + 1), idx[-1], idx[-1, (np.arange(segments) + 1) % segments]], 1)
    return TriMesh(V, np.concatenate([quads, top, bottom]))


def validate(seeds=(10100, 10101, 10102, 10103), n_views=8):
    """Learned vs baselines on generated content rendered by Blender (held-out seeds); into the cards."""

    for scale in (2, 4):
        results = []
        for seed in seeds:
            rng = np.random.default_rng(seed)
            if seed % 2 == 0:
                mesh, hemi = relief_patch(rng, amplitude=0.1), True
            else:
                mesh, hemi = xatlas_unwrap(bumpy_sphere(rng), TEXELS, padding=8), False
            gt = procedural_texture(TEXELS, seed)
            cams = cameras_at_scale(mesh, n_views, TEXELS, scale, seed, hemisphere=hemi)
            images = blender_render(mesh, gt, cams)
            views = [View(str(i), c, image=im) for i, (c, im) in enumerate(zip(cams, images))]
            for n in (1, n_views):
                res = evaluate(mesh, gt, views[:n], scale, [m for m in METHODS if m[0] != "variational"])
                texels = res.pop("texels")
                results.append({"seed": seed, "views": n, "texels": texels,
                                **{k: round(v[0], 2) for k, v in res.items()}})
                print(scale, results[-1], flush=True)
        card_path = Path(WEIGHTS or WEIGHTS_DIR) / f"mvsr_x{scale}.json"
        card = json.loads(card_path.read_text())
        card["validation_blender"] = {
            "what": (f"generated content, held-out seeds {list(seeds)} (procedural textures on relief patches and "
                     f"bumpy spheres unwrapped by xatlas), {TEXELS}² texture, views rendered by Blender Cycles "
                     "(emission, box filter 1 px, 32 samples); PSNR dB over observed texels"),
            "results": results,
            "command": "python bench/texture.py --validate",
        }
        card_path.write_text(json.dumps(card, indent=2))


def blur_table(sigmas=(0.0, 0.5, 1.0, 1.5), seeds=(9301, 9302, 9303), methods=("variational",), texels=256):
    """The camera blur model on generated views (relief patches at x4 seen by 8 views from varied
    distances and angles, our renderer at 8×8 samples with box ⊛ Gaussian(sigma), 8-bit-like noise):
    the estimate, and PSNR (observed texels, 4-texel border band removed) with the box model, the
    estimated blur and the true one."""
    from scipy.ndimage import binary_erosion

    from hifi3d.core.training.texture_scenes import add_noise, patch_geometry

    print("| method | sigma | seed | estimate | box | estimated | true |")
    print("|---|---|---|---|---|---|---|")
    for method in methods:
        for sigma in sigmas:
            rows = []
            for seed in seeds:
                gt, mesh, cams, rng = patch_geometry(seed, texels, 4, 8)
                views = [View(str(k), c, image=add_noise(render_view(mesh, c, gt, 8, blur=sigma), rng))
                         for k, c in enumerate(cams)]
                cells, estimate = [], None
                for blur in (0.0, "auto", sigma):
                    res = super_resolve(mesh, views, texels, method,
                                        TextureSettings(scale=4, blur=blur, weights_dir=WEIGHTS))
                    mask = res.observed & binary_erosion(uv_layout(mesh, texels).inside, iterations=4)
                    cells.append(psnr_ssim(res.texture, gt, mask)[0])
                    estimate = res.blur if blur == "auto" else estimate
                rows.append(cells)
                print(f"| {method} | {sigma} | {seed} | {blur_setting(estimate)} | " + " | ".join(f"{c:.2f}" for c in cells) +
                      " |", flush=True)
            mean = np.mean(rows, 0)
            print(f"| {method} | {sigma} | **mean** | - | " + " | ".join(f"{c:.2f}" for c in mean) + " |", flush=True)


# -- the plain TV reference (issue 17) -----------------------------------------------------------

BAND = 3                                     # texels: the chart-border band scored apart
REFERENCE_LAMBDAS = (3e-3, 1e-2)      # λ sweep of the reference (relative to mean coverage)
# JPEG photos may want more smoothing: their sweep goes one step further up.
REFERENCE_LAMBDAS_JPEG = (3e-3, 1e-2, 3e-2)


@contextlib.contextmanager
def cycles_filter(kind: str):
    """Cycles' pixel filter for the renders inside: "box" (1 px) or "blackman-harris:WIDTH" (Cycles'
    default, 1.5 px). ``blender_render`` resets the scene, so a persistent render handler sets it."""
    name, _, width = kind.partition(":")
    if name == "box":
        yield
        return

    @bpy.app.handlers.persistent
    def set_filter(scene, *_):
        scene.cycles.pixel_filter_type = 'BLACKMAN_HARRIS'
        scene.cycles.filter_width = scene.render.filter_size = float(width or 1.5)

    bpy.app.handlers.render_init.append(set_filter)
    try:
        yield
    finally:
        bpy.app.handlers.render_init.remove(set_filter)


def regions(mesh, size: int, observed: np.ndarray):
    """(all, border band, interior): observed in-chart texels, split at BAND texels from a chart border."""
    from scipy.ndimage import distance_transform_edt

    inside = uv_layout(mesh, size).inside
    obs = inside & observed
    band = obs & (distance_transform_edt(inside) <= BAND)
    return obs, band, obs & ~band


def gain(texture, gt, mask) -> float:
    """Least-squares gain of the result against the truth in linear light (1: no darkening)."""
    return float((texture[mask] * gt[mask]).sum() / max(float((gt[mask] ** 2).sum()), 1e-12))


# (label, Cycles pixel filter, lens blur + JPEG afterwards): conditions (a), (b) and (c) of issue 17.
REFERENCE_CONDITIONS = (("box", "box", False), ("blackman-harris:1.5", "blackman-harris:1.5", False),
                        ("blackman-harris:1.5 + lens blur 1 px + JPEG 85", "blackman-harris:1.5", True))


def reference_table(seeds=(20002, 20004), conditions=REFERENCE_CONDITIONS, n_views=8, scale=4,
                    methods=("reference", "blend+bicubic", "variational, seams uncoupled", "variational", "learned")):
    """The product against a plain TV solver with the exact camera (bench/texture_reference.py), on
    generated content: bumpy spheres unwrapped by xatlas carrying a surface-continuous 3D pattern
    (so seams must not show), 8 Cycles views (emission, box or Blackman-Harris filter; (c) adds
    texture_conditions' lens blur and JPEG to the Blackman-Harris photos) at x4. PSNR over all
    observed texels, the 3-texel chart-border band and the rest; the reference's λ sweep is printed
    and its best λ per case is used. The reference models (c) as the window convolved with the lens
    blur, keeping pixels that reach off the surface (exact in front of the black world: the lens
    kernel is 11 px wide on photos about 49 px across)."""
    import tempfile

    import texture_conditions as conditions_
    import texture_reference as reference

    from hifi3d.core.training.texture_scenes import solid_texture

    rows = []
    settings_of = {"blend+bicubic": ("blend", {}), "variational, seams uncoupled": ("variational", {"seams": False}),
                   "variational": ("variational", {}), "learned": ("learned", {"weights_dir": WEIGHTS}),
                   "learned, polish at the variational's λ": ("learned", {"weights_dir": WEIGHTS,
                                                                         "polish_tv_weight": TV_WEIGHT[scale]})}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        mesh = xatlas_unwrap(bumpy_sphere(rng), TEXELS, padding=8)
        gt = solid_texture(mesh, TEXELS, seed)
        cams = cameras_at_scale(mesh, n_views, TEXELS, scale, seed)
        renders = {}
        for label, kind, degrade in conditions:
            if kind not in renders:
                with cycles_filter(kind):
                    renders[kind] = blender_render(mesh, gt, cams)
            images = renders[kind]
            ref_kind = kind
            if degrade:
                with tempfile.TemporaryDirectory(prefix="hifi3d-reference-") as tmp:
                    images = [conditions_.lens_blur_jpeg(im, Path(tmp) / f"{i}.jpg") for i, im in enumerate(images)]
                ref_kind = f"{kind}+lens:{conditions_.LENS_BLUR_PX:g}"
            views = [View(str(i), c, image=im) for i, (c, im) in enumerate(zip(cams, images))]
            ref = reference.build(mesh, views, TEXELS, ref_kind, silhouettes=degrade)
            masks = regions(mesh, TEXELS, ref.observed)   # the scored texels: the reference's, for every row
            scores = {}
            best = None
            for lam in (REFERENCE_LAMBDAS_JPEG if degrade else REFERENCE_LAMBDAS) if "reference" in methods else ():
                t, its = reference.solve(ref, lam)
                cells = [psnr_ssim(t, gt, m)[0] for m in masks] + [gain(t, gt, masks[0])]
                print(f"reference {label} seed {seed} λ {lam:g} ({its} iterations): " +
                      " / ".join(f"{c:.2f}" for c in cells[:3]) + f" gain {cells[3]:.3f}", flush=True)
                best = cells if best is None or cells[0] > best[0] else best
            del ref
            if best is not None:
                scores["plain TV reference (true filter, best λ)"] = best
            for name in (m for m in methods if m != "reference"):
                method, extra = settings_of[name]
                settings = TextureSettings(scale=scale, blur=0.0 if kind == "box" else "auto", **extra)
                res = super_resolve(mesh, views, TEXELS, method, settings)
                scores[name] = [psnr_ssim(res.texture, gt, m)[0] for m in masks] + [gain(res.texture, gt, masks[0])]
                print(f"{name} {label} seed {seed} (blur {blur_setting(res.blur)}): " +
                      " / ".join(f"{c:.2f}" for c in scores[name][:3]) + f" gain {scores[name][3]:.3f}", flush=True)
            rows.append((label, seed, scores))
    print(f"\nx{scale}, {n_views} Cycles views, {TEXELS}² surface-continuous texture; PSNR dB over all observed "
          f"texels / the {BAND}-texel chart-border band / the rest; gain in linear light; mean of seeds {list(seeds)}")
    print("| pixel filter | method | all observed | border band | interior | gain |")
    print("|---|---|---|---|---|---|")
    for label, _, _ in conditions:
        sel = [r[2] for r in rows if r[0] == label]
        for name in sel[0]:
            m = np.mean([s[name] for s in sel], 0)
            print(f"| {label} | {name} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[3]:.3f} |", flush=True)
    return rows


def main():
    import torch

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timing", action="store_true")
    p.add_argument("--validate", action="store_true")
    p.add_argument("--blur", action="store_true", help="the camera blur table (generated views, our renderer)")
    p.add_argument("--reference", action="store_true", help="against a plain TV solver with the exact camera")
    p.add_argument("--conditions", nargs="+", choices=("a", "b", "c"), default=["a", "b", "c"],
                   help="--reference: which of (a) box, (b) Blackman-Harris, (c) (b) + lens blur + JPEG")
    p.add_argument("--methods", nargs="+", help="--reference: only these rows (reference, blend+bicubic, "
                                                "'variational, seams uncoupled', variational, learned, "
                                                "\"learned, polish at the variational's λ\")")
    p.add_argument("--seeds", type=int, nargs="+", default=[20002, 20004], help="--reference: scene seeds")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--views", type=int, nargs="+", default=[1, 8, 16])
    p.add_argument("--scales", type=int, nargs="+", default=[2, 4])
    p.add_argument("--iterations", type=int, default=300, help="variational primal-dual iterations")
    p.add_argument("--weights", help="folder with mvsr_x{2,4}.pt to evaluate instead of the shipped weights")
    args = p.parse_args()
    global VARIATIONAL_ITERATIONS, WEIGHTS
    VARIATIONAL_ITERATIONS, WEIGHTS = args.iterations, args.weights
    torch.set_num_threads(args.threads)
    if args.validate:
        validate()
    elif args.blur:
        blur_table()
    elif args.reference:
        chosen = tuple(REFERENCE_CONDITIONS["abc".index(c)] for c in args.conditions)
        methods = {} if args.methods is None else {"methods": tuple(args.methods)}
        reference_table(tuple(args.seeds), chosen, **methods)
    elif args.timing:
        timing()
    else:
        quality(tuple(args.views), tuple(args.scales))


if __name__ == "__main__":
    main()
