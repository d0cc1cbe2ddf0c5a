"""Texture from Cycles photos with exact cameras and with cameras from real Structure-from-Motion.

    python bench/texture_sfm.py [--work /tmp/hifi3d-sfm] [--seeds 1701 1702] [--methods blend variational learned]

For each scene of bench/texture_conditions.py (rendered into WORK/scenes/<seed>/ unless already
there), the product bakes the texture through its CLI (``python -m hifi3d texture MESH SCENE --size N
--method M``, camera blur ``auto``) from:

- the views folders of conditions (a) box, (b) Blackman-Harris 1.5 px and (c) (b) + 1 px lens blur +
  JPEG 85, all with the exact cameras;
- a COLMAP workspace made by pycolmap (CPU) from the photos of (b) and (c): SIFT extraction (one
  SIMPLE_RADIAL camera for all photos), exhaustive matching, incremental mapping; the reconstruction
  is brought into the true frame by the similarity (Umeyama, ``pycolmap.estimate_sim3d``) from its
  camera centres and the points their optical axes reach at the object's distance to the true ones,
  then ``pycolmap.undistort_images`` writes the PINHOLE workspace the product reads.

Scores: PSNR dB / SSIM of 8-bit sRGB against the true texture over the texels the exact cameras
observe (the same texels for every run), and PSNR over the band of texels within 3 of a chart
border. SfM registration: images registered, mean reprojection error, camera-centre error after the
alignment, and the error on the surface: how far (photo pixels, and texels at the scene's scale)
a visible surface point lands from where the photo truly shows it, through the SfM camera.
Results are kept in WORK/results.json: a finished run is not run again.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import bpy  # noqa: F401  (must precede anything that loads pymeshlab)
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import texture_conditions  # noqa: E402
from texture import psnr_ssim  # noqa: E402

from hifi3d.core.io import read_image, read_obj, read_views_folder  # noqa: E402
from hifi3d.core.synth.shapes import sample_surface  # noqa: E402
from hifi3d.core.texture.formation import (StackedOperator, build_view_operator, observed_texels,  # noqa: E402
                                          rasterize_view)  # noqa: E402
from hifi3d.core.texture.layout import uv_layout  # noqa: E402

CONDITIONS = {"box": "(a) box", "blackman_harris": "(b) BH 1.5", "blur_jpeg": "(c) BH + blur 1 + JPEG 85"}
SFM_CONDITIONS = ("blackman_harris", "blur_jpeg")
BAND = 3             # texels from a chart border
THREADS = 2
SURFACE_SAMPLES = 4000


# -- scoring --------------------------------------------------------------------------------------

def score_masks(mesh, views, size: int, scale: int):
    """(observed, border band): texels the exact cameras observe, and those within ``BAND`` of a chart border."""
    from scipy.ndimage import binary_erosion

    omega = StackedOperator.of([build_view_operator(mesh, v.camera, size, scale) for v in views]).coverage()
    inside = uv_layout(mesh, size).inside
    observed = observed_texels(omega).reshape(size, size) & inside
    return observed, observed & ~binary_erosion(inside, iterations=BAND)


def score(png: Path, gt: np.ndarray, observed, band) -> dict:
    tex = read_image(png)
    p, s = psnr_ssim(tex, gt, observed)
    return {"psnr": round(p, 3), "ssim": round(s, 4), "band_psnr": round(psnr_ssim(tex, gt, band)[0], 3)}


def bake(mesh: Path, scene_dir: Path, size: int, method: str, out: Path) -> dict:
    """The product's CLI on one scene; its statistics JSON plus the warnings it printed."""
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "hifi3d", "texture", str(mesh), str(scene_dir),
           "--size", str(size), "--method", method, "--output", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[1:])} exited {proc.returncode}:\n{proc.stderr[-2000:]}")
    stats = json.loads(out.with_suffix(".json").read_text())
    stats["warnings"] = [line for line in proc.stderr.splitlines() if "warning" in line]
    return stats


# -- Structure-from-Motion ------------------------------------------------------------------------

def reconstruct(images: Path, work: Path):
    """pycolmap on the CPU: SIFT, exhaustive matching, incremental mapping; the largest model."""
    import pycolmap

    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = THREADS
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = THREADS
    pycolmap.match_exhaustive(db, matching_options=matching, device=pycolmap.Device.cpu)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads, options.random_seed = THREADS, 0
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options)
    if not models:
        raise RuntimeError(f"{images}: incremental mapping registered no model")
    return max(models.values(), key=lambda r: r.num_reg_images())


def align(rec, cameras: dict, target: np.ndarray):
    """Bring ``rec`` into the true frame: the similarity (Umeyama) from its camera centres to the true
    ones, then the one that maps each camera's centre and the point its optical axis reaches at the
    true distance to ``target`` onto the true ones. The axis points weigh an orientation error by what
    it does to the photo; the centres alone leave the frame's rotation to their ~10 mm of error
    (the cone's surface error: 0.66 px with the centres alone, 0.47 px with the axes)."""
    import pycolmap

    images = [im for im in rec.images.values() if im.has_pose and Path(im.name).stem in cameras]
    true = [cameras[Path(im.name).stem] for im in images]
    for with_axes in (False, True):
        src, tgt = [], []
        for im, cam in zip(images, true):
            src.append(im.projection_center())
            tgt.append(cam.center)
            if with_axes:
                depth = float(np.linalg.norm(target - cam.center))
                src.append(im.projection_center() + depth * im.cam_from_world().rotation.matrix()[2])
                tgt.append(cam.center + depth * cam.forward)
        sim = pycolmap.estimate_sim3d(np.array(src), np.array(tgt))
        if sim is None:
            raise RuntimeError("the similarity from the SfM cameras to the true ones did not converge")
        rec.transform(sim)
    return rec


def registration_stats(rec, cameras: dict, mesh, scale: float) -> dict:
    """Registration and, after the alignment, camera-centre and on-surface errors against the truth."""
    rng = np.random.default_rng(0)
    points, _ = sample_surface(mesh, SURFACE_SAMPLES, rng)
    centre_err, surface_px, distances = [], [], []
    target = mesh.vertices.mean(0)
    for im in rec.images.values():
        if not im.has_pose:
            continue
        cam = cameras[Path(im.name).stem]
        centre_err.append(float(np.linalg.norm(im.projection_center() - cam.center)))
        distances.append(float(np.linalg.norm(cam.center - target)))
        ras, _ = rasterize_view(mesh, cam)
        xy, z = cam.project(points)
        px = np.round(xy).astype(int)
        inside = (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
        px = np.clip(px, 0, [cam.width - 1, cam.height - 1])
        seen = inside & ras.hit[px[:, 1], px[:, 0]] & (z <= ras.depth[px[:, 1], px[:, 0]] + 0.01)
        for p, truth in zip(points[seen], xy[seen]):
            sfm = im.project_point(p.astype(np.float64))   # in the distorted photo, COLMAP's +0.5 pixel centres
            if sfm is not None:
                surface_px.append(float(np.linalg.norm(np.asarray(sfm).ravel() - 0.5 - truth)))
    cam = next(iter(rec.cameras.values()))
    true_f = next(iter(cameras.values())).K[0, 0]
    surface_px = np.array(surface_px)
    return {"registered": rec.num_reg_images(), "photos": len(cameras),
            "reprojection_px": round(rec.compute_mean_reprojection_error(), 3),
            "centre_error_mm": round(1000 * float(np.sqrt(np.mean(np.square(centre_err)))), 2),
            "centre_error_rel": round(float(np.sqrt(np.mean(np.square(centre_err)))) / float(np.mean(distances)), 5),
            "surface_px_mean": round(float(surface_px.mean()), 3),
            "surface_px_p90": round(float(np.percentile(surface_px, 90)), 3),
            "surface_texels_mean": round(float(surface_px.mean()) * scale, 2),
            "focal_error_rel": round(float(cam.mean_focal_length()) / true_f - 1, 5),
            "model": cam.model_name, "params": [round(float(x), 5) for x in cam.params]}


def sfm_workspace(images: Path, work: Path, cameras: dict, mesh, scale: float):
    """(the undistorted PINHOLE workspace in the true frame, registration statistics). Models already
    mapped in ``work`` are reused (the largest), so that a re-run does not repeat the mapping."""
    import pycolmap

    mapped = [pycolmap.Reconstruction(str(d)) for d in sorted((work / "sparse").glob("*")) if (d / "images.bin").exists()]
    rec = max(mapped, key=lambda r: r.num_reg_images()) if mapped else reconstruct(images, work)
    lo, hi = mesh.bounds()
    rec = align(rec, cameras, (lo + hi) / 2)
    stats = registration_stats(rec, cameras, mesh, scale)
    aligned = work / "aligned"
    aligned.mkdir(parents=True, exist_ok=True)
    rec.write(aligned)
    dense = work / "dense"
    pycolmap.undistort_images(dense, aligned, images)
    return dense, stats


# -- the bench ------------------------------------------------------------------------------------

def run(work: Path, seeds, methods, exact=tuple(CONDITIONS)):
    results_path = work / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}

    def save():
        results_path.write_text(json.dumps(results, indent=1))

    for seed in seeds:
        folder = work / "scenes" / str(seed)
        if not (folder / "scene.json").exists():
            texture_conditions.write_scene(folder, seed)
        info = json.loads((folder / "scene.json").read_text())
        mesh_path, size, scale = folder / "mesh.obj", info["texels"], int(round(info["scale"]))
        mesh, gt = read_obj(mesh_path), read_image(folder / "texture.png")
        views = read_views_folder(folder / "box", with_maps=False).views
        cameras = {v.name: v.camera for v in views}
        observed, band = score_masks(mesh, views, size, scale)
        res = results.setdefault(str(seed), {"object": info["object"], "scale": info["scale"], "views": info["views"],
                                             "photo": info["photo"], "size": size,
                                             "texels": int(observed.sum()), "band_texels": int(band.sum())})
        scenes = [(c, "exact", folder / c) for c in exact]
        for c in SFM_CONDITIONS:
            key = f"sfm:{c}"
            if key not in res:
                dense, stats = sfm_workspace(folder / c / "images", work / "sfm" / str(seed) / c, cameras, mesh,
                                             info["scale"])
                res[key] = {**stats, "workspace": str(dense)}
                save()
                print(f"seed {seed} {c} SfM: {json.dumps(stats)}", flush=True)
            scenes.append((c, "sfm", Path(res[key]["workspace"])))
        for condition, cams, scene_dir in scenes:
            for method in methods:
                key = f"{condition}:{cams}:{method}"
                if key in res:
                    continue
                png = work / "bakes" / str(seed) / f"{condition}_{cams}_{method}.png"
                stats = bake(mesh_path, scene_dir, size, method, png)
                res[key] = {**score(png, gt, observed, band), "blur_sigma": stats["blur_sigma"],
                            "blur": stats["blur"], "views": stats["views"], "seconds": stats["seconds"],
                            "shift_px_mean": _mean_shift(stats),
                            "warnings": stats["warnings"]}
                save()
                print(f"seed {seed} {key}: {json.dumps(res[key])}", flush=True)
    return {s: results[str(s)] for s in seeds}


def _mean_shift(stats: dict):
    """The mean length of the product's per-view sub-pixel shifts (photo pixels), None without any."""
    shifts = list(stats.get("view_shifts_px", {}).values())
    return round(float(np.mean(np.linalg.norm(shifts, axis=1))), 3) if shifts else None


def _cell(runs, key, field="psnr"):
    vals = [r[key][field] for r in runs if key in r]
    return float(np.mean(vals)) if len(vals) == len(runs) else None


def print_tables(results: dict, methods):
    runs = list(results.values())
    first = runs[0]
    n = len(runs)
    cols = [("box", "exact"), ("blackman_harris", "exact"), ("blackman_harris", "sfm"), None,
            ("blur_jpeg", "exact"), ("blur_jpeg", "sfm"), None]
    heads = ["(a) box, exact", "(b) BH, exact", "(b) BH, SfM", "drop", "(c) BH+blur+JPEG, exact",
             "(c) SfM", "drop"]
    for field, what in (("psnr", "PSNR dB / SSIM over observed texels"), ("band_psnr",
                                                                           f"PSNR dB over the {BAND}-texel border band")):
        print(f"\nx{round(first['scale'])}, {first['views']} photos of {first['photo']}², {first['size']}² texture, "
              f"{what} (mean of {n} scenes: {', '.join(r['object'] for r in runs)})")
        print("| method | " + " | ".join(heads) + " |")
        print("|---|" + "---|" * len(heads))
        for m in methods:
            cells, last = [], None
            for col in cols:
                if col is None:
                    exact = _cell(runs, f"{last[0]}:exact:{m}", field)
                    sfm = _cell(runs, f"{last[0]}:sfm:{m}", field)
                    cells.append("-" if exact is None or sfm is None else f"{sfm - exact:+.2f}")
                    continue
                last = col
                v = _cell(runs, f"{col[0]}:{col[1]}:{m}", field)
                s = _cell(runs, f"{col[0]}:{col[1]}:{m}", "ssim") if field == "psnr" else None
                cells.append("-" if v is None else f"{v:.2f}" + (f" / {s:.3f}" if s is not None else ""))
            print(f"| {m} | " + " | ".join(cells) + " |")
    print("\nPer scene: PSNR dB over observed texels; the product's camera blur estimate (sigma, photo px; -: blend, which keeps the box) in brackets")
    print("| scene | method | " + " | ".join(h for h, c in zip(heads, cols) if c) + " |")
    print("|---|---|" + "---|" * 5)
    for seed, r in results.items():
        for m in methods:
            cells = []
            for c in cols:
                if c is None:
                    continue
                v = r.get(f"{c[0]}:{c[1]}:{m}")
                blur = "-" if v is None or v["blur"].startswith("not used") else f"{v['blur_sigma']:.2f}"
                cells.append("-" if v is None else f"{v['psnr']:.2f} ({blur})")
            print(f"| {seed} {r['object']} | {m} | " + " | ".join(cells) + " |")
    print("\nSfM registration (pycolmap, CPU; after the similarity to the true cameras' centres and axes)")
    print("| scene | photos | registered | reprojection px | centre error mm (of distance) | surface error px mean / "
          "p90 | surface error texels | focal error | camera |")
    print("|---|---|---|---|---|---|---|---|---|")
    for seed, r in results.items():
        for c in SFM_CONDITIONS:
            s = r.get(f"sfm:{c}")
            if s is None:
                continue
            print(f"| {seed} {r['object']}, {CONDITIONS[c]} | {s['photos']} | {s['registered']} | "
                  f"{s['reprojection_px']:.2f} | {s['centre_error_mm']:.1f} ({100 * s['centre_error_rel']:.2f} %) | "
                  f"{s['surface_px_mean']:.2f} / {s['surface_px_p90']:.2f} | {s['surface_texels_mean']:.2f} | "
                  f"{100 * s['focal_error_rel']:+.2f} % | {s['model']} {s['params']} |")
    warned = [(seed, k, w) for seed, r in results.items() for k, v in r.items()
              if isinstance(v, dict) for w in v.get("warnings", [])]
    for seed, k, w in warned:
        print(f"warning ({seed} {k}): {w}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", default="/tmp/hifi3d-sfm", help="scenes, SfM workspaces, bakes and results.json")
    p.add_argument("--seeds", type=int, nargs="+", default=[1701, 1702])
    p.add_argument("--methods", nargs="*", default=["blend", "variational", "learned"])
    p.add_argument("--exact", nargs="*", choices=list(CONDITIONS), default=list(CONDITIONS),
                   help="the conditions baked with the exact cameras")
    p.add_argument("--table", action="store_true", help="print the tables from results.json, run nothing")
    args = p.parse_args()
    work = Path(args.work)
    if args.table:
        results = json.loads((work / "results.json").read_text())
        results = {str(s): results[str(s)] for s in args.seeds if str(s) in results}
    else:
        results = run(work, args.seeds, args.methods, args.exact)
    print_tables(results, args.methods)


if __name__ == "__main__":
    main()
