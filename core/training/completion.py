"""Train the KAPLAN U-Net on generated shapes, resumably, and write the weights plus their JSON card.

    nice -n 19 python -m hifi3d.core.training.completion --work /tmp/kaplan --shapes 600 \
        --steps 12000 --init core/completion/weights/kaplan_unet.pt --max-minutes 60
    nice -n 19 python -m hifi3d.core.training.completion --work /tmp/kaplan --resume --max-minutes 60

The pairs are generated once into ``WORK/data`` (``completion_data.DataSet``) and reused by every
later run. A checkpoint (model, optimizer, schedule, step, batch-order RNG, best so far, history)
is written to ``WORK/checkpoint.pt`` every ``--checkpoint-every`` steps and when time runs out;
``--resume`` continues from it exactly when the cached data is unchanged. The best checkpoint
(missing-cell F1 on the validation pairs) is ``WORK/kaplan_unet.pt`` with its card
``kaplan_unet.json``, which the pipeline reads (``CompletionSettings.weights``).

Training shapes are children of ``SeedSequence(seed)``, validation pairs of ``SeedSequence(seed + 1)``
(plus the held-out family ``torus_knot``); the default seed 1600 is disjoint from the shipped
net's (0, 1) and from every ``completion_eval`` seed (7301955..). Torch runs with a fixed seed.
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
from ..errors import InputError
from ..synth import shapes
from . import completion_data

MISSING_WEIGHT = 2.0
VAL_FAMILIES = shapes.TRAIN_FAMILIES + shapes.HELD_OUT_FAMILIES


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


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True, help="directory of the data cache, checkpoint, best weights and card")
    p.add_argument("--data", help="data cache directory (default WORK/data)")
    p.add_argument("--resume", action="store_true", help="continue from WORK/checkpoint.pt")
    p.add_argument("--seed", type=int, default=1600)
    p.add_argument("--shapes", type=int, default=600)
    p.add_argument("--val-shapes", type=int, default=40)
    p.add_argument("--steps", type=int, default=12000, help="total steps of the cosine schedule")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--width", type=int, default=16)
    p.add_argument("--init", help="weights to fine-tune from (same width), e.g. the shipped kaplan_unet.pt")
    p.add_argument("--primitive-share", type=float, default=completion_data.GeneratorConfig.primitive_share,
                   help="share of shapes that are deformed primitives (0: procedural families only)")
    p.add_argument("--scanner-share", type=float, default=completion_data.GeneratorConfig.scanner_share,
                   help="share of hole variants with a scanner's occlusion shadow (0: random_holes only)")
    p.add_argument("--workers", type=int, default=1, help="processes for data generation")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--device", default="cpu")
    p.add_argument("--eval-every", type=int, default=500)
    p.add_argument("--checkpoint-every", type=int, default=250)
    p.add_argument("--max-minutes", type=float, help="stop (with a checkpoint) after this many minutes")
    p.add_argument("--stop-step", type=int, help="stop (with a checkpoint) after this step, to resume later")
    p.add_argument("--data-minutes", type=float, help="train on the shards generated within this many minutes")
    return p.parse_args(argv)


# settings a resumed run takes from its checkpoint: they define the run
RUN_SETTINGS = ("seed", "shapes", "val_shapes", "steps", "batch", "lr", "width", "init", "eval_every",
                "primitive_share", "scanner_share")


def _card_of(weights):
    """The JSON card beside ``weights`` (kept in the new card, so the chain of runs is recorded)."""
    card = Path(weights).with_suffix(".json") if weights else None
    return json.loads(card.read_text()) if card and card.exists() else None


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    started = time.time()
    deadline = started + 60 * args.max_minutes if args.max_minutes else None
    log = lambda msg: print(f"[{time.time() - started:7.1f}s] {msg}", flush=True)
    work = Path(args.work)
    ckpt_path = work / "checkpoint.pt"
    state = None
    if args.resume:
        if not ckpt_path.exists():
            raise InputError(f"--resume: no checkpoint at {ckpt_path}; start without resume first")
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        for name in RUN_SETTINGS:
            setattr(args, name, state["settings"].get(name, getattr(args, name)))
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    device = torch.device(args.device)
    data_dir = Path(args.data) if args.data else work / "data"

    dcfg = descriptor.DescriptorConfig()
    gcfg = completion_data.GeneratorConfig(primitive_share=args.primitive_share, scanner_share=args.scanner_share)
    val_set = completion_data.DataSet(data_dir, "val", args.seed + 1, VAL_FAMILIES, gcfg, dcfg)
    train_set = completion_data.DataSet(data_dir, "train", args.seed, shapes.TRAIN_FAMILIES, gcfg, dcfg)
    data_deadline = started + 60 * args.data_minutes if args.data_minutes is not None else deadline
    gen_started = time.time()
    val_set.build(args.val_shapes, args.workers, progress=log)
    train_shapes = train_set.build(args.shapes, args.workers, data_deadline, progress=log)
    gen_seconds = time.time() - gen_started
    val, train = val_set.load(args.val_shapes), train_set.load(args.shapes)
    disk_np = descriptor.disk_mask(dcfg.grid)
    valid_frac = train["V_gt"][..., disk_np].mean()
    pos_weight = float(np.clip((1 - valid_frac) / valid_frac, 1, 5))
    log(f"{train_shapes} train shapes: {len(train['V_in'])} train / {len(val['V_in'])} val pairs, "
        f"pos_weight {pos_weight:.2f}")

    model = KaplanUNet(dcfg.planes, args.width).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.steps, eta_min=1e-5)
    disk = torch.from_numpy(disk_np).float().to(device)[None, None]
    order_rng = np.random.default_rng(args.seed)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        order_rng.bit_generator.state = state["order_rng"]
        torch.set_rng_state(state["torch_rng"])
        step, best, history, runs = state["step"], state["best"], state["history"], state["runs"]
        pos_weight, init_card = state["pos_weight"], state.get("init_card", _card_of(args.init))
        if state["train_pairs"] != len(train["V_in"]):
            log(f"the cached data changed since the checkpoint ({state['train_pairs']} -> {len(train['V_in'])} "
                "train pairs): the run continues on the new data, not exactly")
        log(f"resumed at step {step}")
    else:
        if args.init:
            model.load_state_dict(torch.load(args.init, map_location="cpu", weights_only=True))
        step, best, history, runs, init_card = 0, None, [], [], _card_of(args.init)
        if args.init:  # the initial weights are the best so far until a step beats them
            best = {"step": 0, **evaluate(model, val, disk, device)}
            history.append({**best, "loss": None})
            work.mkdir(parents=True, exist_ok=True)
            torch.save(model.state_dict(), work / "kaplan_unet.pt")
            log(f"step 0 (init) {best}")
    runs.append({"command": "python -m hifi3d.core.training.completion " + " ".join(map(shlex.quote, argv)),
                 "start_step": step, "device": f"{device} ({torch.get_num_threads()} thread)",
                 "data_seconds": round(gen_seconds, 1)})
    work.mkdir(parents=True, exist_ok=True)
    train_started = time.time()

    def card():
        return {
            "model": "KaplanUNet", "width": args.width, "descriptor": asdict(dcfg), "radii": list(completion_data.RADII),
            "generator": {"seed": args.seed, "train_shapes": train_shapes, "val_shapes": args.val_shapes,
                          "train_families": list(shapes.TRAIN_FAMILIES) + [f"{p}*" for p in shapes.PRIMITIVES],
                          "val_families": list(VAL_FAMILIES) + [f"{p}*" for p in shapes.PRIMITIVES],
                          "holes": "completion_eval.scanner_holes (share scanner_share) else holes.random_holes; "
                                   "holes.degrade noise up to 0.3 % of the diagonal",
                          **asdict(gcfg), "gt_points": completion_data.GT_POINTS},
            "data": {"train_pairs": int(len(train["V_in"])), "val_pairs": int(len(val["V_in"])),
                     "generation_seconds": round(sum(run["data_seconds"] for run in runs), 1),
                     "directory": str(data_dir)},
            "training": {"steps": args.steps, "steps_done": step, "batch": args.batch, "lr": args.lr,
                         "optimizer": "Adam + cosine", "init": args.init, "pos_weight": pos_weight,
                         "seconds": round(sum(run.get("seconds", 0) for run in runs), 1),
                         "torch": torch.__version__},
            "command": runs[0]["command"], "runs": runs, "init": init_card,
            "best_checkpoint": best, "validation_history": history,
            "trained_only_on": "generated shapes (core.synth.shapes procedural families and deformed primitives); "
                               "no pymeshlab or Blender meshes",
        }

    def save_checkpoint():
        runs[-1].update(end_step=step, seconds=round(time.time() - train_started, 1))
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                    "order_rng": order_rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                    "step": step, "best": best, "history": history, "runs": runs, "pos_weight": pos_weight,
                    "init_card": init_card,
                    "train_pairs": int(len(train["V_in"])),
                    "settings": {name: getattr(args, name) for name in RUN_SETTINGS}}, tmp)
        tmp.replace(ckpt_path)
        (work / "kaplan_unet.json").write_text(json.dumps(card(), indent=2) + "\n")

    while step < min(args.steps, args.stop_step or args.steps):
        if deadline is not None and time.time() > deadline:
            log(f"time is up at step {step}")
            break
        step += 1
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
                torch.save({k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
                           work / "kaplan_unet.pt")
        if step % args.checkpoint_every == 0:
            save_checkpoint()
    save_checkpoint()
    log(f"stopped at step {step}/{args.steps}; best {best}")


if __name__ == "__main__":
    main()
