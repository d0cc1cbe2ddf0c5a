"""Coarse-to-fine KAPLAN completion: add points only where the network sees missing surface.

A noisy scan (``denoise.noise_level`` above ``max_noise`` spacings, just above a clean scan's level)
is first replaced by a working copy moved onto its local surface (``denoise``); descriptors, network,
filters and the new points all come from that copy, and the output keeps the input's own points.
On the copy the drift test is tighter (``denoised_drift``: ring by ring its fill drifts farther off
the surface) and the closure runs without the facets (``closure``). With the closure, the copy
brings the generated validation's recall at a noise of 0.1 % of the diagonal from 0.69 (the noisy
input, unclosed) to 0.79, and at 0.25 % from 0.71 (the copy, unclosed) to 0.76.

Per level (radius r, coarse to fine) and pass:

1. the level's support = the input, voxel-subsampled to half a cell, plus the points this level
   has already added;
2. representative queries = one support point per r/2 voxel (so neighbouring descriptors overlap
   about 3-fold), plus the points coarser levels added (queries *inside* holes, so a fine level
   reaches the middle of a hole wider than its radius);
3. batched U-Net inference; *missing* cells = predicted valid, not within ``dilation`` cells of an
   observed cell, in a component of at least ``min_component`` cells (sampling gaps are smaller);
4. back-projection of missing cells to 3D, inter-descriptor consistency (a candidate needs
   candidates of ``min_votes`` other queries in its voxel of ``vote_cells`` cells; the planes of one query
   share its mistakes, so they do not vote for each other), voxel fusion at the input's spacing;
5. the new points are snapped onto a local quadric of the observed sheet they sit on
   (``surface_fit.project``: a sheet-locking fit, so thin parts and creases are fitted one side at
   a time, and sheets that bend round within the fit, thin tubes, are refused); points that
   observed surface does not surround in their tangent plane (``surface_fit.enclosed``: past a
   real boundary such as a shell's edge, not in a hole) are dropped, and so are those that then
   sit on observed surface (within ``min_gap`` sampling spacings of an input point, measured
   locally where the cloud is sparser than elsewhere: nothing was missing there) or float above
   it (``surface_fit.floating``: off the plane of their nearest input points, as beside a thin
   plate or in a concave corner);
6. open borders: the input's boundary loops whose empty side faces away from the loop's own centre
   (a range scan's silhouette surrounds the observed surface, a hole's rim the missing one), or
   that are wider than any hole to fill and see nothing across within ``hole_reach`` (a shell's
   cut edge; ``borders``), are not holes: a candidate whose nearest observed point is about as
   near such a border is dropped (on every path), and every new point must also be surrounded by
   the *input* within ``hole_reach`` (not only by the fill), so a fill that slipped past a border
   cannot enclose the next pass's ring;
7. the rim path: where a hole has cut off the end of a thin part (a wing tip), nothing surrounds
   the missing piece, so points that ``rim_votes`` other queries agree on skip the enclosure test
   if the thin part's far face also ends at the rim (``surface_fit.two_sided``; an open sheet's
   edge has no far face).

Several passes per level grow a wide hole inward ring by ring, as each pass's points become
support and queries of the next. Ring by ring the fill drifts off the surface in the middle of a
wide hole, so after its passes a level drops points that a fit of the *input* across the hole
(where that is a smooth sheet) puts more than ``input_drift`` cells away. Coarse points are kept only where no finer level added points,
so fine levels refine what coarse levels found. Connected regions of fewer than
``min_hole_points`` new points are then dropped (sampling-gap fills, not holes). Input points are
never moved, removed or reordered. The default levels start at r = 0.2: its cells (0.025 of the
diagonal) place points only roughly, but its snap and enclosure span a hole several finer
neighbourhoods wide, and the finer levels then refine what it found (``_merge_levels``).
Last, on clean clouds (no noisier than ``closure.MAX_NOISE``) and denoised copies, ``closure_rounds``
rounds of a screened Poisson membrane through the input and the fill add its samples next to the
fill, where the rings stopped short of a wide hole's middle (``closure``).
"""
from __future__ import annotations

import functools
import json
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..device import torch_device
from ..errors import InputError
from ..memory import check_memory
from ..progress import as_progress
from ..types import coordinate_dtype
from . import borders, closure, denoise, descriptor, surface_fit

WEIGHTS = Path(__file__).parent / "weights" / "kaplan_unet.pt"
MIN_POINTS = 100
MAX_POINTS = 5_000_000
# New points closer than this many fill spacings belong to one region (the fill is voxel-fused at
# about one spacing, so a hole's points are linked and isolated sampling-gap fills are not).
HOLE_LINK = 3.0
# Where the local sampling spacing exceeds the cloud's by this factor, the sampling-gap test uses the
# local one (random sampling varies by less; a partly thinned scan by more).
UNEVEN = 1.4
# The coarsest trained cells must be at least this many sampling spacings wide; below, sampling gaps
# look like holes everywhere and the cloud is refused.
SPARSEST = 0.8
# The sector tests (``surface_fit.enclosed``) sample the surface at this many points per test radius:
# enough for every sector to hold some, and a bounded count per candidate at every radius (the
# input-only test at ``hole_reach`` would otherwise see thousands of points per candidate on fine levels).
SECTOR_SAMPLES = 12
# The drift test's widest fit, in level radii: deep in a hole wider than a level radius, a fit of one
# radius holds too little of the input to test a point (a faceted sphere's shadow kept its drifted middle).
DRIFT_SPAN = 2.0


@dataclass
class CompletionSettings:
    """Knobs of the completion; defaults were chosen on generated validation shapes only."""

    device: str = "cpu"
    radii: tuple = (0.2, 0.1, 0.05)      # level radii in units of the bounding-box diagonal
    passes: tuple = (4, 4, 4)            # passes per level (each grows about one ring into a wide hole)
    min_cell: float = 1.3                # a level's cells must be at least this many input spacings wide
    sparse_radius: float = 0.2           # the one level of clouds too sparse for all of ``radii`` (a trained radius)
    valid_threshold: float = 0.5         # sigma(logit) above which a cell is predicted valid
    dilation: int = 0                    # cells around observed cells that are never "missing"
    min_component: int = 6               # smaller missing components are sampling gaps
    min_votes: int = 1                   # other queries with a candidate in the same voting voxel (0: no vote)
    vote_cells: float = 2.0              # voting voxel size in cells (one cell is too strict for depth errors)
    fit_radius: float = 0.5              # neighbourhood of the snap's quadric (x level radius)
    max_shift: float = 3.0               # cells a snap may move a point (farther: network and surface disagree)
    sheet_band: float = 2.0              # cells: height band that tells the point's sheet from a nearby one
    max_residual: float = 0.5            # RMS residual (cells) of the quadric above which the sheet is not smooth
    max_bend: float = 2.0                # max principal curvature x fit radius of that quadric (tubes fail)
    max_rim_offset: float = 0.8          # observed centroid offset (x fit radius) beyond which a point is past an edge
    enclosure: float = 1.5               # radius (x level radius) within which observed surface must surround a new point
    min_sectors: int = 6                 # of 8 tangent-plane sectors that must hold observed points (0: no test)
    hole_reach: float = 0.3              # radius (x diagonal) within which the *input* must surround a new point
    reach_sectors: int = 7               # of 8 sectors the input must fill within ``hole_reach`` (0: no test)
    reach_belt: float = 0.6              # |height| / distance of the input points that count there
    border_gap: float = 2.0              # spacings: points nearly as near an open border as the input are dropped (0: keep)
    rim_votes: int = 6                   # other queries agreeing on a point past the rim of a thin part (0: never)
    min_gap: float = 1.5                 # new points are at least this many (local) input spacings from the input
    max_float: float = 1.5               # height above the plane of the nearest input points (x their spread; 0: no test)
    min_hole_points: int = 15            # a connected region of fewer new points is a sampling gap, not a hole
    input_drift: float = 1.0             # cells a point may lie off the input's own surface fitted at its hole's scale (0: no test)
    closure_rounds: int = 1              # rounds of the Poisson membrane across what the fill left open in a hole (``closure``; 0: none)
    max_noise: float = 0.08              # noise level (``denoise.noise_level``, spacings) above which the completion works on a denoised copy (0: never)
    denoised_drift: float = 0.6          # ``input_drift`` on a denoised copy, whose rings drift farther off the surface (0.5: a cube's stray 0.008 -> 0.037)
    batch_size: int = 256
    weights: str = str(WEIGHTS)


@functools.lru_cache(maxsize=4)
def load_model(weights: str, device: str):
    """The trained U-Net and its descriptor settings (read from the weight card)."""
    import torch

    from .network import KaplanUNet

    path = Path(weights)
    if not path.exists():
        raise InputError(f"KAPLAN weights not found at {path}; reinstall the extension or train them with "
                         "python -m hifi3d.core.training.completion (in the source tree)")
    card_path = path.with_suffix(".json")
    try:
        card = json.loads(card_path.read_text())
        cfg = descriptor.DescriptorConfig(**card["descriptor"])
        model = KaplanUNet(cfg.planes, card["width"])
        model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as err:
        raise InputError(f"KAPLAN weights {path} or their card {card_path.name} cannot be used ({err}); reinstall "
                         "the extension or retrain with the command in the card") from None
    return model.to(torch_device(device)).eval(), cfg


def validate_points(points, what: str = "the point cloud") -> np.ndarray:
    """(N, 3) float32 array or InputError naming ``what`` (e.g. the Blender object) and what to fix."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"{what}: points must be an (N, 3) array, got shape {arr.shape}")
    if len(arr) < MIN_POINTS:
        raise InputError(f"{what} has {len(arr)} points; completion needs at least {MIN_POINTS}")
    if len(arr) > MAX_POINTS:
        raise InputError(f"{what} has {len(arr):,} points; subsample it below {MAX_POINTS:,}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{what} contains NaN or infinite coordinates; remove those points first")
    lo, hi = arr.min(0), arr.max(0)
    if not np.linalg.norm(hi.astype(np.float64) - lo) > 0:
        raise InputError(f"{what}: all points are identical; there is no surface to complete")
    return arr


def point_spacing(cloud: np.ndarray, tree: cKDTree) -> float:
    """Typical distance between neighbouring samples, 1/sqrt(density).

    From the median 4th-neighbour distance (about 1.13/sqrt(density) for uniform samples); the
    nearest-neighbour distance would be half the spacing and make sparse clouds look dense.
    """
    probe = cloud[:: max(1, len(cloud) // 20000)]
    return float(np.median(tree.query(probe, k=5)[0][:, 4])) / 1.13


def complete(points, settings: CompletionSettings | None = None, progress=None):
    """Return (points, is_new): the input unchanged and in order, then the new points."""
    settings = settings or CompletionSettings()
    progress = as_progress(progress)
    original = validate_points(points)
    count = len(original)
    check_memory(count * 200 + 400e6, f"completing {count:,} points", "subsample the cloud first")
    progress(0.0, "loading the network")
    model, cfg = load_model(settings.weights, settings.device)

    lo, hi = original.min(0).astype(np.float64), original.max(0).astype(np.float64)
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    cloud = ((original - centre) / diag).astype(np.float32)
    input_tree = cKDTree(cloud)
    spacing = point_spacing(cloud, input_tree)
    noise = denoise.noise_level(cloud, input_tree, spacing)
    # a cloud too sparse for the default levels is not denoised: at its spacing a coarse surface's own
    # bend reads as noise (low-poly vertices: 0.10-0.17), and the copy smooths its detail away (a
    # low-poly furniture's vertices got 809 new points instead of 144, all stray)
    denoised = bool(settings.max_noise) and noise > settings.max_noise and spacing <= _dense_spacing(settings, cfg)
    if denoised:
        progress(0.01, "denoising a working copy of the scan")
        cloud = denoise.denoised(cloud, input_tree, spacing)
        input_tree = cKDTree(cloud)
        spacing = point_spacing(cloud, input_tree)
        if settings.input_drift:
            settings = replace(settings, input_drift=settings.denoised_drift)

    levels = _levels(settings, cfg, spacing)
    _check_density(settings, cfg, spacing, count, progress)
    progress(0.02, "finding open borders")
    open_border = borders.open_border_points(cloud, spacing, settings.hole_reach) if settings.border_gap \
        else np.zeros((0, 3), np.float32)
    border_tree = cKDTree(open_border) if len(open_border) else None
    added = []                                   # per level: new points (normalised)
    filling = progress.sub(0.03, 0.9)           # after the checks and the border search, never back
    for li, (radius, passes) in enumerate(levels):
        level_progress = filling.sub(li / len(levels), (li + 1) / len(levels))
        coarser = np.concatenate(added) if added else np.zeros((0, 3), np.float32)
        added.append(_run_level(model, cfg, settings, cloud, input_tree, border_tree, spacing, radius, passes,
                                coarser, level_progress))
    new = _merge_levels(added, [radius for radius, _ in levels], cfg)
    fill_spacing = max(spacing, max(radius for radius, _ in levels) / (2 * cfg.grid))
    new = _drop_small_regions(new, HOLE_LINK * fill_spacing, settings.min_hole_points)
    if settings.closure_rounds and len(new) and (denoised or noise <= closure.MAX_NOISE):
        new = np.concatenate([new, closure.closing_points(cloud, new, input_tree, spacing, border_tree,
                                                          settings.border_gap, settings.closure_rounds,
                                                          progress.sub(0.9, 1.0), denoised=denoised)])
    progress(1.0, f"added {len(new):,} points" if len(new) else "nothing needed filling: no holes found")
    dtype = coordinate_dtype(original)        # float64 in, float64 out: the input stays bit-exact
    out = np.concatenate([original.astype(dtype, copy=False), (new.astype(np.float64) * diag + centre).astype(dtype)])
    is_new = np.zeros(len(out), bool)
    is_new[count:] = True
    return out, is_new


def _local_spacing(tree, index, k=16):
    """Sampling spacing around the tree's points ``index``: the median over each one's ``k`` nearest
    points of their own spacing (4th-neighbour distance), so a hole's rim, whose points lack
    neighbours on one side, reads like the surface around it, while the sparse part of an unevenly
    sampled cloud reads sparse. Only for the points asked about: on a whole 1M-point cloud it takes 17 s."""
    neighbours = tree.query(tree.data[index], k=k)[1]
    ids, inverse = np.unique(neighbours, return_inverse=True)
    own = tree.query(tree.data[ids], k=5)[0][:, 4] / 1.13
    return np.median(own[inverse.reshape(neighbours.shape)], axis=1)


def _levels(settings, cfg, spacing):
    """(radius, passes) per level, coarse to fine, for a cloud of this sampling spacing.

    A level needs cells wider than the sampling gaps (``min_cell`` spacings), else sparsity looks
    like holes. The coarsest level spans holes for the finer ones to refine; alone it places points
    too roughly, so a cloud too sparse for the finer levels runs the coarsest of those alone, or,
    when even its cells are finer than 0.8 spacings (under about 4k points on a closed object),
    ``sparse_radius``, whose wider cells see holes that the finer levels take for sampling gaps.
    """
    levels = [(r, p) for r, p in zip(settings.radii, settings.passes)
              if 2 * r / cfg.grid >= settings.min_cell * spacing]
    if len(levels) > 1 or len(settings.radii) == 1 and levels:
        return levels
    finer = _finer_radius(settings)
    passes = settings.passes[list(settings.radii).index(finer)]
    return [(finer if 2 * finer / cfg.grid >= 0.8 * spacing else settings.sparse_radius, passes)]


def _finer_radius(settings) -> float:
    """The coarsest radius that may run alone: the second-coarsest level (the coarsest only spans holes
    for the finer ones), or the only one."""
    return sorted(settings.radii)[-2] if len(settings.radii) > 1 else settings.radii[0]


def _dense_spacing(settings, cfg) -> float:
    """The widest sampling spacing at which more than one level runs (the default levels)."""
    return 2 * _finer_radius(settings) / cfg.grid / settings.min_cell


def _check_density(settings, cfg, spacing, count, progress):
    """Refuse a cloud too sparse for every trained radius; warn, with the density that works, when
    it is too sparse for the default levels (it runs one coarse level, which misses holes on thin
    parts and may fill sampling gaps instead), before anything is added."""
    coarsest_cell = 2 * max(settings.sparse_radius, *settings.radii) / cfg.grid
    if coarsest_cell < SPARSEST * spacing:
        needed = count * (spacing * SPARSEST / coarsest_cell) ** 2
        raise InputError(f"the point cloud is too sparse to complete: {count:,} points about {spacing:.3g} of its "
                         f"diagonal apart, while the descriptor's coarsest cells ({coarsest_cell:.3g}) need spacings "
                         f"under {coarsest_cell / SPARSEST:.3g}, about {needed:,.0f} points on this surface; sample "
                         "the surface more densely (for a mesh, sample its faces, not its vertices)")
    works = _dense_spacing(settings, cfg)
    if spacing > works:
        needed = count * (spacing / works) ** 2
        message = (f"the point cloud is sparse for completion ({count:,} points about {spacing:.3g} of its diagonal "
                   f"apart): only one coarse level runs, which misses holes on thin parts and may fill sampling "
                   f"gaps instead; denser clouds (spacings under {works:.3g}, about {needed:,.0f} points) run "
                   "the default levels")
        warnings.warn(message, stacklevel=3)
        progress(0.01, "warning: " + message)


def _run_level(model, cfg, settings, cloud, input_tree, border_tree, spacing, radius, passes, coarser, progress):
    base = cloud[descriptor.voxel_subsample(cloud, descriptor.level_spacing(radius, cfg))]
    level_new = np.zeros((0, 3), np.float32)
    base_tree = cKDTree(base)
    recent = base[borders.boundary(base, base_tree)[0]]   # where to look: hole rims, then each pass's fill
    if len(coarser):
        recent = np.concatenate([recent, coarser])
    for p in range(passes):
        if len(recent) == 0:
            break
        support = np.concatenate([base, level_new])
        queries = support[descriptor.voxel_subsample(support, radius / 2)]
        if len(coarser) and p == 0:
            queries = np.concatenate([queries, coarser[descriptor.voxel_subsample(coarser, radius / 2)]])
        queries = queries[cKDTree(recent).query(queries, distance_upper_bound=radius)[0] < radius]
        pass_progress = progress.sub(p / passes, (p + 1) / passes)
        found = _predict_new(model, cfg, settings, support, base, queries, radius, input_tree, border_tree,
                             spacing, pass_progress)
        if len(found) == 0:
            break
        level_new = np.concatenate([level_new, found])
        recent = found
    if len(level_new) and settings.input_drift:
        level_new = _off_input_surface_dropped(level_new, base, base_tree, radius, 2 * radius / cfg.grid, settings)
    return level_new


def _predict_new(model, cfg, settings, support, base, queries, radius, input_tree, border_tree, spacing, progress):
    import torch

    progress(0.0, f"descriptors at r={radius:g} ({len(queries)} queries)")
    support_tree = cKDTree(support)
    V_in, D_in = descriptor.compute(support, support_tree, queries, radius, cfg)
    x = descriptor.network_input(V_in, D_in)
    device = next(model.parameters()).device
    prob = np.empty(V_in.shape, np.float32)
    depth = np.empty(V_in.shape, np.float32)
    with torch.no_grad():
        for s in range(0, len(x), settings.batch_size):
            progress(0.2 + 0.6 * s / len(x), f"network at r={radius:g}")
            logits, d = model(torch.from_numpy(x[s:s + settings.batch_size]).to(device))
            prob[s:s + settings.batch_size] = torch.sigmoid(logits).cpu().numpy()
            depth[s:s + settings.batch_size] = d.cpu().numpy()
    missing = _missing_cells(prob > settings.valid_threshold, V_in, settings)
    progress(0.85, f"filtering at r={radius:g}")
    b, j, i, l = np.nonzero(missing)
    frames = descriptor.plane_frames(cfg.planes).astype(np.float32)
    centres = descriptor.cell_centres(cfg.grid).astype(np.float32)
    offset = centres[i, l, 0, None] * frames[j, 0] + centres[i, l, 1, None] * frames[j, 1] \
        + depth[b, j, i, l, None] * frames[j, 2]
    candidates = queries[b] + radius * offset
    cell = 2 * radius / cfg.grid
    votes = _votes(candidates, b, settings.vote_cells * cell)
    keep = votes >= settings.min_votes
    candidates, votes = _voxel_average(candidates[keep], max(spacing, radius / (2 * cfg.grid)), votes[keep])
    strong = votes >= settings.rim_votes if settings.rim_votes else np.zeros(len(candidates), bool)
    candidates = _on_surface(candidates, strong, support, support_tree, base, radius, cell, settings)
    if border_tree is not None and len(candidates):
        # past an open border the nearest observed point is on that border; the rim path too, since
        # a range scan's thin part can show a parallel sheet behind its silhouette (a stump's loop
        # is a hole's rim, ``borders``)
        away = border_tree.query(candidates)[0] > input_tree.query(candidates)[0] + settings.border_gap * spacing
        candidates = candidates[away]
    if len(candidates):
        distance, nearest = input_tree.query(candidates)
        local = _local_spacing(input_tree, nearest)
        there = np.where(local > UNEVEN * spacing, local, spacing)
        candidates = candidates[distance >= np.maximum(cell / 2, settings.min_gap * there)]
    if len(candidates) and settings.max_float:
        candidates = candidates[~surface_fit.floating(candidates, input_tree.data, input_tree, settings.max_float)]
    return candidates


def _off_input_surface_dropped(candidates, base, tree, radius, cell, settings):
    """``candidates`` without those deep in a hole that lie more than ``input_drift`` cells (per level
    radius of the fit) off the input's own surface fitted across the hole, over twice their distance
    from it: at most one radius, or at most ``DRIFT_SPAN`` radii where a fit of one radius holds too
    little of the input to test the point.

    Ring by ring, a wide hole's fill is fitted to the previous rings' fill, so small errors add up
    and the middle of the hole drifts off the surface. Where the input is a smooth sheet at that
    scale (the quadric fits it within ``max_residual``), its fit does not drift; where it is not
    (an edge, a thin tube within the span), the ring-by-ring fit is all there is and is kept.
    Points near the rim were fitted to the input already. ``tree``: the KD-tree of ``base``."""
    near_fit = settings.fit_radius * radius
    span = 2 * tree.query(candidates)[0]
    keep = np.ones(len(candidates), bool)
    untested = np.ones(len(candidates), bool)
    for widest, beyond in ((radius, near_fit), (DRIFT_SPAN * radius, radius)):    # rim points: the snap's own fit
        test = untested & (span > beyond)
        scale = np.ceil(np.log(np.clip(span, near_fit, widest) / near_fit) / np.log(1.5)).astype(np.int64)
        for step in np.unique(scale[test]):
            at = np.flatnonzero(test & (scale == step))
            fit_radius = near_fit * 1.5 ** step
            near = cKDTree(candidates[at]).query(base, distance_upper_bound=fit_radius)[0] < fit_radius
            normals = surface_fit.pca_normals(base, tree, where=near)
            snapped, smooth, _ = surface_fit.project(candidates[at], base, normals, tree, fit_radius, max_shift=np.inf,
                                                     band=settings.sheet_band * cell,
                                                     max_residual=settings.max_residual * cell, max_offset=np.inf)
            at, snapped = at[smooth], snapped[smooth]
            keep[at] = np.linalg.norm(snapped - candidates[at], axis=1) \
                <= settings.input_drift * cell * max(1.0, fit_radius / radius)
            untested[at] = False
    return candidates[keep]


def _on_surface(candidates, strong, support, support_tree, base, radius, cell, settings):
    """Candidates snapped onto their observed sheet, kept where that sheet surrounds them or, if
    ``strong``ly voted, where they continue a thin part whose two faces both end at the rim.

    Surrounded twice: by the support (input and this level's fill) within ``enclosure`` level
    radii, so a wide hole closes ring by ring, and by the input alone within ``hole_reach``, so
    that a fill that leaked past an open border (a range scan's silhouette) does not enclose its
    own next ring: a hole is observed surface all round, an open border has none beyond it."""
    if len(candidates) == 0:
        return candidates
    # the snap and the far-face test (after a snap of up to ``max_shift``) look no farther round a candidate
    reach = max(settings.fit_radius, 1.0) * radius + settings.max_shift * cell
    near = cKDTree(candidates).query(support, distance_upper_bound=reach)[0] < reach
    normals = surface_fit.pca_normals(support, support_tree, where=near)
    candidates, ok, fitted = surface_fit.project(candidates, support, normals, support_tree,
                                                 settings.fit_radius * radius, max_shift=settings.max_shift * cell,
                                                 band=settings.sheet_band * cell,
                                                 max_residual=settings.max_residual * cell,
                                                 max_offset=settings.max_rim_offset, max_bend=settings.max_bend)
    candidates, fitted, strong = candidates[ok], fitted[ok], strong[ok]
    if len(candidates) == 0 or not settings.min_sectors:
        return candidates
    coarse = descriptor.voxel_subsample(support, settings.enclosure * radius / SECTOR_SAMPLES)
    tree = cKDTree(support[coarse])
    keep = surface_fit.enclosed(candidates, fitted, support[coarse], tree, settings.enclosure * radius,
                                settings.min_sectors)
    if settings.reach_sectors and keep.any():
        observed = base[descriptor.voxel_subsample(base, settings.hole_reach / SECTOR_SAMPLES)]
        keep[keep] = surface_fit.enclosed(candidates[keep], fitted[keep], observed, cKDTree(observed),
                                          settings.hole_reach, settings.reach_sectors, belt=settings.reach_belt)
    rim = strong & ~keep
    if rim.any():
        # the far face must be observed, not grown by an earlier pass
        observed = coarse[coarse < len(base)]
        keep[rim] = surface_fit.two_sided(candidates[rim], fitted[rim], support[observed], normals[observed],
                                          cKDTree(support[observed]), radius, settings.sheet_band * cell)
    return candidates[keep]


def _missing_cells(predicted, V_in, settings):
    """Predicted-valid cells away from observed ones, in components of a useful size."""
    B, k, n, _ = V_in.shape
    flat_in = V_in.reshape(B * k, n, n)
    cross = ndimage.generate_binary_structure(2, 1)
    grown = ndimage.binary_dilation(flat_in, structure=cross[None], iterations=settings.dilation) \
        if settings.dilation else flat_in
    disk = descriptor.disk_mask(n)[None]
    missing = predicted.reshape(B * k, n, n) & ~grown & disk
    labels, count = ndimage.label(missing, structure=np.stack([np.zeros_like(cross), cross, np.zeros_like(cross)]))
    sizes = np.bincount(labels.ravel(), minlength=count + 1)
    big = sizes >= settings.min_component
    big[0] = False
    return big[labels].reshape(B, k, n, n)


def _votes(candidates, source, voxel_size):
    """Per candidate, how many other sources (queries) have candidates in its voxel.

    Voxel hashing instead of a radius search keeps this linear in the number of candidates.
    """
    if len(candidates) == 0:
        return np.zeros(0, np.int64)
    voxel = descriptor.voxel_keys(candidates, voxel_size)
    _, voxel = np.unique(voxel, return_inverse=True)
    voxel = voxel.ravel()
    pairs = np.unique(voxel * (int(source.max()) + 1) + source)
    sources_per_voxel = np.bincount(pairs // (int(source.max()) + 1), minlength=int(voxel.max()) + 1)
    return sources_per_voxel[voxel] - 1


def _voxel_average(points, voxel, votes):
    """One point per occupied voxel: the mean of the candidates in it (matches input density), and
    the most votes among them."""
    if len(points) == 0:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    _, inverse, counts = np.unique(descriptor.voxel_keys(points, voxel), return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    most = np.zeros(len(counts), np.int64)
    np.maximum.at(most, inverse, votes)
    return (sums / counts[:, None]).astype(np.float32), most


def _merge_levels(added, levels, cfg):
    """The finest level's points plus coarser points in places no finer level reached."""
    merged = added[-1]
    for points, radius in zip(added[-2::-1], levels[-2::-1]):
        if len(points) == 0:
            continue
        if len(merged):
            cell = 2 * radius / cfg.grid
            points = points[cKDTree(merged).query(points, distance_upper_bound=cell)[0] >= cell]
        merged = np.concatenate([merged, points])
    return merged


def hole_regions(points: np.ndarray, is_new: np.ndarray) -> np.ndarray:
    """(N,) int32: 0 for input points, 1..K for the new points' connected regions (one per filled
    hole, largest first), linked like the small-region filter: within ``HOLE_LINK`` spacings of the
    input or of the fill, whichever is coarser. For display (the spec's ``hole_id`` side output)."""
    ids = np.zeros(len(points), np.int32)
    points = np.asarray(points, np.float64)
    new, observed = points[is_new], points[~is_new]
    if len(new) < 5 or len(observed) < 5:
        ids[is_new] = 1
        return ids
    spacing = max(point_spacing(observed, cKDTree(observed)), point_spacing(new, cKDTree(new)))
    region = _regions(new, HOLE_LINK * spacing)
    by_size = np.argsort(-np.bincount(region), kind="stable")
    rank = np.empty_like(by_size)
    rank[by_size] = np.arange(len(by_size))
    ids[is_new] = rank[region] + 1
    return ids


def _regions(points, link):
    """Connected-component label per point, points linked within ``link``."""
    from scipy.sparse.csgraph import connected_components

    tree = cKDTree(points)
    return connected_components(tree.sparse_distance_matrix(tree, link, output_type="coo_matrix"), directed=False)[1]


def _drop_small_regions(points, link, min_points):
    """``points`` without the connected regions (points linked within ``link``) of fewer than ``min_points``.

    Random sampling leaves gaps of up to about two spacings, which the network sees as missing
    surface; their fills are isolated points or short chains, while a hole's fill is one region of
    many points."""
    if min_points <= 1 or len(points) == 0:
        return points
    region = _regions(points, link)
    return points[np.bincount(region)[region] >= min_points]
