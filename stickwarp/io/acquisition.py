"""``acquisition.json``: what a shot folder holds and how to measure it (spec: acquisition-format.md)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from stickwarp.io._util import as_float_array, as_number, describe, load_json_object, write_json_atomic
from stickwarp.io.errors import ShotFormatError

__all__ = [
    "ACQUISITION_FORMAT",
    "ACQUISITION_FILE",
    "Acquisition",
    "read_acquisition",
    "write_acquisition",
    "pair_name",
]

ACQUISITION_FORMAT = "stickwarp-acquisition/1"
ACQUISITION_FILE = "acquisition.json"
CAMERA_SUFFIXES = (".json", ".xml")
TEMPLATE_SUFFIXES = (".obj", ".ply", ".stl")
KNOWN_KEYS = (
    "format", "fps", "cameras", "left", "right", "clouds", "template",
    "shaft", "markers", "angles", "xml_labels",
)
# Characters that would break a bend.csv column name ``angle_{P}_{Q}_deg``.
_BAD_NAME_CHARS = set(',"\'\n\r\t ')


def pair_name(pair: tuple[str, str]) -> str:
    """``("A", "B") -> "A_B"``: the key of a marker pair in bend.csv columns and summary.json."""
    return f"{pair[0]}_{pair[1]}"


@dataclass
class Acquisition:
    """A parsed ``acquisition.json``; every path is absolute (resolved against ``root``).

    Attributes:
        root: the shot folder.
        fps: frame rate, frames per second (> 0).
        cameras: ``cameras.json`` or an Agisoft/Metashape camera XML.
        left, right: a folder of frames or a video file, one per camera.
        clouds: folder of per-frame ``{i:06d}.ply`` clouds (world frame, metres), or ``None``. The
            folder itself may be missing (then every frame is reconstructed).
        template: the stick template surface mesh (.obj/.ply/.stl), template frame, metres.
        shaft: ``(butt, heel)`` points, each (3,) float64 in template coordinates (metres), or ``None``.
        markers: name -> (3, 3) float64 rows ``o, a, b`` in template coordinates (metres).
        angles: marker pairs ``(P, Q)`` whose bend angle is measured, in column order.
        xml_labels: ``{"left": label, "right": label}`` picking the XML cameras, or ``None``.
        extra: top-level keys this version does not know, kept as read.
    """

    root: Path
    fps: float
    cameras: Path
    left: Path
    right: Path
    clouds: Path | None
    template: Path
    shaft: tuple[np.ndarray, np.ndarray] | None = None
    markers: dict[str, np.ndarray] = field(default_factory=dict)
    angles: list[tuple[str, str]] = field(default_factory=list)
    xml_labels: dict[str, str] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def path(self) -> Path:
        """The ``acquisition.json`` file."""
        return self.root / ACQUISITION_FILE

    @property
    def pair_names(self) -> list[str]:
        """``["A_B", "A_C"]``: the pair keys in ``angles`` order."""
        return [pair_name(p) for p in self.angles]


# ----------------------------------------------------------------------------------------------
# reading


def read_acquisition(path: str | Path) -> Acquisition:
    """Read and validate a shot's ``acquisition.json``.

    Args:
        path: the shot folder, or the ``acquisition.json`` file itself.

    Returns:
        The :class:`Acquisition`, paths resolved against the shot folder.

    Raises:
        ShotFormatError: naming the file, the field and what was expected, for a missing file,
            invalid JSON, a wrong ``format``, a non-positive ``fps``, a missing referenced path,
            malformed marker points, an angle pair naming an unknown marker, ...
    """
    path = Path(path)
    if path.is_dir() or (not path.exists() and path.suffix.lower() != ".json"):
        file = path / ACQUISITION_FILE
        root = path
    else:
        file = path
        root = path.parent
    if not file.exists():
        if not root.exists():
            raise ShotFormatError(root, None, f"a shot folder containing {ACQUISITION_FILE}", "no such folder")
        raise ShotFormatError(file, None, f"the shot description {ACQUISITION_FILE}", "file not found")
    data = load_json_object(file, "the shot description")

    fmt = data.get("format")
    if fmt != ACQUISITION_FORMAT:
        raise ShotFormatError(file, "format", f"'{ACQUISITION_FORMAT}'", "missing" if "format" not in data else describe(fmt))

    if "fps" not in data:
        raise ShotFormatError(file, "fps", "a positive frame rate in frames per second", "missing")
    fps = as_number(data["fps"], file, "fps", "a positive finite frame rate in frames per second")
    if fps <= 0:
        raise ShotFormatError(file, "fps", "a positive finite frame rate in frames per second", describe(data["fps"]))

    cameras = _path_field(data, "cameras", file, root, kind="file", suffixes=CAMERA_SUFFIXES)
    left = _path_field(data, "left", file, root, kind="any")
    right = _path_field(data, "right", file, root, kind="any")
    template = _path_field(data, "template", file, root, kind="file", suffixes=TEMPLATE_SUFFIXES)

    clouds: Path | None = None
    if data.get("clouds") is not None:
        clouds = _resolve(data["clouds"], "clouds", file, root)
        if clouds.exists() and not clouds.is_dir():
            raise ShotFormatError(file, "clouds", "a folder of per-frame .ply clouds", f"'{clouds}' is a file")

    shaft = _parse_shaft(data.get("shaft"), file)
    markers = _parse_markers(data.get("markers", _MISSING), file)
    angles = _parse_angles(data.get("angles", _MISSING), markers, file)
    xml_labels = _parse_xml_labels(data.get("xml_labels"), file)
    extra = {k: v for k, v in data.items() if k not in KNOWN_KEYS}
    return Acquisition(
        root=root, fps=fps, cameras=cameras, left=left, right=right, clouds=clouds, template=template,
        shaft=shaft, markers=markers, angles=angles, xml_labels=xml_labels, extra=extra,
    )


_MISSING = object()


def _resolve(value: Any, key: str, file: Path, root: Path) -> Path:
    if not isinstance(value, str) or not value.strip():
        raise ShotFormatError(file, key, "a path (string) relative to the shot folder", describe(value))
    p = Path(value)
    return p if p.is_absolute() else root / p


def _path_field(
    data: dict[str, Any], key: str, file: Path, root: Path, *, kind: str, suffixes: tuple[str, ...] = ()
) -> Path:
    if key not in data:
        raise ShotFormatError(file, key, "a path relative to the shot folder", "missing")
    p = _resolve(data[key], key, file, root)
    what = {"file": "an existing file", "any": "an existing folder of frames or video file"}[kind]
    if not p.exists():
        raise ShotFormatError(file, key, what, f"'{data[key]}' does not exist")
    if kind == "file" and not p.is_file():
        raise ShotFormatError(file, key, what, f"'{data[key]}' is a folder")
    if suffixes and p.suffix.lower() not in suffixes:
        raise ShotFormatError(file, key, f"a {'/'.join(suffixes)} file", f"'{data[key]}'")
    return p


def _parse_shaft(value: Any, file: Path) -> tuple[np.ndarray, np.ndarray] | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ShotFormatError(file, "shaft", 'an object {"butt": [x, y, z], "heel": [x, y, z]}', describe(value))
    pts = []
    for key in ("butt", "heel"):
        if key not in value:
            raise ShotFormatError(file, f"shaft.{key}", "3 numbers (template coordinates, metres)", "missing")
        pts.append(as_float_array(value[key], (3,), file, f"shaft.{key}", "3 finite numbers (template coordinates, metres)"))
    if np.linalg.norm(pts[1] - pts[0]) <= 0:
        raise ShotFormatError(file, "shaft", "distinct butt and heel points", "the same point twice")
    return pts[0], pts[1]


def _check_name(name: Any, file: Path, field_name: str) -> str:
    if not isinstance(name, str) or not name or _BAD_NAME_CHARS & set(name):
        raise ShotFormatError(file, field_name, "a non-empty marker name without spaces, commas or quotes", describe(name))
    return name


def _parse_markers(value: Any, file: Path) -> dict[str, np.ndarray]:
    if value is _MISSING:
        raise ShotFormatError(file, "markers", "an object of marker frames {name: [o, a, b]}", "missing")
    if not isinstance(value, dict) or not value:
        raise ShotFormatError(file, "markers", "a non-empty object of marker frames {name: [o, a, b]}", describe(value))
    markers: dict[str, np.ndarray] = {}
    for name, pts in value.items():
        _check_name(name, file, f"markers.{name}")
        m = as_float_array(pts, (3, 3), file, f"markers.{name}", "3 points [o, a, b] of 3 finite numbers each")
        o, a, b = m
        e1 = a - o
        n1 = np.linalg.norm(e1)
        scale = max(float(np.abs(m).max()), 1e-3)
        if n1 <= 1e-9 * scale:
            raise ShotFormatError(file, f"markers.{name}", "point a distinct from origin o", "a == o")
        cross = np.cross(e1 / n1, b - o)
        if np.linalg.norm(cross) <= 1e-9 * scale:
            raise ShotFormatError(file, f"markers.{name}", "point b off the line through o and a", "collinear points")
        markers[name] = m
    return markers


def _parse_angles(value: Any, markers: dict[str, np.ndarray], file: Path) -> list[tuple[str, str]]:
    if value is _MISSING:
        raise ShotFormatError(file, "angles", 'a list of marker pairs [["A", "B"], ...]', "missing")
    if not isinstance(value, list):
        raise ShotFormatError(file, "angles", 'a list of marker pairs [["A", "B"], ...]', describe(value))
    pairs: list[tuple[str, str]] = []
    for k, pair in enumerate(value):
        fname = f"angles[{k}]"
        if not isinstance(pair, list) or len(pair) != 2 or not all(isinstance(n, str) for n in pair):
            raise ShotFormatError(file, fname, 'a pair of marker names ["P", "Q"]', describe(pair))
        for n in pair:
            if n not in markers:
                raise ShotFormatError(file, fname, f"marker names defined in 'markers' ({', '.join(markers)})", f"unknown marker {n!r}")
        if pair[0] == pair[1]:
            raise ShotFormatError(file, fname, "two different markers", f"{pair[0]!r} twice")
        t = (pair[0], pair[1])
        if t in pairs:
            raise ShotFormatError(file, fname, "each pair once", f"{list(t)} again")
        pairs.append(t)
    return pairs


def _parse_xml_labels(value: Any, file: Path) -> dict[str, str] | None:
    if value is None:
        return None
    expected = 'an object {"left": "<camera label>", "right": "<camera label>"}'
    if not isinstance(value, dict):
        raise ShotFormatError(file, "xml_labels", expected, describe(value))
    out = {}
    for side in ("left", "right"):
        label = value.get(side)
        if not isinstance(label, str) or not label:
            raise ShotFormatError(file, f"xml_labels.{side}", "a camera label (string)", "missing" if side not in value else describe(label))
        out[side] = label
    if out["left"] == out["right"]:
        raise ShotFormatError(file, "xml_labels", "two different camera labels", f"{out['left']!r} twice")
    return out


# ----------------------------------------------------------------------------------------------
# writing


def _rel(p: Any, root: Path) -> str:
    p = Path(p)
    if p.is_absolute():
        try:
            return p.relative_to(root).as_posix()
        except ValueError:
            return p.as_posix()
    return p.as_posix()


def write_acquisition(shot_dir: str | Path, acq_or_fields: Acquisition | Mapping[str, Any]) -> Path:
    """Write ``shot_dir/acquisition.json`` atomically.

    Args:
        shot_dir: the shot folder (created if missing).
        acq_or_fields: an :class:`Acquisition`, or a mapping with the JSON keys (``fps``,
            ``cameras``, ``left``, ``right``, ``template``, optional ``clouds``, ``shaft`` as
            ``{"butt", "heel"}`` or a ``(butt, heel)`` pair, ``markers`` name -> (3, 3), ``angles``,
            optional ``xml_labels``, any extra keys). Paths may be relative to the shot folder or
            absolute (absolute paths inside the shot folder are written relative). ``format`` is
            added. Referenced files need not exist yet.

    Returns:
        The written file.

    Raises:
        ValueError: for content the reader would reject (bad fps, marker shape, unknown pair ...).
    """
    # absolute: relative field paths are joined to it and written back relative to it; with a
    # relative shot_dir they would be written relative to the working directory instead
    root = Path(shot_dir).absolute()
    if isinstance(acq_or_fields, Acquisition):
        a = acq_or_fields
        fields: dict[str, Any] = dict(a.extra)
        fields.update(
            fps=a.fps, cameras=a.cameras, left=a.left, right=a.right, clouds=a.clouds, template=a.template,
            shaft=a.shaft, markers=a.markers, angles=a.angles, xml_labels=a.xml_labels,
        )
        src_root = Path(a.root).absolute()
    else:
        fields = dict(acq_or_fields)
        src_root = root
    fields.pop("format", None)

    out: dict[str, Any] = {"format": ACQUISITION_FORMAT}
    fps = fields.pop("fps", None)
    if isinstance(fps, bool) or not isinstance(fps, (int, float, np.number)) or not math.isfinite(float(fps)) or fps <= 0:
        raise ValueError(f"fps: expected a positive finite number, got {fps!r}")
    out["fps"] = float(fps)
    for key in ("cameras", "left", "right"):
        if fields.get(key) is None:
            raise ValueError(f"{key}: a path is required")
        out[key] = _rel(_abs(fields.pop(key), src_root), root)
    clouds = fields.pop("clouds", None)
    if clouds is not None:
        out["clouds"] = _rel(_abs(clouds, src_root), root)
    if fields.get("template") is None:
        raise ValueError("template: a path is required")
    out["template"] = _rel(_abs(fields.pop("template"), src_root), root)

    shaft = fields.pop("shaft", None)
    if shaft is not None:
        if isinstance(shaft, Mapping):
            butt, heel = shaft["butt"], shaft["heel"]
        else:
            butt, heel = shaft
        out["shaft"] = {"butt": _vec(butt, (3,), "shaft.butt"), "heel": _vec(heel, (3,), "shaft.heel")}

    markers = fields.pop("markers", None) or {}
    if not markers:
        raise ValueError("markers: at least one marker frame is required")
    out["markers"] = {}
    for name, pts in markers.items():
        if not isinstance(name, str) or not name or _BAD_NAME_CHARS & set(name):
            raise ValueError(f"markers: bad marker name {name!r}")
        out["markers"][name] = _vec(pts, (3, 3), f"markers.{name}")

    angles = [tuple(p) for p in (fields.pop("angles", None) or [])]
    for p in angles:
        if len(p) != 2 or p[0] not in markers or p[1] not in markers or p[0] == p[1]:
            raise ValueError(f"angles: pair {list(p)} must name two different defined markers")
    if len(set(angles)) != len(angles):
        raise ValueError("angles: duplicate pair")
    out["angles"] = [list(p) for p in angles]

    labels = fields.pop("xml_labels", None)
    if labels is not None:
        out["xml_labels"] = {"left": str(labels["left"]), "right": str(labels["right"])}
    for key, value in fields.items():
        if key in out:
            continue
        out[key] = value
    file = root / ACQUISITION_FILE
    write_json_atomic(file, out)
    return file


def _abs(p: Any, root: Path) -> Path:
    p = Path(p)
    return p if p.is_absolute() else root / p


def _vec(value: Any, shape: tuple[int, ...], name: str) -> list[Any]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers of shape {shape}, got {arr.shape}")
    return arr.tolist()
