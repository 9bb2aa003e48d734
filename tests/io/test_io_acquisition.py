"""acquisition.json: round trip, and every malformed field named in the error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from stickwarp.io import ACQUISITION_FORMAT, Acquisition, ShotFormatError, read_acquisition, write_acquisition

_DELETE = object()


def edit(root: Path, **changes) -> Path:
    """Rewrite acquisition.json with keys changed (``_DELETE`` removes one)."""
    file = root / "acquisition.json"
    data = json.loads(file.read_text())
    for k, v in changes.items():
        if v is _DELETE:
            data.pop(k, None)
        else:
            data[k] = v
    file.write_text(json.dumps(data))
    return file


def expect_error(root: Path, field: str | None, *fragments: str) -> ShotFormatError:
    with pytest.raises(ShotFormatError) as info:
        read_acquisition(root)
    err = info.value
    msg = str(err)
    assert "acquisition.json" in msg
    if field is not None:
        assert err.field == field, msg
        assert f"'{field}'" in msg
    for frag in fragments:
        assert frag in msg, msg
    return err


def test_round_trip(make_shot):
    root = make_shot()
    acq = read_acquisition(root)
    assert acq.root == root and acq.path == root / "acquisition.json"
    assert acq.fps == 275.0
    assert acq.cameras == root / "cameras.json" and acq.left == root / "left" and acq.clouds == root / "clouds"
    assert acq.template == root / "template.obj"
    np.testing.assert_array_equal(acq.shaft[1], [0, 0, 1.45])
    assert set(acq.markers) == {"A", "B", "C"} and acq.markers["B"].shape == (3, 3)
    assert acq.angles == [("A", "B"), ("A", "C")] and acq.pair_names == ["A_B", "A_C"]
    assert acq.xml_labels is None and acq.extra == {}
    # the json file itself is accepted too, and a re-write of the dataclass reads back the same
    assert read_acquisition(root / "acquisition.json").fps == 275.0
    write_acquisition(root, acq)
    again = read_acquisition(root)
    assert again.angles == acq.angles and again.left == acq.left
    for k in acq.markers:
        np.testing.assert_array_equal(again.markers[k], acq.markers[k])
    assert json.loads((root / "acquisition.json").read_text())["left"] == "left"  # written relative


def test_optional_fields_and_extra(make_shot):
    root = make_shot(clouds=False)
    edit(root, shaft=_DELETE, clouds=_DELETE, xml_labels={"left": "cam L", "right": "cam R"}, operator="me", fps=250)
    acq = read_acquisition(root)
    assert acq.shaft is None and acq.clouds is None
    assert acq.xml_labels == {"left": "cam L", "right": "cam R"}
    assert acq.extra == {"operator": "me"} and acq.fps == 250.0
    # a clouds folder that does not exist (yet) is allowed: every frame is then reconstructed
    edit(root, clouds="clouds")
    assert read_acquisition(root).clouds == root / "clouds"
    # an Acquisition can be written to a fresh folder; the extra keys survive
    write_acquisition(root / "copy", acq)
    assert read_acquisition(root / "copy" / "acquisition.json").extra == {"operator": "me"}


def test_missing_file(tmp_path):
    with pytest.raises(ShotFormatError, match="acquisition.json"):
        read_acquisition(tmp_path)
    with pytest.raises(ShotFormatError, match="no such folder"):
        read_acquisition(tmp_path / "nope")


def test_invalid_json(make_shot):
    root = make_shot()
    (root / "acquisition.json").write_text('{"format": "stickwarp-acquisition/1", "fps": }')
    expect_error(root, None, "valid JSON", "line 1")
    (root / "acquisition.json").write_text("[1, 2]")
    expect_error(root, None, "JSON object")
    (root / "acquisition.json").write_text('{"fps": NaN}')
    expect_error(root, None, "NaN")


@pytest.mark.parametrize(
    ("changes", "field", "fragment"),
    [
        ({"format": "stickwarp-acquisition/2"}, "format", ACQUISITION_FORMAT),
        ({"format": _DELETE}, "format", "missing"),
        ({"fps": -3}, "fps", "positive"),
        ({"fps": 0}, "fps", "positive"),
        ({"fps": "275"}, "fps", "'275'"),
        ({"fps": True}, "fps", "boolean"),
        ({"fps": _DELETE}, "fps", "missing"),
        ({"cameras": "nope.json"}, "cameras", "does not exist"),
        ({"cameras": "left"}, "cameras", "folder"),
        ({"cameras": "template.obj"}, "cameras", ".json/.xml"),
        ({"left": "missing_folder"}, "left", "does not exist"),
        ({"right": 3}, "right", "path"),
        ({"right": _DELETE}, "right", "missing"),
        ({"template": "stick.obj"}, "template", "does not exist"),
        ({"template": "cameras.json"}, "template", ".obj/.ply/.stl"),
        ({"clouds": "cameras.json"}, "clouds", "folder"),
        ({"shaft": [0, 0, 1]}, "shaft", "butt"),
        ({"shaft": {"butt": [0, 0, 0]}}, "shaft.heel", "missing"),
        ({"shaft": {"butt": [0, 0, 0], "heel": [0, 0]}}, "shaft.heel", "3 finite numbers"),
        ({"shaft": {"butt": [0, 0, 1], "heel": [0, 0, 1]}}, "shaft", "distinct"),
        ({"markers": _DELETE}, "markers", "missing"),
        ({"markers": {}}, "markers", "non-empty"),
        ({"markers": {"A": [[0, 0, 0], [1, 0, 0]]}}, "markers.A", "3 points"),
        ({"markers": {"A": [[0, 0, 0], [1, 0, 0], [0, 1]]}}, "markers.A", "3 points"),
        ({"markers": {"A": [[0, 0, 0], [1, 0, "x"], [0, 1, 0]]}}, "markers.A", "finite"),
        ({"markers": {"A": [[0, 0, 0], [0, 0, 0], [0, 1, 0]]}}, "markers.A", "distinct"),
        ({"markers": {"A": [[0, 0, 0], [1, 0, 0], [2, 0, 0]]}}, "markers.A", "collinear"),
        ({"markers": {"A B": [[0, 0, 0], [1, 0, 0], [0, 1, 0]]}}, "markers.A B", "marker name"),
        ({"angles": [["A", "D"]]}, "angles[0]", "unknown marker 'D'"),
        ({"angles": [["A", "B"], ["A"]]}, "angles[1]", "pair"),
        ({"angles": [["A", "A"]]}, "angles[0]", "two different"),
        ({"angles": [["A", "B"], ["A", "B"]]}, "angles[1]", "each pair once"),
        ({"angles": "A-B"}, "angles", "list"),
        ({"angles": _DELETE}, "angles", "missing"),
        ({"xml_labels": {"left": "a"}}, "xml_labels.right", "missing"),
        ({"xml_labels": {"left": "a", "right": "a"}}, "xml_labels", "different"),
    ],
)
def test_malformed(make_shot, changes, field, fragment):
    root = make_shot()
    edit(root, **changes)
    expect_error(root, field, fragment)


def test_write_rejects_bad_content(tmp_path):
    good = dict(fps=275, cameras="c.json", left="l", right="r", template="t.obj",
                markers={"A": np.eye(3), "B": 2 * np.eye(3)}, angles=[("A", "B")])
    write_acquisition(tmp_path, good)
    for bad in ({"fps": -1}, {"markers": {"A": np.eye(2)}}, {"angles": [("A", "Z")]}, {"template": None}):
        with pytest.raises(ValueError):
            write_acquisition(tmp_path, {**good, **bad})
    assert isinstance(Acquisition, type)


def test_write_with_a_relative_shot_dir_writes_paths_relative_to_the_shot(tmp_path, monkeypatch):
    """`stickwarp demo` writes into ``out/demo/...`` (relative to the working directory): the
    paths in acquisition.json must still be relative to the shot folder, and read back."""
    monkeypatch.chdir(tmp_path)
    shot = Path("out") / ".shot.partial"
    shot.mkdir(parents=True)
    fields = dict(fps=275, cameras="cameras.json", left="left", right="right", clouds="clouds", template="template.obj",
                  markers={"A": np.eye(3), "B": 2 * np.eye(3)}, angles=[("A", "B")])
    write_acquisition(shot, fields)
    doc = json.loads((shot / "acquisition.json").read_text())
    assert {k: doc[k] for k in ("cameras", "left", "right", "clouds", "template")} == {
        "cameras": "cameras.json", "left": "left", "right": "right", "clouds": "clouds", "template": "template.obj"}
    # the folder renamed into place (as the generator does) still reads
    final = Path("out") / "shot"
    shot.rename(final)
    for name in ("cameras.json", "template.obj"):
        (final / name).write_text("")
    for name in ("left", "right", "clouds"):
        (final / name).mkdir()
    acq = read_acquisition(final)
    assert acq.cameras.resolve() == (tmp_path / "out" / "shot" / "cameras.json").resolve()
