"""KAPLAN training: cached data shards, exact resume from a checkpoint, training data like the task."""
import dataclasses
import json

import numpy as np
import pytest
import torch

from hifi3d.core.completion import descriptor, pipeline
from hifi3d.core.errors import InputError
from hifi3d.core.synth import shapes
from hifi3d.core.training import completion, completion_data, completion_eval


@dataclasses.dataclass(frozen=True)
class SmallConfig(completion_data.GeneratorConfig):
    """Few pairs per shape, so that a training run takes seconds."""

    variants: int = 1
    queries_per_radius: int = 4
    input_points: tuple = (6_000, 8_000)


CFG = SmallConfig()
DCFG = descriptor.DescriptorConfig()


def test_training_seeds_are_disjoint_from_every_validation_seed():
    default = completion.parse_args(["--work", "x"]).seed
    validation = {completion_eval.VALIDATION_SEED, completion_eval.VALIDATION_SEED + 10,
                  completion_eval.OPEN_SCAN_SEED, completion_eval.SPARSE_SEED}
    assert not {default, default + 1} & validation


def test_scanner_variant_removes_an_occlusion_shadow_of_the_asked_share():
    rng = np.random.default_rng(3)
    mesh = shapes.deformed_primitive(rng, "torus")
    scan, normals = shapes.sample_surface(mesh, 10_000, rng)
    occluders, _ = shapes.sample_surface(mesh, 60_000, rng)
    cfg = completion_data.GeneratorConfig(scanner_share=1.0, shadow_fraction=(0.08, 0.1))
    removed = completion_data.hole_mask(scan, -normals, occluders, rng, cfg)
    assert 0.08 <= removed.mean() <= 0.1 + 0.05  # the shadow plus two ball holes


def test_shards_are_reused_and_a_larger_count_only_adds_shards(tmp_path):
    data = completion_data.DataSet(tmp_path, "train", 11, shapes.TRAIN_FAMILIES, CFG, DCFG, shard_size=1)
    assert data.build(1) == 1
    first = data.shard_path(0).stat().st_mtime_ns
    assert data.build(2) == 2
    assert data.shard_path(0).stat().st_mtime_ns == first
    fresh = completion_data.generate(11, 2, CFG, DCFG, first=1)
    np.testing.assert_array_equal(data.load()["D_in"][-len(fresh["D_in"]):], fresh["D_in"])
    other = completion_data.DataSet(tmp_path, "train", 12, shapes.TRAIN_FAMILIES, CFG, DCFG, shard_size=1)
    with pytest.raises(InputError, match="other settings"):
        other.build(1)


def test_resume_continues_exactly(tmp_path, monkeypatch):
    monkeypatch.setattr(completion_data, "GeneratorConfig", SmallConfig)
    common = ["--data", str(tmp_path / "data"), "--shapes", "2", "--val-shapes", "1", "--steps", "8",
              "--batch", "8", "--eval-every", "2", "--checkpoint-every", "3"]
    completion.main(["--work", str(tmp_path / "once"), *common])
    completion.main(["--work", str(tmp_path / "split"), *common, "--stop-step", "5"])
    completion.main(["--work", str(tmp_path / "split"), "--resume", "--data", str(tmp_path / "data")])
    once = torch.load(tmp_path / "once" / "checkpoint.pt", weights_only=False)
    split = torch.load(tmp_path / "split" / "checkpoint.pt", weights_only=False)
    assert once["step"] == split["step"] == 8
    for name, value in once["model"].items():
        assert torch.equal(value, split["model"][name]), name
    assert once["history"] == split["history"]
    assert [run["start_step"] for run in split["runs"]] == [0, 5]
    card = json.loads((tmp_path / "split" / "kaplan_unet.json").read_text())
    assert "--stop-step" in card["command"] and "--resume" in card["runs"][1]["command"]
    assert card["training"]["steps_done"] == 8 and card["radii"] == list(completion_data.RADII)
    pipeline.load_model(str(tmp_path / "split" / "kaplan_unet.pt"), "cpu")  # drops into the pipeline
