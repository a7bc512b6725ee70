"""Model database: the original XML format, the native format, malformed files, the model CLI."""
import subprocess
import sys

import numpy as np
import pytest

from common.models.database import (Model, ModelDatabase, ModelError, load_database, read_model, read_xml_model,
                           write_native_model, write_xml_model)
from common.scenes.synthetic import card_texture
from common.models.builders import build_planar_model
from real_data import MODELS, needs_real_data

README_COUNTS = {"coke_can": 1231, "juicebox_front": 269, "dasani": 1303, "teakettle": 2724, "frozen_rice": 2615,
                 "milk_chocolate": 1577, "fuze_bottle": 625, "notebook": 1540, "juice_bottle": 984,
                 "poptarts": 2183, "juicebox": 685, "ricepilaf": 1672, "tomatosoup": 1262, "rice_tuscan": 1561}


def small_model(name="card", n=50, seed=0):
    rng = np.random.default_rng(seed)
    return Model(name, rng.uniform(-0.1, 0.1, (n, 3)), rng.integers(0, 120, (n, 128)))


@needs_real_data
def test_xml_models_load_with_their_names_and_feature_counts():
    db, errors = load_database(MODELS)
    assert errors == []
    assert {m.name: len(m.points) for m in db.models} == README_COUNTS
    assert len(db.descriptors) == sum(README_COUNTS.values())
    coke = db.models[db.index("coke_can")]
    assert coke.descriptors.dtype == np.uint8 and coke.points.dtype == np.float32
    # The first point of coke.moped.xml, as written in the file.
    np.testing.assert_allclose(coke.points[0], [0.027362, 0.018599, 0.034803], atol=1e-6)
    assert np.all(coke.bbox[0] <= coke.points.min(0)) and np.all(coke.bbox[1] >= coke.points.max(0))


@needs_real_data
def test_import_then_native_load_gives_the_same_arrays(tmp_path):
    xml = read_xml_model(MODELS / "juicebox_front.moped.xml")
    path = write_native_model(xml, tmp_path)
    native = read_model(path)
    assert native.name == "juicebox_front"
    np.testing.assert_array_equal(native.points, xml.points)
    np.testing.assert_array_equal(native.descriptors, xml.descriptors)
    np.testing.assert_array_equal(native.bbox, xml.bbox)


def test_xml_export_import_round_trip(tmp_path):
    model = small_model()
    write_xml_model(model, tmp_path / "card.moped.xml")
    back = read_model(tmp_path / "card.moped.xml")
    np.testing.assert_allclose(back.points, model.points, atol=1e-6)
    np.testing.assert_array_equal(back.descriptors, model.descriptors)


BAD_FILES = {
    "truncated.moped.xml": (b'<Model name="t"><Points><Point p3d="0 0 0" desc="1', "not well-formed XML"),
    "shortdesc.moped.xml": (b'<Model name="s"><Points><Point p3d="0 0 0" desc="1 2 3"/></Points></Model>',
                            "needs 3 p3d and 128 desc"),
    "noname.moped.xml": (b'<Model><Points/></Model>', "root element must be <Model name"),
    "bomb.moped.xml": (b'<!DOCTYPE m [<!ENTITY a "aaaa">]><Model name="b">&a;</Model>', "DTD or entity"),
    "garbage.moped.npz": (b"\x00\x01not a zip at all", "not a native model"),
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_malformed_model_file_gets_one_line_error_and_others_still_load(tmp_path, name):
    data, fault = BAD_FILES[name]
    (tmp_path / name).write_bytes(data)
    write_native_model(small_model("good"), tmp_path)
    db, errors = load_database(tmp_path)
    assert db.names == ["good"]
    assert len(errors) == 1 and "\n" not in errors[0]
    assert name in errors[0] and fault in errors[0]


def test_native_file_with_wrong_descriptor_dtype_is_rejected(tmp_path):
    path = tmp_path / "bad.moped.npz"
    np.savez(path, format_version=np.int32(1), name=np.array("bad"), points=np.zeros((3, 3), np.float32),
             descriptors=np.zeros((3, 128), np.float32), bbox=np.zeros((2, 3), np.float32))
    with pytest.raises(ModelError, match="bad.moped.npz.*uint8"):
        read_model(path)


def test_database_rows_map_back_to_models():
    db = ModelDatabase([small_model("a", 10), small_model("b", 20, seed=1)])
    assert list(db.offsets) == [0, 10, 30]
    assert list(np.bincount(db.model_of_row)) == [10, 20]
    np.testing.assert_allclose(np.linalg.norm(db.descriptors, axis=1), 1.0, atol=1e-5)


def test_planar_builder_frame_and_size():
    texture = card_texture(3, 400, 300)
    model = build_planar_model(texture, 0.2, "card3")
    np.testing.assert_allclose(model.bbox, [[-0.1, -0.075, 0], [0.1, 0.075, 0]], atol=1e-6)
    assert np.all(model.points[:, 2] == 0)
    assert np.all(np.abs(model.points[:, 0]) <= 0.1) and np.all(np.abs(model.points[:, 1]) <= 0.075)
    assert len(model.points) > 100


def test_builders_normals_point_out_of_their_surfaces_and_survive_the_native_file(tmp_path):
    """Planar: every normal -z (the face looks at a camera on -z); box: each point's normal is the axis of
    the face it lies on, pointing out; cylinder: radial, out of the side. A native file gives them back
    exactly; a model without normals writes none and reads back without."""
    from common.models.builders import build_box_model, build_cylinder_model
    card = build_planar_model(card_texture(3, 400, 300), 0.2, "card3")
    assert np.array_equal(card.normals, np.tile([0, 0, -1], (len(card.points), 1)))
    size = (0.12, 0.16, 0.08)
    box = build_box_model({"FRONT": card_texture(4, 240, 320), "RIGHT": card_texture(5, 160, 320)}, size, "box")
    on_face = np.abs(np.abs(box.points) - np.asarray(size) / 2) < 1e-6
    assert np.all(on_face.sum(1) >= 1)
    axis = np.abs(box.normals).argmax(1)
    assert np.all(on_face[np.arange(len(axis)), axis])
    assert np.allclose(box.normals[np.arange(len(axis)), axis], np.sign(box.points[np.arange(len(axis)), axis]))
    can = build_cylinder_model(card_texture(6, 400, 200), 0.04, 0.1, "can", views=6)
    radial = can.points[:, [0, 2]] / np.linalg.norm(can.points[:, [0, 2]], axis=1, keepdims=True)
    assert np.allclose(can.normals[:, [0, 2]], radial, atol=1e-5) and np.all(can.normals[:, 1] == 0)
    for model in (card, box, can, small_model()):
        back = read_model(write_native_model(model, tmp_path))
        assert np.array_equal(back.normals, model.normals) and back.has_normals == model.has_normals


@pytest.mark.parametrize("normals, fault", [(np.zeros((40, 3), np.float32), "shaped like the points"),
                                            (np.full((50, 3), np.nan, np.float32), "finite")])
def test_native_model_with_bad_normals_is_refused_in_one_line_naming_the_file(tmp_path, normals, fault):
    m = small_model()
    path = tmp_path / "bad.moped.npz"
    np.savez(path, format_version=np.int32(1), name=np.array("bad"), points=m.points, descriptors=m.descriptors,
             bbox=m.bbox, normals=normals)
    with pytest.raises(ModelError, match=fault) as caught:
        read_model(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def test_a_planar_models_face_spans_its_card_and_survives_the_native_file(tmp_path):
    """The planar builder keeps its face image (area-averaged to 256 px at most): the outer corners of the
    face's pixels map onto the card's corners, the pixels are OpenCV's INTER_AREA shrink of the picture, and
    a native file gives face and mapping back exactly; faces change the database's content hash."""
    import cv2
    from common.models.database import database_hash
    picture = card_texture(3, 400, 300)
    card = build_planar_model(picture, 0.2, "card3")
    (face,) = card.faces
    assert face.image.shape == (192, 256)
    gray = cv2.cvtColor(picture, cv2.COLOR_BGR2GRAY)
    assert np.array_equal(face.image, cv2.resize(gray, (256, 192), interpolation=cv2.INTER_AREA))
    corners = face.to_model @ np.array([[-0.5, -0.5, 1.0], [255.5, 191.5, 1.0]]).T
    np.testing.assert_allclose(corners.T, card.bbox, atol=1e-9)
    np.testing.assert_allclose(face.normal, [0, 0, -1])
    back = read_model(write_native_model(card, tmp_path))
    assert np.array_equal(back.faces[0].image, face.image) and np.array_equal(back.faces[0].to_model, face.to_model)
    assert read_model(write_native_model(small_model(), tmp_path)).faces == []
    faceless = Model(card.name, card.points, card.descriptors, card.bbox, normals=card.normals)
    assert database_hash(ModelDatabase([faceless])) != database_hash(ModelDatabase([card]))


@pytest.mark.parametrize("image, to_model, fault", [
    (np.zeros((20, 20), np.float32), np.eye(3), "face 0 must be a uint8 image"),
    (np.zeros(400, np.uint8), np.eye(3), r"face 0: a face image must be \(H, W\)"),
    (np.zeros((20, 20), np.uint8), np.zeros((3, 3)), "face 0: a face's to_model must be"),
    (np.zeros((20, 20), np.uint8), np.eye(2), "face 0: a face's to_model must be")])
def test_native_model_with_a_bad_face_is_refused_in_one_line_naming_the_file(tmp_path, image, to_model, fault):
    m = small_model()
    path = tmp_path / "bad.moped.npz"
    np.savez(path, format_version=np.int32(1), name=np.array("bad"), points=m.points, descriptors=m.descriptors,
             bbox=m.bbox, face0_image=image, face0_to_model=to_model)
    with pytest.raises(ModelError, match=fault) as caught:
        read_model(path)
    assert str(path) in str(caught.value) and "\n" not in str(caught.value)


def run_moped(*args):
    return subprocess.run([sys.executable, "-m", "launcher.cli", *args], capture_output=True, text=True)


def test_model_cli_build_import_list(tmp_path):
    import cv2
    cv2.imwrite(str(tmp_path / "face.png"), card_texture(5, 400, 300))
    out = run_moped("model", "build", "planar", "--image", str(tmp_path / "face.png"), "--width", "0.16",
                    "--name", "box_face", "--out", str(tmp_path / "db"))
    assert out.returncode == 0, out.stderr
    write_xml_model(small_model("xmlcard"), tmp_path / "x.moped.xml")
    (tmp_path / "broken.moped.xml").write_text("<Model")
    out = run_moped("model", "import", str(tmp_path / "x.moped.xml"), str(tmp_path / "broken.moped.xml"),
                    "--out", str(tmp_path / "db"))
    assert out.returncode == 1
    assert out.stderr.count("\n") == 1 and "broken.moped.xml" in out.stderr
    listing = run_moped("model", "list", str(tmp_path / "db"))
    assert listing.returncode == 0, listing.stderr
    rows = {line.split()[0]: line.split()[1:] for line in listing.stdout.splitlines()[1:-1]}
    assert rows["xmlcard"] == ["50", str(small_model("xmlcard").nbytes)]
    assert int(rows["box_face"][0]) == len(read_model(tmp_path / "db" / "box_face.moped.npz").points)
