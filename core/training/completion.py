"""Train the KAPLAN U-Net on generated shapes and write the weights plus their JSON card.

    nice -n 10 python -m hifi3d.core.training.completion --seed 0 --shapes 200 --val-shapes 20 \
        --steps 6000 --workers 2 --out core/completion/weights

Fully determined by the command: shape i of the training set uses child i of
``SeedSequence(seed)``, validation shapes use ``SeedSequence(seed + 1)`` and also include the
held-out family ``torus_knot``; torch runs single-threaded with a fixed seed.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..completion import descriptor
from ..completion.network import KaplanUNet
from ..completion.pipeline import WEIGHTS
from ..synth import shapes
from . import completion_data

MISSING_WEIGHT = 2.0


def _tensors(data, idx, device):
    V_in = torch.from_numpy(data["V_in"][idx]).to(device).float()
    D_in = torch.from_numpy(data["D_in"][idx].astype(np.float32)).to(device)
    x = torch.stack([V_in, D_in], 2).flatten(1, 2)
    V_gt = torch.from_numpy(data["V_gt"][idx]).to(device).float()
    D_gt = torch.from_numpy(data["D_gt"][idx].astype(np.float32)).to(device)
    return x, V_in, V_gt, D_gt


def loss_fn(logits, depth, V_in, V_gt, D_gt, disk, pos_weight):
    """Disk-masked weighted BCE on valid flags + L1 on the depth of truly valid cells."""
    weight = disk * (1 + (MISSING_WEIGHT - 1) * V_gt * (1 - V_in))
    bce = F.binary_cross_entropy_with_logits(logits, V_gt, weight=weight,
                                             pos_weight=torch.tensor(pos_weight, device=logits.device),
                                             reduction="sum") / disk.sum() / logits.shape[0]
    depth_w = weight * V_gt
    l1 = (depth_w * (depth - D_gt).abs()).sum() / depth_w.sum().clamp(min=1)
    return bce + l1


@torch.no_grad()
def evaluate(model, data, disk, device, batch=512):
    """Missing-cell recall / new-cell precision at sigma > 0.5 and depth error on missing cells."""
    model.eval()
    tp = fn = fp = 0
    depth_err = depth_n = 0.0
    for s in range(0, len(data["V_in"]), batch):
        idx = np.arange(s, min(s + batch, len(data["V_in"])))
        x, V_in, V_gt, D_gt = _tensors(data, idx, device)
        logits, depth = model(x)
        pred = (logits > 0) & (V_in < 0.5) & (disk > 0)
        missing = (V_gt > 0.5) & (V_in < 0.5) & (disk > 0)
        tp += int((pred & missing).sum())
        fn += int((~pred & missing).sum())
        fp += int((pred & ~(V_gt > 0.5)).sum())
        depth_err += float((depth - D_gt).abs()[pred & missing].sum())
        depth_n += int((pred & missing).sum())
    model.train()
    recall, precision = tp / max(tp + fn, 1), tp / max(tp + fp, 1)
    return {"missing_cell_recall": recall, "new_cell_precision": precision,
            "missing_cell_f1": 2 * recall * precision / max(recall + precision, 1e-9),
            "missing_depth_mae_over_r": depth_err / max(depth_n, 1)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shapes", type=int, default=400)
    p.add_argument("--val-shapes", type=int, default=40)
    p.add_argument("--steps", type=int, default=8000)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--workers", type=int, default=1, help="processes for data generation")
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--out", default=str(WEIGHTS.parent))
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    device = torch.device("cpu")
    started = time.time()
    log = lambda msg: print(f"[{time.time() - started:7.1f}s] {msg}", flush=True)

    dcfg, gcfg = descriptor.DescriptorConfig(), completion_data.GeneratorConfig()
    train = completion_data.generate(args.seed, args.shapes, gcfg, dcfg, workers=args.workers,
                             progress=lambda f, m: log(f"train data {m}") if m.endswith("0/" + str(args.shapes)) else None)
    val = completion_data.generate(args.seed + 1, args.val_shapes, gcfg, dcfg,
                           families=shapes.TRAIN_FAMILIES + shapes.HELD_OUT_FAMILIES, workers=args.workers)
    gen_seconds = time.time() - started
    disk_np = descriptor.disk_mask(dcfg.grid)
    valid_frac = train["V_gt"][..., disk_np].mean()
    pos_weight = float(np.clip((1 - valid_frac) / valid_frac, 1, 5))
    log(f"{len(train['V_in'])} train / {len(val['V_in'])} val pairs, pos_weight {pos_weight:.2f}")

    model = KaplanUNet(dcfg.planes, args.width).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps, eta_min=1e-5)
    disk = torch.from_numpy(disk_np).float().to(device)[None, None]
    order_rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    best, history = None, []
    for step in range(1, args.steps + 1):
        idx = order_rng.integers(0, len(train["V_in"]), args.batch)
        x, V_in, V_gt, D_gt = _tensors(train, idx, device)
        logits, depth = model(x)
        loss = loss_fn(logits, depth, V_in, V_gt, D_gt, disk, pos_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % args.eval_every == 0 or step == args.steps:
            metrics = evaluate(model, val, disk, device)
            history.append({"step": step, "loss": loss.item(), **metrics})
            log(f"step {step} loss {loss.item():.4f} {metrics}")
            if best is None or metrics["missing_cell_f1"] > best["missing_cell_f1"]:
                best = {"step": step, **metrics}
                torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, out / "kaplan_unet.pt")
    card = {
        "model": "KaplanUNet", "width": args.width, "descriptor": asdict(dcfg), "radii": list(completion_data.RADII),
        "generator": {"seed": args.seed, "train_shapes": args.shapes, "val_shapes": args.val_shapes,
                      "train_families": list(shapes.TRAIN_FAMILIES),
                      "val_families": list(shapes.TRAIN_FAMILIES + shapes.HELD_OUT_FAMILIES),
                      **asdict(gcfg), "gt_points": completion_data.GT_POINTS},
        "data": {"train_pairs": int(len(train["V_in"])), "val_pairs": int(len(val["V_in"])),
                 "generation_seconds": round(gen_seconds, 1)},
        "training": {"steps": args.steps, "batch": args.batch, "lr": args.lr, "optimizer": "Adam + cosine",
                     "pos_weight": pos_weight, "seconds": round(time.time() - started - gen_seconds, 1),
                     "device": f"{device} ({torch.get_num_threads()} thread)", "torch": torch.__version__},
        "best_checkpoint": best, "validation_history": history,
        "trained_only_on": "procedurally generated shapes (core.synth.shapes); no pymeshlab or Blender meshes",
        "command": "python -m hifi3d.core.training.completion " + " ".join(shlex.quote(a) for a in
                                                                       (argv if argv is not None else sys.argv[1:])),
    }
    (out / "kaplan_unet.json").write_text(json.dumps(card, indent=2) + "\n")
    log(f"done; best {best}")


if __name__ == "__main__":
    main()
