"""Views folder: exact round trips, and one InputError naming file and field per kind of bad input."""
import json
import re

import numpy as np
import pytest
from PIL import Image

from hifi3d.core import InputError, ViewSet
from hifi3d.core.io import read_scene, read_views_folder, srgb_to_linear, write_views_folder
from hifi3d.core.synth.primitive_views import box_on_ground

W, H = 16, 12


def sample_viewset(soft: bool = False) -> ViewSet:
    """Two views of a box with label (or probability) maps, depth holes and a photo on view 0."""
    vs = box_on_ground(n_views=2, width=W, height=H, soft=soft, seed=3)
    rng = np.random.default_rng(7)
    vs.views[0].image = srgb_to_linear(rng.integers(0, 256, (H, W, 3)) / 255.0)
    vs.views[1].depth[0, :3] = np.nan
    return vs


@pytest.fixture
def folder(tmp_path):
    path = tmp_path / "scene"
    write_views_folder(path, sample_viewset())
    return path


@pytest.mark.parametrize("soft", [False, True])
def test_round_trip_is_exact(tmp_path, soft):
    vs = sample_viewset(soft)
    write_views_folder(tmp_path / "s", vs)
    back = read_scene(tmp_path / "s")
    assert back.class_names == ["free", "ground", "building", "roof", "vegetation"]
    assert [v.name for v in back] == ["0000", "0001"]
    for a, b in zip(vs, back):
        np.testing.assert_array_equal(a.camera.K, b.camera.K)
        np.testing.assert_array_equal(a.camera.world_from_camera, b.camera.world_from_camera)
        assert (b.camera.width, b.camera.height) == (W, H)
        assert b.depth.dtype == np.float32
        np.testing.assert_array_equal(a.depth, b.depth)  # NaN holes kept (assert_array_equal treats NaN == NaN)
        np.testing.assert_array_equal(a.classes, b.classes)
        assert b.classes.dtype == (np.float32 if soft else np.uint8)
    # 8-bit sRGB photo: the decode of each written code value is exact
    np.testing.assert_allclose(back[0].image, vs[0].image, atol=1e-6)
    assert back[1].image is None
    assert (tmp_path / "s" / ("classes/0000.npy" if soft else "classes/0000.png")).is_file()


def test_the_views_json_file_itself_names_its_folder(folder):
    a, b = read_scene(folder), read_scene(folder / "views.json")
    assert [v.name for v in a] == [v.name for v in b] and a.class_names == b.class_names
    np.testing.assert_array_equal(a[0].depth, b[0].depth)


def test_reading_leaves_the_folder_untouched(folder):
    before = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}
    read_views_folder(folder)
    after = {p: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.rglob("*") if p.is_file()}
    assert before == after


def test_fusion_reads_no_photo_not_even_a_broken_one(folder):
    (folder / "images" / "0000.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken")
    views = read_scene(folder, photos=False)
    assert all(v.image is None for v in views) and views[0].depth is not None
    with pytest.raises(InputError, match="cannot read"):
        read_scene(folder)


def test_writer_refuses_bad_views_before_writing_views_json(tmp_path):
    vs = sample_viewset()
    vs.views[1].depth = np.zeros((3, 3), np.float32)
    with pytest.raises(InputError, match=r"view '0001': depth must be 12x16"):
        write_views_folder(tmp_path / "s", vs)
    assert not (tmp_path / "s" / "views.json").exists()
    assert not [p for p in (tmp_path / "s").rglob("*.tmp*")]


def test_geometry_only_folder_has_no_class_names(tmp_path):
    vs = sample_viewset()
    for v in vs:
        v.classes = None
    write_views_folder(tmp_path / "g", ViewSet(vs.views, None))
    back = read_views_folder(tmp_path / "g")
    assert back.class_names is None and back.labels == ["free", "occupied"]
    assert "class_names" not in json.loads((tmp_path / "g" / "views.json").read_text())


# ------------------------------------------------------------------------------- malformed table


def edit(change):
    """A mutation that loads views.json, lets ``change(doc)`` edit it, and writes it back."""
    def apply(folder):
        doc = json.loads((folder / "views.json").read_text())
        change(doc)
        (folder / "views.json").write_text(json.dumps(doc))
    return apply


def setitem(path, value):
    def change(doc):
        *head, last = path
        node = doc
        for key in head:
            node = node[key]
        node[last] = value
    return edit(change)


def delete(path):
    def change(doc):
        *head, last = path
        node = doc
        for key in head:
            node = node[key]
        del node[last]
    return edit(change)


def write_file(rel, data):
    return lambda folder: (folder / rel).write_bytes(data)


def save_npy(rel, array, **kw):
    return lambda folder: np.save(folder / rel, array, **kw)


def save_png(rel, array):
    return lambda folder: Image.fromarray(array).save(folder / rel)


def truncate(rel, keep):
    return lambda folder: (folder / rel).write_bytes((folder / rel).read_bytes()[:keep])


def both(*mutations):
    def apply(folder):
        for m in mutations:
            m(folder)
    return apply


probs_half = np.full((H, W, 4), 0.125, np.float32)
CASES = [
    ("bad-json", write_file("views.json", b'{"views": [}'), "views.json: invalid JSON at line 1 column 12"),
    ("not-utf8", write_file("views.json", b"\xff\xfe{}"), "views.json: not UTF-8 text"),
    ("deep-nesting", write_file("views.json", b"[" * 100000), "views.json: invalid JSON: nested too deeply"),
    ("top-level-list", write_file("views.json", b"[]"), "views.json: must hold a JSON object with a 'views' list"),
    ("no-views", delete(["views"]), "views.json: views: must be a non-empty list"),
    ("empty-views", setitem(["views"], []), "views.json: views: must be a non-empty list"),
    ("view-not-object", setitem(["views", 1], 5), "views.json: views[1]: must be an object"),
    ("name-missing", delete(["views", 0, "name"]), "views.json: views[0].name: must be a non-empty string"),
    ("duplicate-name", setitem(["views", 1, "name"], "0000"), "views.json: views[1].name: '0000' is already used by views[0]"),
    ("width-float", setitem(["views", 0, "width"], 16.0), "views.json: views[0].width: must be a whole number of pixels"),
    ("height-zero", setitem(["views", 1, "height"], 0), "views.json: views[1].height: must be a whole number of pixels"),
    ("width-bool", setitem(["views", 0, "width"], True), "views.json: views[0].width: must be a whole number of pixels"),
    ("K-2x3", setitem(["views", 1, "K"], [[1, 0, 0], [0, 1, 0]]), "views.json: views[1].K: must be 3x3 numbers"),
    ("K-string", setitem(["views", 0, "K", 0, 0], "600"), "views.json: views[0].K: must be 3x3 numbers"),
    ("K-not-list", setitem(["views", 0, "K"], {"fx": 1}), "views.json: views[0].K: must be 3x3 numbers"),
    ("K-negative-focal", setitem(["views", 0, "K", 0, 0], -5.0), "views.json: views[0]: K must have positive focal lengths"),
    ("K-last-row", setitem(["views", 0, "K", 2], [0, 1, 1]), "views.json: views[0]: K must be upper triangular"),
    ("pose-nan", setitem(["views", 0, "world_from_camera", 0, 3], float("nan")),
     "views.json: views[0].world_from_camera: contains NaN or infinite values"),
    ("pose-inf", setitem(["views", 1, "world_from_camera", 2, 2], float("inf")),
     "views.json: views[1].world_from_camera: contains NaN or infinite values"),
    ("pose-huge-int", setitem(["views", 0, "world_from_camera", 0, 3], 10 ** 400), "views.json: views[0].world_from_camera: a number is too large"),
    ("pose-3x4", setitem(["views", 0, "world_from_camera"], [[1, 0, 0, 0]] * 3), "views.json: views[0].world_from_camera: must be 4x4 numbers"),
    ("pose-scaled", setitem(["views", 0, "world_from_camera", 0], [2, 0, 0, 0]),
     "views.json: views[0]: world_from_camera must hold a rotation"),
    ("depth-missing-key", delete(["views", 0, "depth"]), "views.json: views[0].depth: missing"),
    ("depth-not-string", setitem(["views", 0, "depth"], 3), "views.json: views[0].depth: must be a path"),
    ("depth-no-file", setitem(["views", 1, "depth"], "depth/nope.npy"),
     "views.json: views[1].depth: file 'depth/nope.npy' does not exist"),
    ("depth-a-folder", setitem(["views", 1, "depth"], "depth"), "views.json: views[1].depth: file 'depth' does not exist"),
    ("depth-shape", save_npy("depth/0000.npy", np.ones((5, 5), np.float32)),
     "depth/0000.npy: views[0].depth must have shape 12x16, got 5x5"),
    ("depth-3d", save_npy("depth/0000.npy", np.ones((H, W, 1), np.float32)),
     "depth/0000.npy: views[0].depth must have shape 12x16, got 12x16x1"),
    ("depth-int", save_npy("depth/0001.npy", np.ones((H, W), np.int64)),
     "depth/0001.npy: views[1].depth has dtype int64; expected floating point"),
    ("depth-negative", save_npy("depth/0000.npy", -np.ones((H, W), np.float32)),
     "depth/0000.npy: views[0].depth: depth has 192 negative or infinite values"),
    ("depth-inf", save_npy("depth/0000.npy", np.full((H, W), np.inf, np.float32)),
     "depth/0000.npy: views[0].depth: depth has 192 negative or infinite values"),
    ("depth-truncated", truncate("depth/0000.npy", 200), "depth/0000.npy: views[0].depth is truncated or padded"),
    ("depth-garbage", write_file("depth/0000.npy", b"not an array"), "depth/0000.npy: views[0].depth is not a valid .npy file"),
    ("depth-pickle", save_npy("depth/0000.npy", np.array([{"a": 1}], object), allow_pickle=True),
     "depth/0000.npy: views[0].depth must hold plain numbers, got dtype object"),
    ("labels-out-of-range", save_png("classes/0000.png", np.full((H, W), 7, np.uint8)),
     "classes/0000.png: views[0].classes: class label 7 is out of range"),
    ("labels-size", save_png("classes/0001.png", np.zeros((W, H), np.uint8)),
     "classes/0001.png: views[1].classes: class labels must be 12x16"),
    ("labels-rgb", save_png("classes/0001.png", np.zeros((H, W, 3), np.uint8)),
     "classes/0001.png: views[1].classes (class labels) must be an 8-bit single-channel PNG"),
    ("labels-npy-float", both(save_npy("classes/0000.npy", np.zeros((H, W), np.float32)),
                              setitem(["views", 0, "classes"], "classes/0000.npy")),
     "classes/0000.npy: views[0].classes: class labels must be uint8"),
    ("probabilities-sum", both(save_npy("classes/0000.npy", probs_half), setitem(["views", 0, "classes"], "classes/0000.npy")),
     "classes/0000.npy: views[0].classes: class probabilities must sum to 1 per pixel; pixel (row 0, column 0) sums to 0.5000"),
    ("probabilities-count", both(save_npy("classes/0000.npy", np.full((H, W, 2), 0.5, np.float32)),
                                 setitem(["views", 0, "classes"], "classes/0000.npy")),
     "classes/0000.npy: views[0].classes: class probabilities must be 12x16x4"),
    ("probabilities-nan", both(save_npy("classes/0000.npy", np.full((H, W, 4), np.nan, np.float32)),
                               setitem(["views", 0, "classes"], "classes/0000.npy")),
     "classes/0000.npy: views[0].classes: class probabilities contain NaN"),
    ("classes-suffix", both(write_file("classes/0000.txt", b"1"), setitem(["views", 0, "classes"], "classes/0000.txt")),
     "classes/0000.txt: views[0].classes: classes must be a .npy or .png file"),
    ("class-names-missing", delete(["class_names"]), "views[0].classes: class maps need 'class_names' in views.json"),
    ("class-names-duplicate", setitem(["class_names"], ["free", "a", "a", "b", "c"]),
     "views.json: class_names: names must be unique"),
    ("class-names-not-strings", setitem(["class_names"], ["free", 1]), "views.json: class_names: must be a list of 2 to 255"),
    ("image-size", save_png("images/0000.png", np.zeros((8, 8, 3), np.uint8)),
     "images/0000.png: views[0].image: image must be 16x12 pixels"),
    ("image-garbage", write_file("images/0000.png", b"\x89PNG\r\n\x1a\nbroken"), "images/0000.png: cannot read the views[0].image"),
    ("image-no-file", setitem(["views", 1, "image"], "images/0001.png"), "views.json: views[1].image: file 'images/0001.png' does not exist"),
]


@pytest.mark.parametrize("mutate, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_malformed_input_names_file_and_field(folder, mutate, message):
    mutate(folder)
    with pytest.raises(InputError, match=re.escape(message)) as info:
        read_scene(folder)
    assert str(folder) in str(info.value)


def test_missing_folder_and_missing_views_json(tmp_path):
    with pytest.raises(InputError, match="views folder does not exist"):
        read_views_folder(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=re.escape("views.json: file does not exist")):
        read_views_folder(tmp_path / "empty")
    with pytest.raises(InputError, match="neither a views folder"):
        read_scene(tmp_path / "empty")
