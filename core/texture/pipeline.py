"""The texture pipeline: validate, unwrap if needed, measure the photos' native scale, solve, pad."""
from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Union

import numpy as np

from ..errors import InputError
from ..memory import check_memory
from ..progress import as_progress
from ..types import TriMesh, View
from .agreement import check_agreement
from .blur import Blur, BlurEstimate, blur_sigma, check_blur, estimate_blur
from .formation import (StackedOperator, best_footprint, build_view_operator, face_footprints, observed_texels,
                        operator_nnz_estimate)
from .layout import UVLayout, agreeing_seams, push_pull, uv_layout, xatlas_unwrap
from .registration import register_views
from .scale import MAX_SIZE, check_scale, check_size, native_scale, texture_size, uv_areas

METHODS = ("learned", "variational", "blend")
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
# λ per scale, chosen in the spec's range [1e-3, 1e-2] on generated scenes rendered by Blender
# (x4, 8 views, PSNR: 27.67 / 28.09 dB at 4e-3 / 1e-2 for TV alone, 29.29 / 29.36 with the
# network; x2: 33.96 / 33.50 for TV alone). At x4 a texel gets a quarter of the x2 coverage, so
# more of it is left to the prior.
TV_WEIGHT = {2: 4e-3, 4: 1e-2}
# Polish iterations per scale (learned), on the same generated scenes. x4, 8 views: 40 / 80 / 150
# gave 29.50 / 29.48 / 29.46 dB; on the reference bench's bumpy spheres (Cycles, box / Blackman-Harris)
# 10 / 20 / 40 gave 26.04 / 26.08 / 26.08 and 24.73 / 24.71 / 24.66 dB, but the demo's sphere
# (x4.5, 8 views of 128²) 33.65 at 20 against 33.87 at 40, so x4 keeps 40. x2, 8 views: 40 / 120 / 200 / 300 gave 33.54 / 34.04 / 34.25 / 34.41
# against 33.96 for TV alone (1 view: 30.54 at 40, 30.65 at 120; TV 29.96): the x2 network's
# estimate is a better start than a finished result, so x2 runs the variational solver's full count.
POLISH_ITERATIONS = {2: 300, 4: 40}
# The polish's own λ per scale for sharp photos (a camera blur up to POLISH_SHARP_BLUR px). At x4 it
# starts from the network's estimate and stops early, so a weaker TV keeps more of the network's
# detail while the data term removes what the photos refute: on held-out generated bumpy spheres
# (8 Cycles views, box / Blackman-Harris) 3e-3 gives +0.3 to +0.5 dB over the variational's 1e-2.
# Blurrier photos refute less of it, so they keep the variational's λ. x2 runs the variational
# solver's full count at its λ.
POLISH_TV_WEIGHT = {2: TV_WEIGHT[2], 4: 3e-3}
POLISH_SHARP_BLUR = 0.5


@dataclass
class TextureSettings:
    """Solver settings; the defaults are the benchmarked ones."""

    device: str = "cpu"
    scale: Optional[int] = None         # 2 or 4: network / virtual-sensor scale; None = from the photos
    tv_weight: Optional[float] = None   # λ relative to the mean coverage of observed texels (None: TV_WEIGHT)
    iterations: int = 300               # variational primal-dual cap
    polish_iterations: Optional[int] = None  # learned: TV iterations warm-started at the network's output
    #                                           (None: POLISH_ITERATIONS of the scale)
    polish_tv_weight: Optional[float] = None  # learned: the polish's λ, as tv_weight (None: POLISH_TV_WEIGHT
    #                                           up to a camera blur of POLISH_SHARP_BLUR px, the variational's above)
    tolerance: float = 1e-4
    weights_dir: Optional[str] = None   # folder with mvsr_x{2,4}.pt (default: the shipped weights)
    tile: int = 1024                    # texels per tile for the learned branches
    cg_iterations: Optional[int] = None  # CG iterations per MVA step (None: as trained)
    register: bool = True               # align each view to the others (sub-pixel shift) before solving
    seams: bool = True                  # couple texels across UV seams through the mesh's edges
    blur: Blur = "auto"                 # camera blur: "auto" (estimated from the views), the Gaussian's sigma in
    #                                     photo pixels convolved with the pixel's box (0 = box alone), or a
    #                                     BlackmanHarris window (Cycles' pixel filter)


@dataclass
class TextureResult:
    """``texture``: (N, N, 3) float32 linear, row 0 = v 1; ``uv``: the (F, 3, 2) UVs it belongs to."""

    texture: np.ndarray
    observed: np.ndarray        # (N, N) bool: texels some photo constrains
    coverage: np.ndarray        # (N, N) float32: ω = Σ Aᵀ c (in LR pixels per texel, at q = 1)
    footprint: np.ndarray       # (N, N) float32: best view's LR-pixel area per texel
    uv: np.ndarray
    unwrapped: bool             # True when the UVs come from xatlas (the mesh had none)
    scale: float                # effective scale N / N0 (N0: where a texel covers one photo pixel)
    method: str
    seconds: float
    blur: object = 0.0          # the camera blur used (Gaussian sigma, photo pixels; 0 = the pixel's box;
    #                             or a BlackmanHarris window)
    blur_how: str = "given"     # "given", "estimated", or why it was not estimated (then box)
    left_out: Dict[str, str] = field(default_factory=dict)   # views left out: name -> why
    shifts: Dict[str, tuple] = field(default_factory=dict)   # aligned views: name -> (dx, dy) photo pixels
    focal_scales: Dict[str, float] = field(default_factory=dict)   # aligned views whose camera's focal length moved

    @property
    def focal_change(self) -> float:
        """The largest relative focal-length correction the alignment made (0: none), for reports."""
        return max((f - 1.0 for f in self.focal_scales.values()), key=abs, default=0.0)


def check_mesh(mesh: TriMesh) -> None:
    """InputError unless ``mesh`` can carry a texture (callers prefix the file or object it came from)."""
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError("the mesh has vertices with NaN or infinite coordinates; fix or delete them first")
    if len(mesh.faces) == 0:
        raise InputError("the mesh has no faces; bake onto a triangle mesh")
    if float(mesh.face_areas().sum()) <= 1e-20:
        raise InputError("the mesh has zero surface area (all faces degenerate); nothing can be textured")
    if mesh.uv is not None:
        if not np.all(np.isfinite(mesh.uv)) or mesh.uv.min() < -1e-4 or mesh.uv.max() > 1 + 1e-4:
            raise InputError("the mesh's UVs leave the [0, 1] square (tiled/UDIM layouts are not supported); "
                             "pack the UV map into 0-1")
        if float(uv_areas(mesh.uv).sum()) < 0.5 / MAX_SIZE ** 2:
            raise InputError("the mesh's UV map has no area (its UVs coincide or lie on a line); unwrap it "
                             "(UV > Unwrap), or drop the UVs so that xatlas unwraps the mesh")


def _check_inputs(mesh: TriMesh, views: List[View], size: int, method: str) -> None:
    if method not in METHODS:
        raise InputError(f"texture method '{method}' is unknown; use one of {', '.join(METHODS)}")
    if size != "auto":
        check_size(size)
    check_mesh(mesh)
    if not views:
        raise InputError("no views given: a texture needs at least one calibrated photo")
    for v in views:
        if v.image is None:
            raise InputError(f"view '{v.name}' has no photo ('image'); every view used for baking needs one")
        h, w = v.image.shape[:2]
        if (h, w) != (v.camera.height, v.camera.width) or v.image.ndim != 3 or v.image.shape[2] < 3:
            raise InputError(f"view '{v.name}': photo is {w}x{h} (shape {v.image.shape}) but its camera is "
                             f"{v.camera.width}x{v.camera.height}; give an RGB photo of the camera's size")


def _check_manifold(mesh: TriMesh) -> None:
    _, counts = mesh.edge_counts()
    bad = int((counts > 2).sum())
    if bad:
        raise InputError(f"the mesh is non-manifold ({bad} edges shared by more than two faces) and has no UV "
                         "map, so it cannot be unwrapped; clean it up (Mesh > Clean Up) or add a UV map")


def unwrap(mesh: TriMesh, size: int) -> TriMesh:
    """The UV map a mesh without one gets for a ``size``² texture (xatlas; padding grows with the size)."""
    _check_manifold(mesh)
    return xatlas_unwrap(mesh, size, padding=max(8, size // 256))


def _estimate_bytes(mesh, views, size, q, method, blur: Blur, visible=None) -> float:
    """``blur`` "auto" counts as the box, the narrowest it may choose: the estimate is checked again with
    the blur it reads, before any operator is built."""
    blur = 0.0 if method == "blend" or blur == "auto" else blur
    nnz = operator_nnz_estimate(mesh, [v.camera for v in views], size, q, blur, visible)
    ops = nnz * 12 * (2 if method == "blend" else 3)            # CSR values + indices, A and Aᵀ
    per_texture = size * size * 3 * 4
    work = {"blend": 4, "variational": 12, "learned": 14}[method] * per_texture
    conv = 20 * min(size, 1024) ** 2 * 4 * 4                    # a tile's activations
    return ops + work + conv


def _torch_views(st: StackedOperator, size, device):
    from .network import SparseViews

    return SparseViews(st.A, st.weight, st.y, (1, size, size), device)


def _to_image(t):
    return t[0].permute(1, 2, 0).detach().cpu().numpy().astype(np.float32)


def build_operators(mesh: TriMesh, views: List[View], size: int, q: int, progress, blur=0.0) -> list:
    """Every view's operator, two views at a time: the rasteriser and the sparse assembly are numpy
    calls that release the GIL, so threads use both cores (~1.6x on 2 cores). Progress (and thus
    cancellation) comes from the calling thread as the views complete."""
    workers = max(1, min(len(views), os.cpu_count() or 1, 4))
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        futures = [pool.submit(build_view_operator, mesh, v.camera, size, q, v.image[..., :3], blur) for v in views]
        ops = []
        for i, future in enumerate(futures):
            progress(i / len(views), f"building the image-formation operator of view {i + 1}/{len(views)}")
            ops.append(future.result())
        return ops
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _register(mesh, views, size, left_out, progress):
    """Views aligned to each other on a ``size``² prediction (twice the blend's resolution: on a grid
    as coarse as the pixels, interpolation pulls the shifts to whole texels by ~0.1 px); those
    matching nothing near their pose join ``left_out``. Returns (views, shift per aligned view, focal
    scale per aligned view whose camera's focal length moved)."""
    aligned, report = register_views(mesh, views, lambda vs, p, blur: build_operators(mesh, vs, size, 2, p, blur),
                                     progress=progress)
    for name, a in report.items():
        if a.hopeless:
            left_out[name] = f"its photo does not match the other views: {a.why}"
    kept = [v for v in aligned if v.name not in left_out]
    done = {name: a for name, a in report.items() if a.converged and name not in left_out}
    return (kept, {name: a.shift for name, a in done.items()},
            {name: a.focal_scale for name, a in done.items() if a.focal_scale != 1.0})


def _lr_blend(mesh, views, size_lr, progress):
    """(LR blend, views per texel, detail per texel): the photos' average at their resolution, and
    where a blur estimate finds the most to compare. The average takes the pixel's box alone: it
    inverts nothing, and back-projecting through the blur only widens it (x4, 8 views blurred by
    0.5 / 1.0 px: 22.98 / 21.01 dB against 23.92 / 22.52 with the box)."""
    from ..colour import linear_to_srgb

    ops = build_operators(mesh, views, size_lr, 2, progress)
    progress(1.0, "blending photos")
    st = StackedOperator.of(ops)
    known = observed_texels(st.coverage()).reshape(size_lr, size_lr)
    t_lr = push_pull(st.back_project().reshape(size_lr, size_lr, 3), known)
    seen = sum((o.A.T @ o.weight > 0).astype(np.float32) for o in ops).reshape(size_lr, size_lr)
    grey = linear_to_srgb(t_lr, clip=True).mean(2)
    detail = np.hypot(*np.gradient(grey)) * known
    return t_lr, seen, detail


def _bicubic(t_lr: np.ndarray, size: int):
    """Bicubic upsampling in display space (as the SIP base), texel centres aligned."""
    import torch
    import torch.nn.functional as F

    from .network import srgb_decode, srgb_encode

    x = torch.from_numpy(t_lr).permute(2, 0, 1)[None]
    up = F.interpolate(srgb_encode(x), size=(size, size), mode="bicubic", align_corners=False)
    return srgb_decode(up.clamp(0, 1))


def load_model(scale: int, device, weights_dir: Optional[str] = None):
    import torch

    from .network import MVSR

    path = Path(weights_dir or WEIGHTS_DIR) / f"mvsr_x{scale}.pt"
    if not path.exists():
        raise InputError(f"learned texture weights '{path}' are missing; reinstall the extension or use the "
                         "'variational' method")
    ckpt = torch.load(path, map_location=device, weights_only=True)
    model = MVSR(ckpt["scale"], ckpt["steps"], prior=ckpt.get("prior", False)).to(device)
    model.load_state_dict(ckpt["state_dict"])
    model.eval()
    return model


def _learned(model, t_lr, mask_lr, mask, views, tile, sip_only=False):
    """SIP tile by tile on the LR texture, then the MVA block (correction convolutions tiled)."""
    import torch
    import torch.nn.functional as F

    from .network import tiled

    s = model.scale
    h = t_lr.shape[-1]
    pad = (-h) % 4
    x = F.pad(torch.cat([t_lr, mask_lr], 1), (0, pad, 0, pad), mode="replicate")
    # LR tiles half as wide as the HR tile hold about as many activations as the correction's HR tiles
    # (the SIP's 3·s² = 48 tail channels on a quarter of the texels against 16 channels), and at 2048²
    # the SIP runs in one piece instead of four tiles whose 32-texel halos add half its work.
    lr_tile = max(64, (tile // 2) // 4 * 4)
    with torch.inference_mode():
        t_sip = tiled(lambda z: model.sip(z[:, :3], z[:, 3:]), x, lr_tile, 32, s)
        t_sip = t_sip[..., :h * s, :h * s]
        if t_sip.shape[-1] != mask.shape[-1]:
            t_sip = F.interpolate(t_sip, size=mask.shape[-2:], mode="bilinear", align_corners=False)
        t_sip = t_sip * mask
        if sip_only:
            return t_sip
        return model.refine(t_sip, views, mask, tile=tile)


def _solve_tv(views, omega, observed, layout: UVLayout, t0, settings, weight, iterations, device, progress):
    """The variational energy (spec §3) from ``t0``; λ = ``weight`` times the mean coverage of observed texels."""
    import torch

    from .variational import ChartGradient, solve_tv

    size = layout.mask.shape[0]
    t0 = t0 if torch.is_tensor(t0) else torch.from_numpy(t0.reshape(size, size, 3)).permute(2, 0, 1)[None]
    seams = None
    if settings.seams:
        estimate = t0[0].permute(1, 2, 0).detach().cpu().numpy()
        seams = torch.from_numpy(agreeing_seams(layout.seams, estimate, layout.inside)).to(device)
    D = ChartGradient(torch.from_numpy(layout.same_chart_right())[None, None].to(device),
                      torch.from_numpy(layout.same_chart_down())[None, None].to(device), seams)
    lam = weight * float(omega[observed].mean())
    with torch.inference_mode():
        # In the default layout: its slicing and per-texel reductions over RGB run no faster channels-last.
        return solve_tv(views, t0.to(device).contiguous(), D, lam, iterations, settings.tolerance, progress)


def _tv_weight(settings: TextureSettings, scale: int) -> float:
    """The variational's λ: its setting, else TV_WEIGHT of the scale."""
    return TV_WEIGHT[scale] if settings.tv_weight is None else settings.tv_weight


def _polish_weight(settings: TextureSettings, scale: int, blur) -> float:
    """The learned polish's λ: its own setting, else POLISH_TV_WEIGHT for sharp photos, else the variational's."""
    if settings.polish_tv_weight is not None:
        return settings.polish_tv_weight
    if blur_sigma(blur) <= POLISH_SHARP_BLUR:
        return POLISH_TV_WEIGHT[scale]
    return _tv_weight(settings, scale)


def super_resolve(mesh: TriMesh, views: List[View], size: Union[int, str], method: str = "learned",
                  settings: Optional[TextureSettings] = None, progress=None, sip_only: bool = False) -> TextureResult:
    """Bake an ``size``² texture of ``mesh`` from calibrated ``views`` (photos in linear RGB).

    ``size`` "auto": the largest size at or below x4 the photos' own resolution on the mesh.
    Views that see nothing of the mesh, or whose depth map or silhouette contradicts it, are left
    out (``TextureResult.left_out`` names them). ``sip_only`` (learned method): skip the multi-view
    block (the single-image prior alone; an ablation for benchmarks).
    """
    start = time.perf_counter()
    settings = settings or TextureSettings()
    progress = as_progress(progress)
    views = list(views)
    _check_inputs(mesh, views, size, method)
    blur = check_blur(settings.blur)
    from ..device import torch_device

    device = torch_device(settings.device)

    def check_fits(views, size, blur, visible=None, scale=settings.scale or 4):
        # x4 (unless fixed) bounds the estimate until the probe has measured the scale.
        check_memory(_estimate_bytes(mesh, views, size, scale, method, blur, visible),
                     f"a {size}x{size} {method} texture from {len(views)} views",
                     "choose a smaller texture size, fewer views or smaller photos")

    if size != "auto":
        check_fits(views, int(size), blur)  # first of all: even the agreement check scales with the views
    views, left_out, visible = check_agreement(mesh, views, progress.sub(0.0, 0.02))
    # Settled before the unwrap and the solve, which scale with the size.
    size = texture_size(mesh, [v.camera for v in views], size, visible=visible)
    check_fits(views, size, blur, visible)
    faces_seen = dict(zip((v.name for v in views), visible))

    unwrapped = mesh.uv is None
    if unwrapped:
        progress(0.02, "unwrapping UVs (xatlas)")
        mesh = unwrap(mesh, size)
    layout = uv_layout(mesh, size)
    eff = native_scale(mesh, [v.camera for v in views], size, progress.sub(0.02, 0.05), visible)
    check_scale(eff, size)
    scale = settings.scale or (4 if eff >= 3.0 else 2)
    if scale not in (2, 4):
        raise InputError(f"texture scale {scale} is not supported; use 2 or 4")

    size_lr = max(4, int(round(size / scale)))
    shifts, focal_scales = {}, {}
    if settings.register and len(views) > 1:
        views, shifts, focal_scales = _register(mesh, views, min(size, 2 * size_lr), left_out, progress.sub(0.05, 0.1))
    t_lr, seen, detail = _lr_blend(mesh, views, size_lr, progress.sub(0.1, 0.2))
    if method == "blend":
        estimate = BlurEstimate(0.0, "not used: the blend averages the photos")
    elif blur == "auto":
        estimate = estimate_blur(mesh, views, min(size, max(16, int(round(2 * size / eff)))), detail, seen,
                                 progress.sub(0.2, 0.3))
    else:
        estimate = BlurEstimate(blur, "given")
    if blur == "auto" and method != "blend":
        check_fits(views, size, estimate.sigma, [faces_seen[v.name] for v in views], scale)
    ops_hr = build_operators(mesh, views, size, scale, progress.sub(0.3, 0.5), estimate.sigma)
    footprint = best_footprint(ops_hr)
    stacked = StackedOperator.of(ops_hr)
    omega = stacked.coverage()
    observed = observed_texels(omega)
    if method == "blend":
        texture = _to_image(_bicubic(t_lr, size))
    elif method == "variational":
        t0 = push_pull(stacked.back_project().reshape(size, size, 3), observed.reshape(size, size))
        texture = _to_image(_solve_tv(_torch_views(stacked, size, device), omega, observed, layout, t0, settings,
                                      _tv_weight(settings, scale), settings.iterations, device, progress.sub(0.5, 0.98)))
    else:
        import torch

        progress(0.5, "learned super-resolution")
        model = load_model(scale, device, settings.weights_dir)
        model.cg_iterations = settings.cg_iterations or model.cg_iterations
        tv = _torch_views(stacked, size, device)
        mask = torch.from_numpy(layout.mask.astype(np.float32))[None, None].to(device)
        mask_lr = torch.from_numpy(uv_layout(mesh, size_lr).mask.astype(np.float32))[None, None].to(device)
        x_lr = torch.from_numpy(t_lr).permute(2, 0, 1)[None].to(device)
        t = _learned(model, x_lr, mask_lr, mask, tv, settings.tile, sip_only)
        polish = POLISH_ITERATIONS[scale] if settings.polish_iterations is None else settings.polish_iterations
        if not sip_only and polish > 0:
            # PROPOSAL: a short run of the variational solver from the network's estimate. TV alone
            # converges slowly in the directions the views leave undetermined, where the network's
            # prior has filled in detail, so the polish keeps that detail and removes what is
            # inconsistent with the photos: +0.3 to +0.6 dB over either alone on held-out content.
            progress(0.85, "learned super-resolution: variational polish")
            weight = _polish_weight(settings, scale, estimate.sigma)
            t = _solve_tv(tv, omega, observed, layout, t.clamp(0.0, 1.0), settings, weight, polish, device,
                          progress.sub(0.85, 0.98))
        texture = _to_image(t)
    progress(0.98, "padding charts")
    texture = push_pull(np.where(layout.mask[..., None], np.clip(texture, 0, 1), 0), layout.mask)
    return TextureResult(texture=texture.astype(np.float32), observed=(observed.reshape(size, size) & layout.mask),
                         coverage=omega.reshape(size, size), footprint=footprint.reshape(size, size),
                         uv=mesh.uv, unwrapped=unwrapped, scale=eff, method=method,
                         seconds=time.perf_counter() - start, blur=estimate.sigma, blur_how=estimate.how,
                         left_out=left_out, shifts=shifts, focal_scales=focal_scales)
