"""CLI flags that reach the core's settings, and warnings in the CLI's own format."""
import numpy as np

from hifi3d.core import cli
from hifi3d.core.training import completion_eval


def test_fuse_labels_flag_reaches_the_fusion_settings(monkeypatch, tmp_path):
    from hifi3d.core.fusion import tile_job

    seen = {}

    def fake_fuse_tiles(viewset, scene, settings, *args, **kwargs):
        seen["labels"] = settings.labels
        raise cli.InputError("stop here")

    monkeypatch.setattr(tile_job, "fuse_tiles", fake_fuse_tiles)
    from hifi3d.core.io import write_views_folder
    from hifi3d.core.synth.primitive_views import box_on_ground

    write_views_folder(tmp_path / "box", box_on_ground(n_views=3, width=16, height=12, seed=1))
    for flag, expected in ((["--labels", "volume"], "volume"), ([], "views")):
        assert cli.main(["--quiet", "fuse", str(tmp_path / "box"), "--output", str(tmp_path / "m.ply"), *flag]) == 2
        assert seen.pop("labels") == expected


def test_complete_prints_the_core_warnings_as_one_line_each(tmp_path, capfd):
    from hifi3d.core.io import write_point_cloud

    case = next(completion_eval.sparse_cases(count=1))
    write_point_cloud(tmp_path / "in.ply", case.observed.astype(np.float32), {})
    assert cli.main(["--quiet", "complete", str(tmp_path / "in.ply"), "--output", str(tmp_path / "out.ply")]) == 0
    lines = [line for line in capfd.readouterr().err.splitlines() if line]
    assert lines and all(line.startswith("hifi3d complete: warning: the point cloud is sparse") for line in lines)
