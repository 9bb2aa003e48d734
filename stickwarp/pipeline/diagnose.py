"""Where accuracy is lost, stage by stage, on a generated shot (its ground truth beside it).

:func:`diagnose_shot` runs the pipeline on a shot written by :func:`stickwarp.synth.generate_shot`
and, per frame, compares each stage's output with the truth:

* **motion**: stick points (labels shaft/blade) kept of the cloud's, and non-stick points kept
  (per object class);
* **align**: RMS distance of the aligned template's vertices to the true bent vertices (mm), and
  the same after the best rigid fit of one onto the other (the shape part: what the previous
  frame's bend leaves; the difference is the pose error); the rotation between the aligned and
  true rest frames (deg);
* **prune**: of the motion-kept stick points, the share the proximity pruning keeps, the
  non-stick points it keeps, and the same for the skeleton's (gated) input;
* **skeleton**: RMS distance of the active L1-medial samples to the true shaft centreline (mm);
* **curve**: RMS distance of the fitted bend curve to the true centreline (mm);
* **fem / measure**: vertex RMS of the bent template (mm), marker RMS (mm), angle errors (deg).

Host-side numpy only, outside the timed stages (it reads the frame's views in ``on_frame``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["diagnose_shot", "format_diagnosis", "point_polyline_distance", "tangent_at", "replay_surface_fit",
           "vertex_error_parts", "run_vertex_error_parts", "cuda_paths_forced"]


@contextlib.contextmanager
def cuda_paths_forced():
    """Inside the block the CUDA defaults' kernel paths run on any device, so that a CPU run takes
    the CUDA path's algorithm (not its bits: a GPU sums in other orders): the surface fit's nearest
    pairs, normal equations and fused vertex plan (its candidates in one replay), the Kabsch and
    profile-bend kernels, the glove spread's kernel, the refine and skin kernels, the crop's hash
    grid, the centreline table's blocks, and the seen-through count without the CPU's cull. The
    cached plans, which choose their paths when made, are dropped on entry and on exit. Used by
    ``perf/benchmarks/pipeline.py ops`` (the CUDA path's launch count on any machine) and the
    pipeline test that compares the two paths' angles."""
    import functools

    from stickwarp.bendfit import surface as S
    from stickwarp.bendfit import visibility as VI
    from stickwarp.pipeline import refine as RF
    from stickwarp.pipeline import skin as SK

    skin_init = SK.PlaneSectionSkin.__init__
    patches = [(S, flag, True) for flag in ("_NEAREST_PAIRS_KERNEL", "_NORMAL_EQUATIONS_KERNEL", "_VERTEX_FIT_FUSED",
                                            "_KABSCH_KERNEL", "_GLOVE_KERNEL")]
    patches += [(S, "_TABLE_LANES", 32), (RF, "_WITHIN_KERNEL", True),
                (RF, "refine_visible", functools.partial(RF.refine_visible, use_kernels=True)),
                (SK.PlaneSectionSkin, "__init__",
                 lambda self, *a, **k: skin_init(self, *a, **{**k, "use_kernels": True})),
                (VI.SeenThrough, "count_cloud",
                 lambda self, points, surfaces, viewpoint, **k: self.count(points, surfaces, viewpoint, **k))]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in patches]
    S.release_cached_plans()
    try:
        for obj, name, value in patches:
            setattr(obj, name, value)
        yield
    finally:
        for obj, name, value in reversed(saved):
            setattr(obj, name, value)
        S.release_cached_plans()


def point_polyline_distance(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point (N, 3) to the polyline (S, 3), metres, and its arc parameter in [0, 1]."""
    p = np.asarray(points, np.float64)[:, None, :]
    a = np.asarray(line[:-1], np.float64)[None]
    b = np.asarray(line[1:], np.float64)[None]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0.0, 1.0)
    d = np.linalg.norm(a + t[..., None] * ab - p, axis=-1)
    j = d.argmin(axis=1)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = (cum[j] + t[np.arange(len(j)), j] * seg[j]) / max(cum[-1], 1e-18)
    return d[np.arange(len(j)), j], s


def _kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The best rotation ``R`` (3, 3) of ``a`` onto ``b`` about their centroids, and the centroids."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T, ca, cb


def _kabsch_rms(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """RMS of ``a - b`` after the best rigid motion of ``a`` onto ``b`` (m), and its rotation (deg)."""
    R, ca, cb = _kabsch(a, b)
    r = (a - ca) @ R.T + cb - b
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))))
    return float(np.sqrt((r * r).sum(1).mean())), angle


def vertex_error_parts(measured: np.ndarray, true: np.ndarray, true_pose: np.ndarray) -> dict[str, float]:
    """A frame's vertex error split into the shape's and the pose's, the pose's in the stick's frame.

    The best rigid motion of ``measured`` onto ``true`` (Kabsch) leaves the shape's residual; the
    motion is given as a rotation vector in the true stick frame (its z: the shaft's axis at the butt,
    so ``roll_deg`` is the turn about the shaft) and as the move of the vertices' centroid in that
    frame (``axial_m`` along the shaft). Signs: from the measured vertices to the true ones.

    Args:
        measured, true: (V, 3) the same vertices, metres.
        true_pose: (4, 4) the truth's pose of the stick (its rotation gives the frame).

    Returns:
        ``{"rms_m", "shape_m", "rot_x_deg", "rot_y_deg", "roll_deg", "shift_x_m", "shift_y_m", "axial_m"}``.

    Example:
        >>> import numpy as np
        >>> v = np.random.default_rng(0).normal(size=(50, 3))
        >>> round(vertex_error_parts(v + [0.0, 0.0, 0.01], v, np.eye(4))["axial_m"], 6)
        -0.01
    """
    a = np.asarray(measured, np.float64)
    b = np.asarray(true, np.float64)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"vertex_error_parts: expected two (V, 3) arrays of one shape, got {a.shape} and {b.shape}")
    R, ca, cb = _kabsch(a, b)
    shape = (a - ca) @ R.T + cb - b
    # the rotation vector of R (axis times angle), in the stick frame
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    rotvec = w * (0.5 * angle / math.sin(angle)) if angle > 1e-12 else 0.5 * w
    Rs = np.asarray(true_pose, np.float64)[:3, :3]
    rot = np.degrees(Rs.T @ rotvec)
    shift = Rs.T @ (cb - ca)
    return {"rms_m": float(np.sqrt(((a - b) ** 2).sum(1).mean())), "shape_m": float(np.sqrt((shape ** 2).sum(1).mean())),
            "rot_x_deg": float(rot[0]), "rot_y_deg": float(rot[1]), "roll_deg": float(rot[2]),
            "shift_x_m": float(shift[0]), "shift_y_m": float(shift[1]), "axial_m": float(shift[2])}


def run_vertex_error_parts(out_dir: str | Path, truth_dir: str | Path) -> dict[int, dict[str, float]]:
    """:func:`vertex_error_parts` of every ok frame of a run (``frames/NNNNNN.npz``'s surface against the
    truth folder's ``vertices.npy`` and ``poses.npy``): ``{frame: parts}``."""
    from stickwarp.io import read_bend_csv

    out, truth = Path(out_dir), Path(truth_dir)
    true_v = np.load(truth / "vertices.npy", mmap_mode="r")
    poses = np.load(truth / "poses.npy")
    parts: dict[int, dict[str, float]] = {}
    for row in read_bend_csv(out / "bend.csv"):
        f = out / "frames" / f"{row['frame']:06d}.npz"
        if row["status"] != "ok" or not f.is_file() or row["frame"] >= true_v.shape[0]:
            continue
        with np.load(f) as z:
            parts[row["frame"]] = vertex_error_parts(z["surface_vertices"], true_v[row["frame"]], poses[row["frame"]])
    return parts


def tangent_at(line: np.ndarray, s_m: float) -> np.ndarray:
    """Unit tangent (3,) of a polyline (S, 3) at arc length ``s_m`` (metres from its first point),
    the chord over the segment holding ``s_m``."""
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    k = int(np.clip(np.searchsorted(np.cumsum(seg), s_m), 0, len(seg) - 1))
    d = line[k + 1] - line[k]
    return d / max(np.linalg.norm(d), 1e-18)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def _marker_arcs(shot: Any) -> dict[str, float]:
    """Each marker frame's arc length on the shaft (metres): the mid-point of its rows o and a, which
    span its tangent."""
    return {n: 0.5 * float(np.asarray(m, np.float64)[:2, 2].sum()) for n, m in shot.acquisition.markers.items()}


def _tangent_angles(line: np.ndarray, marker_s: dict[str, float], pairs: list[str]) -> dict[str, float]:
    """Per pair key ``"A_B"``, the angle between the polyline's tangents at the two markers, degrees."""
    out = {}
    for key in pairs:
        a, b = key.split("_")
        out[key] = _angle_deg(tangent_at(line, marker_s[a]), tangent_at(line, marker_s[b]))
    return out


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


@dataclasses.dataclass
class FrameDiagnosis:
    frame: int
    status: str
    values: dict[str, float]


def diagnose_shot(shot_dir: str | Path, truth_dir: str | Path, out_dir: str | Path, *, config: Any = None,
                  device: str = "cpu", frames: tuple[int, int] | None = None) -> list[FrameDiagnosis]:
    """Runs the pipeline on a generated shot and returns per-frame stage figures (see the module doc)."""
    import torch

    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.synth import labels as L
    from stickwarp.synth import read_truth

    truth = read_truth(truth_dir)
    from stickwarp.io import open_shot

    shot = open_shot(shot_dir)
    eye = np.asarray(shot.rig.left.center, np.float64)
    # the centreline's tangent angles between the marker frames: the bend the curve / surface fit
    # found, before the FEM follows it
    marker_s = _marker_arcs(shot)
    pairs = [k for k in truth.angles_deg if all(n in marker_s for n in k.split("_"))]
    rest = None
    config = config or PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                                    write_stage_data=False))
    rows: list[FrameDiagnosis] = []
    stick_labels = np.array(L.STICK_LABELS)

    def on_frame(frame: Any) -> None:
        nonlocal rest
        i = frame.index
        v: dict[str, float] = {}
        d = frame.data
        lab = truth.labels(i).cloud
        tv = truth.vertices[i].astype(np.float64)
        centre = truth.centreline[i].astype(np.float64)
        is_stick = np.isin(lab, stick_labels)
        v["cloud_stick"] = float(is_stick.sum())
        keep = d.get("motion_keep")
        if keep is not None and keep.shape[0] == len(lab):
            k = keep.bool().cpu().numpy()
            mlab = lab[k]
            v["motion_stick"] = float(np.isin(mlab, stick_labels).sum())
            v["motion_other"] = float((~np.isin(mlab, stick_labels)).sum())
            for name, code in (("glove", L.GLOVE), ("arm", L.ARM), ("floor", L.FLOOR), ("wall", L.WALL),
                               ("body", L.BODY), ("puck", L.PUCK), ("outlier", L.OUTLIER)):
                v[f"motion_{name}"] = float((mlab == code).sum())
            if "prune_keep" in d:
                pk = d["prune_keep"].bool().cpu().numpy()
                si = d["skeleton_input"].cpu().numpy().astype(bool)
                ms = np.isin(mlab, stick_labels)
                v["prune_stick"] = float((pk & ms).sum())
                v["prune_other"] = float((pk & ~ms).sum())
                v["skin_stick"] = float((si & ms).sum())
                v["skin_other"] = float((si & ~ms).sum())
                # stick points the gate dropped, and where the kept non-stick points are from
                v["skin_glove_arm"] = float((si & ((mlab == L.GLOVE) | (mlab == L.ARM))).sum())
        if "aligned_vertices" in d:
            av = d["aligned_vertices"].double().cpu().numpy()
            v["align_rms_mm"] = _rms(np.linalg.norm(av - tv, axis=1)) * 1e3
            shape_rms, rot = _kabsch_rms(av, tv)
            v["align_shape_mm"] = shape_rms * 1e3
            v["align_rot_deg"] = rot
            v["align_global"] = float(d.get("align_mode") == "global")
            # the aligned template's visible-side offset: mean signed distance along the view ray
        if "aligned_icp" in d:
            ai = d["aligned_icp"].double().cpu().numpy()
            v["align_icp_rms_mm"] = _rms(np.linalg.norm(ai - tv, axis=1)) * 1e3
            v["align_icp_rot_deg"] = _kabsch_rms(ai, tv)[1]
            # the mean offset of the aligned template from the truth along the shaft, along the
            # view ray (+: away from the camera) and across both (mm)
            e3 = centre[-1] - centre[0]
            e3 /= np.linalg.norm(e3)
            ray = centre.mean(0) - eye
            e1 = ray - e3 * (ray @ e3)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(e3, e1)
            D = (ai - tv).mean(0)
            v["align_axis_mm"], v["align_depth_mm"], v["align_lateral_mm"] = (float(D @ e) * 1e3 for e in (e3, e1, e2))
        sk = d.get("skeleton")
        if sk is not None:
            act = sk.active.bool().cpu().numpy()
            pts = sk.samples.double().cpu().numpy()[act]
            if len(pts):
                dist, s = point_polyline_distance(pts, centre)
                inner = (s > 0.02) & (s < 0.93)
                v["skel_rms_mm"] = _rms(dist[inner]) * 1e3
                v["skel_med_mm"] = float(np.median(dist[inner])) * 1e3 if inner.any() else float("nan")
                v["skel_cover"] = float(np.ptp(s[dist < 0.01])) if (dist < 0.01).any() else 0.0
        cp = d.get("curve_points")
        if cp is not None:
            c = cp.double().cpu().numpy()
            dist, _ = point_polyline_distance(c, centre)
            v["curve_rms_mm"] = _rms(dist) * 1e3
            cur, tru = _tangent_angles(c, marker_s, pairs), _tangent_angles(centre, marker_s, pairs)
            v.update({f"curve_err_{key}": cur[key] - tru[key] for key in pairs})
        if "surface_vertices" in d:
            sv = d["surface_vertices"].double().cpu().numpy()
            v["fem_rms_mm"] = _rms(np.linalg.norm(sv - tv, axis=1)) * 1e3
        if "markers" in d and truth.markers:
            names = list(truth.markers)
            meas = d["markers"].double().cpu().numpy()
            tm = np.stack([truth.markers[n][i] for n in names]).astype(np.float64)
            if meas.shape == tm.shape:
                v["marker_rms_mm"] = _rms(np.linalg.norm((meas - tm).reshape(-1, 3), axis=1)) * 1e3
        ang = d.get("angles_deg")
        for key, true in truth.angles_deg.items():
            v[f"true_{key}"] = float(true[i])
            if ang is not None and key in ang:
                v[f"err_{key}"] = float(ang[key] - true[i])
        v.update({f"q_{k}": float(x) for k, x in frame.quality.items()})
        rows.append(FrameDiagnosis(i, frame.status, v))

    run_shot(shot_dir, out_dir, config=config, device=device, frames=frames, on_frame=on_frame)
    return rows


_COLUMNS = (
    ("stick kept", lambda v: f"{v.get('motion_stick', math.nan):.0f}/{v.get('cloud_stick', math.nan):.0f}"),
    ("other kept", lambda v: f"{v.get('motion_other', math.nan):.0f}"),
    ("glove+arm", lambda v: f"{v.get('motion_glove', math.nan) + v.get('motion_arm', math.nan):.0f}"),
    ("align RMS mm", lambda v: f"{v.get('align_rms_mm', math.nan):.1f}"),
    ("align shape mm", lambda v: f"{v.get('align_shape_mm', math.nan):.1f}"),
    ("prune stick %", lambda v: f"{100 * v.get('prune_stick', math.nan) / max(v.get('motion_stick', math.nan), 1):.0f}"),
    ("prune other", lambda v: f"{v.get('prune_other', math.nan):.0f}"),
    ("skel-in stick/other", lambda v: f"{v.get('skin_stick', math.nan):.0f}/{v.get('skin_other', math.nan):.0f}"),
    ("skel RMS mm", lambda v: f"{v.get('skel_rms_mm', math.nan):.1f}"),
    ("curve RMS mm", lambda v: f"{v.get('curve_rms_mm', math.nan):.1f}"),
    ("fem RMS mm", lambda v: f"{v.get('fem_rms_mm', math.nan):.1f}"),
    ("marker mm", lambda v: f"{v.get('marker_rms_mm', math.nan):.1f}"),
)


def format_diagnosis(rows: list[FrameDiagnosis]) -> str:
    """A Markdown table, one row per frame, then the medians over the ok frames."""
    keys = sorted({k[4:] for r in rows for k in r.values if k.startswith("err_")})
    head = ["frame", "status"] + [c for c, _ in _COLUMNS] + [f"true/err {k}" for k in keys]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [str(r.frame), r.status] + [f(r.values) for _, f in _COLUMNS]
        cells += [f"{r.values.get('true_' + k, math.nan):.1f}/{r.values.get('err_' + k, math.nan):+.2f}" for k in keys]
        lines.append("| " + " | ".join(cells) + " |")
    ok = [r for r in rows if r.status == "ok"]
    if ok:
        def med(name: str) -> float:
            vals = [r.values[name] for r in ok if name in r.values and math.isfinite(r.values[name])]
            return float(np.median(vals)) if vals else math.nan

        summary = {name: med(name) for name in ("motion_stick", "cloud_stick", "motion_other", "align_rms_mm",
                                                "align_shape_mm", "skel_rms_mm", "curve_rms_mm", "fem_rms_mm",
                                                "marker_rms_mm")}
        summary["prune_stick_frac"] = float(np.median([r.values.get("prune_stick", 0) / max(r.values.get("motion_stick", 1), 1) for r in ok]))
        for k in keys:
            e = np.array([r.values["err_" + k] for r in ok if "err_" + k in r.values])
            summary[f"angle_rms_{k}"] = _rms(e)
            c = np.array([r.values["curve_err_" + k] for r in ok if "curve_err_" + k in r.values])
            if c.size:
                summary[f"curve_angle_rms_{k}"] = _rms(c)  # the centreline's own angle, before the FEM
        lines.append("")
        lines.append(f"ok {len(ok)}/{len(rows)}; medians over ok frames: " +
                     ", ".join(f"{k} {v:.3g}" for k, v in summary.items()))
    return "\n".join(lines)


def replay_surface_fit(shot_dir: str | Path, truth_dir: str | Path, out_dir: str | Path,
                       variants: dict[str, dict[str, Any]], *, config: Any = None, device: str = "cpu",
                       frames: tuple[int, int] | None = None) -> dict[str, dict[str, Any]]:
    """Other surface-fit settings on the pipeline's own frames, the tracking held fixed.

    The pipeline runs as configured; on every frame the surface fit ran on, each variant refits the
    same points from the same first start with ``fit_surface_bend``'s keyword arguments overridden by
    the variant's (e.g. ``{"exclude_below_m": 0.25}``, ``{"radii_m": [0.03, 0.02, 0.02]}``), and its
    centreline's tangent angles between the marker frames are compared with the truth's. Nothing a
    variant finds reaches the pipeline, so every variant sees the same frames: a comparison of fit
    settings without the tracking's carry-over (a change on a few frames moves the rest of a run).

    Args:
        shot_dir, truth_dir: a generated shot and its truth; out_dir: the pipeline's run folder.
        variants: name -> keyword overrides (``{}``: the pipeline's own settings, a check).
        config, device, frames: as :func:`stickwarp.pipeline.run_shot`.

    Returns:
        name -> ``{"frames": n, "angle_rms_deg": {pair: RMS}, "angle_bias_deg": {pair: mean},
        "errors_deg": {frame: {pair: error}}}``.
    """
    import torch

    from stickwarp.bendfit import surface as S
    from stickwarp.io import open_shot
    from stickwarp.pipeline import PipelineConfig, RunConfig, run_shot
    from stickwarp.pipeline.refine import _within
    from stickwarp.synth import labels as LB
    from stickwarp.synth import read_truth

    truth = read_truth(truth_dir)
    shot = open_shot(shot_dir)
    marker_s = _marker_arcs(shot)
    pairs = [k for k in truth.angles_deg if all(n in marker_s for n in k.split("_"))]
    config = config or PipelineConfig(run=RunConfig(plot=False, overlay_video=False, recording=False,
                                                    write_stage_data=False))
    errors: dict[str, dict[int, dict[str, float]]] = {name: {} for name in variants}
    running: dict[str, np.ndarray] = {}

    def on_frame(frame: Any) -> None:
        inputs = frame.data.get("surface_fit_inputs")
        if inputs is None:
            return
        i = frame.index
        true = _tangent_angles(truth.centreline[i].astype(np.float64), marker_s, pairs)
        R, t, b = inputs["starts"][0]
        length = inputs["kwargs"]["length_m"]
        s = torch.linspace(0.0, length, 129, dtype=torch.float64, device=b.device)
        fits: dict[str, Any] = {}
        for name, override in variants.items():
            if "_best_of" in override:
                continue
            kw = {**inputs["kwargs"], **{k: tuple(v) if isinstance(v, list) else v for k, v in override.items()
                                         if not k.startswith("_")}}
            start, points = (R, t, b), inputs["points"]
            how = override.get("_start")
            if how == "truth":
                true_v = torch.as_tensor(truth.vertices[i], dtype=torch.float64, device=b.device)
                start = S.fit_to_vertices(inputs["rest"], true_v, R, t, b, length_m=length)
            elif how in ("cantilever", "three_point", "between"):
                start = S.profile_start(inputs["rest"], R, t, b, how, length_m=length,
                                        load_arc_m=kw.get("load_arc_m") or inputs["profile_load_arc_m"])
            elif how is not None:
                raise ValueError(f"replay_surface_fit: '_start': expected 'truth', 'cantilever', 'three_point' or 'between', "
                                 f"got {how!r}")
            if override.get("_points") == "stick":
                if points is not frame.data["motion_points"]:
                    raise ValueError("replay_surface_fit: '_points': 'stick' needs the fit to see the motion-pruned "
                                     "cloud itself (run.surface_fit_hand_zones off, one start)")
                labels = truth.labels(i).cloud[frame.data["motion_keep"].bool().cpu().numpy()]
                stick = ~np.isin(labels, (LB.GLOVE, LB.ARM))
                points = points[torch.as_tensor(stick, device=points.device)]
            fits[name] = (S.fit_surface_bend(points, inputs["rest"], inputs["rest_normals"], *start,
                                             inputs["viewpoint"], **kw), points, kw)
        for name, override in variants.items():
            if "_best_of" not in override:
                continue
            # the members' costs over one crop (points near any member's result), each at its result
            # (no iterations), so that they count the same points
            members = [fits[m] for m in override["_best_of"]]
            pts = members[0][1]
            near = torch.zeros(pts.shape[0], dtype=torch.bool, device=pts.device)
            for fit, _, _ in members:
                near |= _within(pts.double(), fit.vertices, 0.05, 4096)
            costs = [float(S.fit_surface_bend(pts[near], inputs["rest"], inputs["rest_normals"], fit.rotation,
                                              fit.translation, fit.bend, inputs["viewpoint"],
                                              **{**kw, "crop_m": None, "iterations_per_radius": 0}).cost)
                     for fit, _, kw in members]
            costs = np.nan_to_num(np.asarray(costs), nan=np.inf)
            if override.get("_running"):  # the members' costs summed over the frames so far
                total = running.setdefault(name, np.zeros(len(costs)))
                total += np.minimum(costs, 1e6)  # a member with no cost this frame: a large one, not inf
                costs = total
            best = int(np.argmin(costs))
            fits[name] = members[best]
        for name, (fit, _, _) in fits.items():
            got = _tangent_angles(S.centreline(fit, s, length_m=length).double().cpu().numpy(), marker_s, pairs)
            errors[name][i] = {k: got[k] - true[k] for k in pairs}

    run_shot(shot_dir, out_dir, config=config, device=device, frames=frames, on_frame=on_frame)
    out: dict[str, dict[str, Any]] = {}
    for name, per in errors.items():
        e = np.array([[v[k] for k in pairs] for v in per.values()]).reshape(-1, len(pairs))
        out[name] = {"frames": len(per),
                     "angle_rms_deg": {k: _rms(e[:, j]) for j, k in enumerate(pairs)},
                     "angle_bias_deg": {k: float(e[:, j].mean()) if len(e) else math.nan for j, k in enumerate(pairs)},
                     "errors_deg": per}
    return out
