"""Train the MVSR network on Route A patch scenes and write ``core/texture/weights/mvsr_x{s}.pt`` + its card.

    python -m hifi3d.core.training.texture --scale 4 --sip-steps 1500 --joint-steps 1500

Stage A trains the single-image prior alone on LR blends (cheap); stage B trains SIP + MVA
jointly with random view subsets N ∈ {1, 2, 4, 8}; stage C (``--prior-steps``) trains the HR
Refiner and its data-consistency weight on the frozen stage-B network (``--init`` resumes from a
stage-B checkpoint). Validation (masked sRGB PSNR on held-out seeds ≥ 10000) picks the best
checkpoint, which is written whenever it improves (``--init`` resumes from it). Data: generated only:
procedural textures (core.synth.textures, incl. dead leaves) and textures cut from Blender renders
of random procedural 3D scenes (``--photo-textures``); ``--degraded`` adds scenes photographed
through camera windows, lens blur, exposure differences, noise, JPEG and residual pose error.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from ..synth.textures import procedural_texture
from ..texture.layout import push_pull
from ..texture.network import MVSR, SparseViews, srgb_encode
from ..texture.pipeline import WEIGHTS_DIR
from .texture_scenes import PatchScene, make_degraded_scene, make_patch_scene, patch_geometry, patch_scene

VIEW_COUNTS = (1, 2, 4, 8)
VAL_SEED = 10000


def load_blender_scenes(folder: str, texels: int, scale: int) -> list:
    """Route B scenes written by tools/render_texture_scenes.py (geometry rebuilt from the seed)."""
    scenes = []
    for path in sorted(Path(folder).glob("scene_*.npz")):
        data = np.load(path)
        images = [data[f"image_{k}"] for k in range(sum(1 for n in data.files if n.startswith("image_")))]
        texture, mesh, cameras, _ = patch_geometry(int(path.stem.split("_")[1]), texels, scale, len(images))
        if texture.shape != data["texture"].shape or not np.allclose(texture, data["texture"], atol=1e-6):
            raise SystemExit(f"{path} was rendered with other settings than --texels {texels} --scale {scale}")
        scenes.append(patch_scene(texture, mesh, cameras, images, scale))
    if not scenes:
        raise SystemExit(f"no scene_*.npz in {folder}")
    return scenes


def photo_textures(folder: str, count: int, texels: int, seed: int) -> list:
    """``count`` HR textures cut from the renders of tools/render_photo_textures.py: a random crop of
    ``texels`` or of twice that, area-averaged to ``texels`` (finer detail per texel)."""
    photos = [np.load(path)["image"] for path in sorted(Path(folder).glob("photo_*.npz"))]
    if not photos:
        raise SystemExit(f"no photo_*.npz in {folder}")
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        photo = photos[i % len(photos)]
        k = int(rng.integers(1, 3)) if min(photo.shape[:2]) >= 2 * texels else 1
        r, c = (int(rng.integers(0, n - k * texels + 1)) for n in photo.shape[:2])
        crop = photo[r:r + k * texels, c:c + k * texels].reshape(texels, k, texels, k, 3).mean((1, 3))
        out.append(np.ascontiguousarray(crop[:, ::-1] if rng.random() < 0.5 else crop, np.float32))
    return out


def lr_blend(scene: PatchScene, subset) -> tuple:
    """Weighted average of the subset's photos at LR texture size, holes push-pull filled."""
    r = int(round(math.sqrt(scene.lr[0].n_texels)))
    num = np.zeros((r * r, 3), np.float32)
    den = np.zeros(r * r, np.float32)
    for i in subset:
        o = scene.lr[i]
        num += o.A.T @ (o.weight[:, None] * o.y)
        den += o.A.T @ o.weight
    observed = den > 1e-3 * max(float(np.median(den[den > 0])) if (den > 0).any() else 1.0, 1e-12)
    t = np.where(observed[:, None], num / np.maximum(den, 1e-12)[:, None], 0).reshape(r, r, 3)
    return push_pull(t.astype(np.float32), observed.reshape(r, r))


def batch_views(scenes, subsets, device="cpu") -> SparseViews:
    """Block-diagonal operator over a batch of scenes, each restricted to its view subset."""
    A = sp.block_diag([sp.vstack([s.hr[i].A for i in sub]) for s, sub in zip(scenes, subsets)], format="csr",
                      dtype=np.float32)
    w = np.concatenate([s.hr[i].weight for s, sub in zip(scenes, subsets) for i in sub])
    y = np.concatenate([s.hr[i].y for s, sub in zip(scenes, subsets) for i in sub])
    P = scenes[0].texture.shape[0]
    return SparseViews(A, w, y, (len(scenes), P, P), device)


def make_batch(scenes, subsets, scale):
    t_lr = torch.from_numpy(np.stack([lr_blend(s, sub) for s, sub in zip(scenes, subsets)])).permute(0, 3, 1, 2)
    gt = torch.from_numpy(np.stack([s.texture for s in scenes])).permute(0, 3, 1, 2)
    views = batch_views(scenes, subsets)
    B, _, P, _ = gt.shape
    mask = torch.ones(B, 1, P, P)
    mask_lr = torch.ones(B, 1, P // scale, P // scale)
    observed = (views.omega > 1e-3 * views.omega[views.omega > 0].median()).float()
    loss_mask = observed.clone()
    m = 2 * scale
    loss_mask[..., :m, :] = 0
    loss_mask[..., -m:, :] = 0
    loss_mask[..., :, :m] = 0
    loss_mask[..., :, -m:] = 0
    return t_lr, mask_lr, mask, views, gt, loss_mask


def masked_l1(a, b, m):
    return ((srgb_encode(a) - srgb_encode(b)).abs() * m).sum() / (3 * m.sum().clamp_min(1))


def masked_psnr(a, b, m) -> float:
    err = ((torch.round(srgb_encode(a) * 255) - torch.round(srgb_encode(b) * 255)) ** 2 * m).sum()
    mse = err / (3 * m.sum().clamp_min(1))
    return float(10 * torch.log10(255.0 ** 2 / mse.clamp_min(1e-10)))


def random_subsets(rng, n, n_views):
    return [list(rng.permutation(n_views)[:int(rng.choice(VIEW_COUNTS))]) for _ in range(n)]


def validate(model, val_scenes, scale, rng_seed=0):
    """Mean masked PSNR (sRGB) of the full model and of SIP alone over fixed val subsets."""
    rng = np.random.default_rng(rng_seed)
    full, sip = [], []
    with torch.no_grad():
        for s in val_scenes:
            for n in (1, 8):
                sub = [list(rng.permutation(len(s.hr))[:n])]
                t_lr, mask_lr, mask, views, gt, lm = make_batch([s], sub, scale)
                out, t_sip = model(t_lr, mask_lr, mask, views)
                full.append((n, masked_psnr(out, gt, lm)))
                sip.append((n, masked_psnr(t_sip, gt, lm)))
    res = {}
    for name, vals in (("mvsr", full), ("sip", sip)):
        for n in (1, 8):
            res[f"{name}_psnr_{n}view"] = float(np.mean([v for k, v in vals if k == n]))
    return res


def cosine_lr(base, step, total, floor=1e-6):
    return floor + 0.5 * (base - floor) * (1 + math.cos(math.pi * min(step / max(total, 1), 1.0)))


def train(args) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    P = args.texels
    t0 = time.time()
    scenes = [make_patch_scene(args.seed * 100000 + i, P, args.scale, 8) for i in range(args.scenes)]
    route_b = load_blender_scenes(args.blender_scenes, P, args.scale) if args.blender_scenes else []
    scenes += route_b
    leaves_seed = args.seed * 100000 + 50000
    scenes += [make_patch_scene(leaves_seed + i, P, args.scale, 8,
                                texture=procedural_texture(P, leaves_seed + i, "deadleaves"))
               for i in range(args.dead_leaves)]
    photo_seed = args.seed * 100000 + 70000
    if args.photo_scenes:
        textures = photo_textures(args.photo_textures, args.photo_scenes, P, photo_seed)
        scenes += [make_patch_scene(photo_seed + i, P, args.scale, 8, texture=t) for i, t in enumerate(textures)]
    degraded_seed = args.seed * 100000 + 90000
    scenes += [make_degraded_scene(degraded_seed + i, P, args.scale, 8) for i in range(args.degraded)]
    # Validation under the training's conditions: degraded photos when the training has them.
    make_val = make_degraded_scene if args.degraded else make_patch_scene
    val = [make_val(VAL_SEED + i, P, args.scale, 8) for i in range(args.val_scenes)]
    print(f"data: {len(scenes)} train ({len(route_b)} Blender-rendered, {args.dead_leaves} dead leaves, "
          f"{args.photo_scenes} photo textures, {args.degraded} degraded) / "
          f"{len(val)} val scenes in "
          f"{time.time() - t0:.0f} s", flush=True)

    model = MVSR(args.scale, prior=args.prior_steps > 0)
    init_card = None
    if args.init:
        ckpt = torch.load(args.init, map_location="cpu", weights_only=True)
        missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=False)
        if unexpected or any(not k.startswith(("prior.", "mu_prior")) for k in missing):
            raise SystemExit(f"{args.init} does not match MVSR x{args.scale}: {missing} {unexpected}")
        card_path = Path(args.init).with_suffix(".json")
        init_card = json.loads(card_path.read_text()) if card_path.exists() else None
    log = []
    best = (-1.0, None, None)
    stopped = {}

    def run_stage(name, steps, params, lr):
        nonlocal best
        opt = torch.optim.Adam(params, lr=lr)
        for step in range(steps):
            if time.time() - t0 > args.max_minutes * 60:
                print(f"time limit reached in stage {name} at step {step}", flush=True)
                stopped[name] = step
                break
            for g in opt.param_groups:
                g["lr"] = cosine_lr(g["initial_lr"] if "initial_lr" in g else lr, step, steps)
            idx = rng.integers(len(scenes), size=args.batch)
            batch = [scenes[i] for i in idx]
            t_lr, mask_lr, mask, views, gt, lm = make_batch(batch, random_subsets(rng, args.batch, 8), args.scale)
            if name == "joint":
                out, t_sip = model(t_lr, mask_lr, mask, views)
                loss = masked_l1(out, gt, lm) + 0.2 * masked_l1(t_sip, gt, lm)
            elif name == "prior":
                with torch.no_grad():
                    t, aux, rhs = model.aggregate(model.sip(t_lr, mask_lr) * mask, views, mask)
                loss = masked_l1(model.restore(t, views, mask, aux, rhs), gt, lm)
            else:
                loss = masked_l1(model.sip(t_lr, mask_lr), gt, lm)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if (step + 1) % args.val_every == 0 or step + 1 == steps or time.time() - t0 > args.max_minutes * 60:
                metrics = validate(model, val, args.scale)
                entry = {"stage": name, "step": step + 1, "loss": loss.item(), "seconds": time.time() - t0, **metrics}
                log.append(entry)
                print(json.dumps(entry), flush=True)
                score = metrics["mvsr_psnr_8view"] + metrics["mvsr_psnr_1view"]
                if name != "sip" and score > best[0]:
                    best = (score, {k: v.clone() for k, v in model.state_dict().items()}, entry)
                    save(best[1], best[2])

    out_dir = Path(args.output_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = f"mvsr_x{args.scale}"
    stages = {"sip": args.sip_steps, "joint": args.joint_steps, "prior": args.prior_steps}

    def save(state, best_entry):
        """Write the checkpoint ``state`` and its card (resumable with ``--init``)."""
        torch.save({"scale": args.scale, "steps": model.steps, "prior": model.prior is not None,
                    "state_dict": state}, out_dir / f"{name}.pt")
        card = {
            "model": f"MVSR (SIP-S + {model.steps}-step MVA{' + HR Refiner' if model.prior is not None else ''}), "
                     f"x{args.scale}",
            "parameters": sum(p.numel() for p in model.parameters()),
            "data": (f"Route A: {args.scenes} training scenes (seeds {args.seed * 100000}..), procedural textures "
                     f"{P}x{P} (core.synth.textures, all families) on relief patches, 8 views each rendered by our "
                     f"area-sampling renderer (q={args.scale + 2}) + sRGB noise 1/255"
                     + (f"; Route B: {len(route_b)} scenes of the same generator rendered by Blender Cycles "
                        f"(tools/render_texture_scenes.py {args.blender_scenes_command})" if route_b else "")
                     + (f"; {args.dead_leaves} Route A scenes with dead-leaves textures (seeds {leaves_seed}..)"
                        if args.dead_leaves else "")
                     + (f"; {args.photo_scenes} Route A scenes with textures cut from Blender renders of random "
                        f"procedural 3D scenes (tools/render_photo_textures.py {args.photo_textures_command}; seeds "
                        f"{photo_seed}..)" if args.photo_scenes else "")
                     + (f"; {args.degraded} degraded Route A scenes (seeds {degraded_seed}..; "
                        "core.training.texture_scenes.random_degradation: box, Blackman-Harris 1.5 px or that plus "
                        "a lens blur of 0.3-1.5 px, JPEG 75-95, noise, exposure, residual pose error; the operator "
                        "assumes the blur the estimate would read)" if args.degraded else "")
                     + f"; validation: {args.val_scenes} {'degraded ' if args.degraded else ''}scenes, seeds "
                       f"{VAL_SEED}.. (held-out seeds)"),
            "seed": args.seed,
            "steps": {**{k: stopped.get(k, n) for k, n in stages.items()}, "batch": args.batch, "planned": stages,
                      "time_limit_minutes": args.max_minutes},
            "best_checkpoint": best_entry,
            "training_seconds": round(time.time() - t0, 1),
            "device": f"cpu ({platform.processor() or platform.machine()}), torch {torch.__version__}, "
                      f"{args.threads} thread(s), shared 2-core machine",
            "validation_route_a": log[-1] if log else None,
            "validation_log": log,
            "command": "python -m hifi3d.core.training.texture " + " ".join(sys.argv[1:]),
        }
        if init_card is not None:  # resumed from a checkpoint: keep how that was made
            card["init"] = {k: init_card.get(k) for k in ("command", "data", "steps", "best_checkpoint",
                                                           "training_seconds", "device", "validation_log", "init")}
        card_path = out_dir / f"{name}.json"
        if card_path.exists():  # keep the Blender-rendered validation written by bench/texture.py
            old = json.loads(card_path.read_text())
            if "validation_blender" in old:
                card["validation_blender"] = old["validation_blender"]
        card_path.write_text(json.dumps(card, indent=2))
        return card

    if args.init:   # the starting point is the checkpoint to beat
        entry = {"stage": "init", "step": 0, "seconds": time.time() - t0, **validate(model, val, args.scale)}
        log.append(entry)
        print(json.dumps(entry), flush=True)
        best = (entry["mvsr_psnr_8view"] + entry["mvsr_psnr_1view"],
                {k: v.clone() for k, v in model.state_dict().items()}, entry)
    run_stage("sip", args.sip_steps, model.sip.parameters(), args.lr)
    sip_params = list(model.sip.parameters())
    mva = [p for n, p in model.named_parameters() if n.startswith(("correction.", "mu"))
           and not n.startswith("mu_prior")]
    params = [{"params": mva, "lr": args.lr, "initial_lr": args.lr},
              {"params": sip_params, "lr": args.lr * 0.1, "initial_lr": args.lr * 0.1}]
    run_stage("joint", args.joint_steps, params, args.lr)
    if model.prior is not None:
        if best[1] is not None:
            model.load_state_dict(best[1])
        run_stage("prior", args.prior_steps, list(model.prior.parameters()) + [model.mu_prior], args.lr)
    if best[1] is not None:
        model.load_state_dict(best[1])
    if best[1] is None:   # no stage that validates ran: keep the model as it is
        best = (best[0], model.state_dict(), log[-1] if log else None)
    return save(best[1], best[2])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scale", type=int, choices=(2, 4), default=4)
    p.add_argument("--texels", type=int, default=128, help="HR patch size P (LR patch P/scale)")
    p.add_argument("--scenes", type=int, default=240)
    p.add_argument("--val-scenes", type=int, default=12)
    p.add_argument("--sip-steps", type=int, default=1500)
    p.add_argument("--joint-steps", type=int, default=1500)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--prior-steps", type=int, default=0, help="stage C: train the HR Refiner (0: no Refiner)")
    p.add_argument("--blender-scenes", help="folder of Route B scenes (tools/render_texture_scenes.py) to add")
    p.add_argument("--blender-scenes-command", default="", help="how that folder was made (for the card)")
    p.add_argument("--dead-leaves", type=int, default=0, help="extra Route A scenes with dead-leaves textures")
    p.add_argument("--photo-textures", help="folder of tools/render_photo_textures.py renders to cut textures from")
    p.add_argument("--photo-textures-command", default="", help="how that folder was made (for the card)")
    p.add_argument("--photo-scenes", type=int, default=0, help="extra Route A scenes with those photo textures")
    p.add_argument("--degraded", type=int, default=0,
                   help="extra Route A scenes through camera windows, lens blur, JPEG, noise, exposure, pose error "
                        "(validation then uses degraded scenes too)")
    p.add_argument("--init", help="start from this checkpoint (e.g. a stage-B mvsr_x4.pt); its .json card is kept")
    p.add_argument("--output-dir", default=str(WEIGHTS_DIR), help="where mvsr_x{s}.pt and its card go")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--val-every", type=int, default=250)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-minutes", type=float, default=40.0, help="wall-time cap; the best checkpoint so far is kept")
    train(p.parse_args(argv))


if __name__ == "__main__":
    main()
