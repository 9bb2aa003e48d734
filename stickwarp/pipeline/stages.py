"""The stages in frame-loop order, wrapped to read and fill a :class:`~stickwarp.pipeline.Frame`.

Each wrapper holds the stage object that allocates once per shot (``stickwarp.motion``,
``stickwarp.align``, ``stickwarp.skeleton``, ``stickwarp.curve``, ``stickwarp.fem``) and moves the
frame's tensors between them; the frame-to-frame state (the previous pose and bent template, the
FEM's warm start) lives here too, so that a failed frame can reset it.

Losing and finding the stick: a tracked pose is checked against the pose predicted at constant
velocity (``tracking_jump``, ``tracking_lost``); a failed frame resets the tracking, and the next
frames first re-acquire it by tracking from the last measured frame's pose and bend
(``run.reacquire_window_frames``) before the global step (FPFH + RANSAC, with the turned-over
candidate, confirmed by a second seed, checked against the last and the predicted pose).

Host synchronisations per frame: the motion-pruned cloud's size (a boolean index), the pose
read for the FEM's rigid warm start, and the angles and quality figures read for the results.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import warp as wp

from stickwarp.io.shot import Shot
from stickwarp.pipeline.config import PipelineConfig, RunConfig
from stickwarp.pipeline.frame import STATUS_OK, Frame

__all__ = ["Pipeline", "build_pipeline", "vertex_normals"]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted outward vertex normals of a triangle mesh, (V, 3) unit vectors."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


@dataclass
class _Tracking:
    """What carries over from one frame to the next."""

    pose: np.ndarray | None = None            # (4, 4) template -> world of the last ok frame
    bent_template_frame: torch.Tensor | None = None  # (V, 3) last bent surface, template frame
    index: int = -1                            # that frame's index
    prev_pose: np.ndarray | None = None        # the same one frame earlier (consecutive frames only)
    prev_bent_template_frame: torch.Tensor | None = None


def _pose_to_device(pose: np.ndarray, dtype: torch.dtype, device: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """``(R (3, 3), t (3,))`` of a host (4, 4) pose on ``device`` in ``dtype``, in one copy not
    waited for on CUDA (:func:`stickwarp.device.host_to_device`; 9 waits a frame in the H100 curve
    stage before)."""
    from stickwarp.device import host_to_device

    pose = np.asarray(pose, dtype=np.float64)
    x = host_to_device(np.concatenate([pose[:3, :3].reshape(9), pose[:3, 3]]), dtype, device)
    return x[:9].view(3, 3), x[9:]


def _read_figures(values: dict[str, torch.Tensor]) -> dict[str, float]:
    """0-d device tensors (any dtypes) as floats through float32, in one host read: one stack per
    dtype rather than a cast per value (on CUDA each is a launch, ~16 of them a frame)."""
    groups: dict[torch.dtype, list[str]] = {}
    for key, v in values.items():
        groups.setdefault(v.dtype, []).append(key)
    order = [key for keys in groups.values() for key in keys]
    parts = [torch.stack([values[key].reshape(()) for key in keys]).float() for keys in groups.values()]
    read = (parts[0] if len(parts) == 1 else torch.cat(parts)).cpu().numpy() if parts else ()
    got = dict(zip(order, (float(v) for v in read)))
    return {key: got[key] for key in values}


class Pipeline:
    """The stages of one shot, in order, and the tracking state between frames.

    Attributes:
        stages: ``[(name, callable(frame)), ...]`` in frame-loop order.
    """

    def __init__(self, shot: Shot, template: Any, config: PipelineConfig, device: str) -> None:
        from stickwarp.align.stage import AlignStage
        from stickwarp.bendfit import BendFitStage
        from stickwarp.fem.fit import TemplateBender
        from stickwarp.motion.stage import MotionStage
        from stickwarp.skeleton import SkeletonStage

        self.device = device
        self.config = config
        self.template = template
        rig = shot.rig
        viewpoint = rig.left.center
        surface = np.asarray(template.surface_vertices, dtype=np.float64)
        self.rest_surface = torch.as_tensor(surface, dtype=torch.float32, device=device)
        self.motion = MotionStage(rig, rig.image_size, config.motion, device)
        rest_normals = vertex_normals(surface, template.surface_faces)
        self.align = AlignStage(surface, rest_normals, viewpoint, config.align, device)
        self.skeleton = SkeletonStage(template, config.skeleton, device, capacity=config.motion.max_points,
                                      view_origin=viewpoint)
        self.skeleton_wide = None
        if config.run.bend_passes > 0 and config.run.first_gate_m is not None:
            import dataclasses

            prune = config.skeleton.prune
            wide = dataclasses.replace(prune, recentre_radius_m=config.run.first_gate_m,
                                       radius_m=max(prune.radius_m, 2.0 * config.run.first_gate_m))
            self.skeleton_wide = SkeletonStage(template, dataclasses.replace(config.skeleton, prune=wide), device,
                                               capacity=config.motion.max_points, view_origin=viewpoint)
        # the bend curve: the physical fit (default) or the thesis's quadratic (bendfit.mode = "thesis")
        self.curve = BendFitStage(config.skeleton.polyline.n_bins, config.bendfit, device, template=template,
                                  curve_config=config.curve)
        self.bender = TemplateBender(template, config.fem, device)
        shaft = np.asarray(template.heel, float) - np.asarray(template.butt, float)
        self.shaft_length = float(np.linalg.norm(shaft))
        # the curve is sampled from the butt to the end of its valid range (curve.s_range[1]): past
        # it the quadratic is extrapolated, and the FEM leaves constraints past the samples' end free
        self.curve_u = torch.linspace(0.0, 1.0, 129, device=device)
        self._surface_s = self.curve_u.double() * self.shaft_length  # the surface fit's centreline samples (m)
        self.viewpoint = torch.as_tensor(np.asarray(viewpoint, dtype=np.float64), device=device)
        names, rest_markers = template.marker_points()
        self.marker_names = names
        self.rest_markers = rest_markers.reshape(-1, 3, 3)
        emb = template.embed_markers()
        tets = np.asarray(template.tets, dtype=np.int64)
        self.marker_nodes = torch.as_tensor(tets[np.asarray(emb.tet, dtype=np.int64)], device=device)
        self.marker_bary = torch.as_tensor(np.asarray(emb.bary), dtype=torch.float64, device=device)
        self.pairs = [tuple(p) for p in shot.acquisition.angles]
        self.min_motion_points = 200
        self.tracking = _Tracking()
        self.reference_fitness: float | None = None
        self.last_ok: tuple[int, np.ndarray] | None = None  # (frame, pose) of the last measured frame
        self.last_good_bent: tuple[int, torch.Tensor] | None = None  # (frame, bent template frame) of it
        self._last_track: _Tracking | None = None  # the tracking state after the last measured frame
        self._surface_fit_warned = False
        self.rest_centroid = surface.mean(axis=0)
        # linearised cantilever bend modes of the rest template (tracked frames fit their amplitude)
        self.bend_modes = torch.as_tensor(self._bend_modes(surface, config.run.bend_mode_top_m, config.run.bend_mode_load_m),
                                          device=device)
        self._butt_region = torch.as_tensor(surface[:, 2] < (config.run.skeleton_butt_exclude_m or 0.0), device=device)
        self._butt_section = torch.as_tensor(surface[:, 2] < (config.run.pose_butt_section_m or 0.0), device=device)
        self._skin_samples = 257
        self._skin = None  # :class:`stickwarp.pipeline.skin.PlaneSectionSkin`, built on first use
        self._normals_cache: tuple[torch.Tensor, torch.Tensor] | None = None  # (global source, its normals)
        self._faces_t = torch.as_tensor(np.asarray(template.surface_faces, dtype=np.int64), device=device)
        self._rest_normals = torch.as_tensor(rest_normals, device=device)
        self._rest_surface64 = self.rest_surface.double()  # the surface fit's, allocated once
        self._miss_mask: torch.Tensor | None = None  # :meth:`_miss_vertices`, built on first use
        self._seen = None  # :meth:`_seen_through`, built on first use
        self._surface_subsample = torch.arange(0, surface.shape[0], 8, device=device)
        self._rest_sub64 = self._rest_surface64[self._surface_subsample]  # its starts' (a smooth skin)
        # the shaft's part of that subsample (rest z up to the heel): the support's crop without the blade
        self._shaft_subsample = self._surface_subsample[self.rest_surface[self._surface_subsample, 2] <= self.shaft_length]
        self.stages = [("motion", self._motion), ("align", self._align), ("skeleton", self._skeleton),
                       ("curve", self._curve), ("fem", self._fem), ("measure", self._measure)]

    # ---------------------------------------------------------------- stages
    def _motion(self, frame: Frame) -> None:
        if frame.left_next is None:
            frame.fail("no_next_frame", "the motion mask needs a neighbouring frame's images")
            return
        result = self.motion(frame.left, frame.left_next, frame.right, frame.right_next, frame.points)
        moving = self.motion.kept_points(frame.points, result.keep)
        frame.data["motion_points"] = moving
        frame.data["motion_keep"] = result.keep  # (N,) bool view of the stage's buffer (diagnostics)
        frame.data["mask_left"], frame.data["mask_right"] = result.mask_left, result.mask_right
        frame.quality["motion_points"] = float(moving.shape[0])
        if moving.shape[0] >= self.min_motion_points:
            if self.config.run.still_support_fraction is not None:
                self._support_stick(frame, result.keep)
            return
        still = self._still_points(frame)
        if still is not None:
            frame.data["motion_points"], frame.data["motion_keep"] = still
            frame.quality["motion_still_points"] = float(still[0].shape[0])
            return
        frame.fail("no_stick_points", f"only {moving.shape[0]} moving points (need {self.min_motion_points})")

    def _support_stick(self, frame: Frame, keep: torch.Tensor) -> None:
        """``run.still_support_fraction``: the share of the cloud's points around the slowly moving
        tracked stick that the motion mask kept (``motion_stick_support``); below the fraction those
        points join the moving ones. A stick slowing down after the shot fades from the mask while
        the arms still move (generated wrist shots: 50-80 % of its points kept, and the tracking
        slipped 3-40 cm)."""
        run = self.config.run
        crop = run.still_support_crop_m
        if not self._slow_tracked(0.5 * crop):
            return
        near = self._near_tracked(frame, crop, shaft_only=not run.still_support_blade)
        if near is None:
            return
        keep = keep.to(near.device)
        n_near, n_kept = torch.stack([near.sum(), (near & keep).sum()]).tolist()  # one host sync
        if n_near < run.still_min_points:
            return
        support = n_kept / n_near
        frame.quality["motion_stick_support"] = support
        if support < run.still_support_fraction:
            union = keep | near
            frame.data["motion_points"] = self.motion.kept_points(frame.points, union)
            frame.data["motion_keep"] = union
            frame.quality["motion_still_points"] = float(n_near - n_kept)

    def _still_points(self, frame: Frame) -> tuple[torch.Tensor, torch.Tensor] | None:
        """When the stick hardly moves (before the swing, in the follow-through) the motion mask
        keeps too few of its points: the cloud's points within ``run.still_crop_m`` of the tracked
        bent template instead, ``(points (M, 3), keep (N,) bool)``, or ``None`` (no recent
        tracking, option off, or fewer than ``run.still_min_points``). On a generated 100-frame slap
        shot the motion stage kept 0-20 of the stick's ~170 points from frame 41 on."""
        run = self.config.run
        near = self._near_tracked(frame, run.still_crop_m)
        if near is None:
            return None
        count = int(near.sum())
        if count < run.still_min_points:
            return None
        return frame.points[near].contiguous(), near

    def _slow_tracked(self, limit_m: float) -> bool:
        """Whether the tracked stick's centroid moved less than ``limit_m`` over its last frame
        (half the support's crop: only then does the crop around its last pose still hold it, with
        room for it to speed up; at a slap shot's impact it moves 10-18 cm a frame, up from 4-6 cm,
        and with the whole crop as the limit the crop around the last pose held the ice and the
        arms: tracking jumped on 4 of 10 generated slap shots)."""
        tr = self.tracking if self.tracking.pose is not None else self._last_track
        if tr is None or tr.pose is None or tr.prev_pose is None:
            return False
        return self._pose_change(tr.pose, tr.prev_pose)[1] < limit_m

    def _near_tracked(self, frame: Frame, crop_m: float | None, *, shaft_only: bool = False) -> torch.Tensor | None:
        """(N,) bool: the cloud's points within ``crop_m`` of the last tracked bent template (its
        shaft only: ``shaft_only``), or ``None`` (no recent tracking, or ``crop_m`` None)."""
        run = self.config.run
        tr = self.tracking if self.tracking.pose is not None else self._last_track
        if crop_m is None or tr is None or tr.pose is None or frame.points is None:
            return None
        if frame.index - tr.index > max(1, run.reacquire_window_frames):
            return None
        pose = np.asarray(tr.pose)
        R, t = _pose_to_device(pose, torch.float32, self.device)
        sub = self._shaft_subsample if shaft_only else self._surface_subsample
        surface = tr.bent_template_frame[sub] @ R.T + t
        pts = frame.points
        crop = float(crop_m)
        box = ((pts >= surface.min(0).values - crop) & (pts <= surface.max(0).values + crop)).all(dim=1)
        idx = box.nonzero()[:, 0]
        near = torch.zeros(pts.shape[0], dtype=torch.bool, device=pts.device)
        for k in range(0, idx.shape[0], 16384):  # bounded memory: chunks of the box's points
            part = idx[k:k + 16384]
            near[part] = torch.cdist(pts[part], surface).min(dim=1).values < crop
        return near

    def _align(self, frame: Frame) -> None:
        """Tracks the template onto the frame's motion-pruned cloud, or aligns it globally on the
        first frame and after a loss. Within ``run.reacquire_window_frames`` of the last measured
        frame a loss is first answered by tracking from that frame's pose (moved on at its
        velocity) and bend; only if that fails too (``tracking_lost``, ``tracking_jump``) does the
        same frame go to the global step."""
        run = self.config.run
        last = self._last_track
        gap = frame.index - last.index if last is not None else 0
        if self.tracking.pose is None and last is not None and 0 < gap <= run.reacquire_window_frames:
            # from the pose moved on at the last velocity, then from the last pose itself: over a
            # gap the velocity's noise (of poses refined frame by frame) adds up, on generated slap
            # frames to 4 deg and 6 cm after 2 frames, outside the tracking ICP's reach
            before, tries = dict(frame.quality), 0
            for predict in (True, False) if last.prev_pose is not None and run.predict_motion else (False,):
                self.tracking = dataclasses.replace(last)
                self.align.resume(last.pose)
                self._track(frame, predict=predict)
                if frame.ok:
                    frame.quality.update(align_reacquired_gap=float(gap), align_reacquired_predicted=float(predict))
                    return
                if frame.status not in ("tracking_lost", "tracking_jump", "alignment_failed"):
                    return
                tries += 1  # what the failed try reported goes with it
                _retry(frame, {**before, "align_reacquire_failed": float(tries)})
            self.align.lose()
            self.tracking = _Tracking()
        if self.tracking.pose is not None:
            self._track(frame)
        else:
            self._align_from(frame)

    def _track(self, frame: Frame, *, predict: bool = True) -> None:
        """Tracking from ``self.tracking``; where it jumps (``tracking_jump``), again from sources
        bent further by each of ``run.track_retry_bend_deg`` along the bend modes, the best ICP
        fitness of the tries that pass kept. At a slap shot's bend rise (5-6 deg a frame) the rigid
        ICP of the last frame's bend slipped: generated slap seed 7 turned 26 deg from its
        prediction at frame 6, and frames 6-11 (the peak among them) were lost."""
        run = self.config.run
        slot = self.align.last_slot
        before = dict(frame.quality)
        self._align_from(frame, predict=predict)
        if (frame.status != "tracking_jump" or not run.track_retry_bend_deg or slot is None
                or frame.index - self.tracking.index != 1):
            return  # only right after a measured frame: a re-acquisition's retries took wrong bends
        start = self.align.slot_pose(slot)  # one call since: still in the ring
        first = (frame.status, frame.detail, dict(frame.quality))
        tries = [(axis, math.radians(deg)) for axis in run.bend_mode_axes for deg in run.track_retry_bend_deg]

        def attempt(offset):
            _retry(frame, dict(before))
            self.align.resume(start)
            self._align_from(frame, predict=predict, bend_offset=offset)
            return frame.quality.get("align_fitness", -1.0) if frame.ok else None

        fits = [attempt(offset) for offset in tries]
        passed = [k for k, f in enumerate(fits) if f is not None]
        if not passed:
            frame.status, frame.detail, frame.quality = first
            frame.quality["track_retries_failed"] = float(len(tries))
            frame.data.pop("pose", None)
            return  # the frame fails: the loop's ``lost`` hook resets the align stage
        best = max(passed, key=lambda k: fits[k])
        if best != len(tries) - 1:
            attempt(tries[best])  # again, so that the align stage goes on from it (deterministic)
        frame.quality["track_retry_bend_deg"] = math.degrees(tries[best][1])
        frame.quality["track_retry_axis"] = float(tries[best][0])

    def _align_from(self, frame: Frame, *, predict: bool = True, bend_offset: tuple[int, float] | None = None) -> None:
        tr = self.tracking
        source = tr.bent_template_frame if tr.pose is not None else None
        if source is not None and bend_offset is not None:  # a retry of :meth:`_track`
            axis, rad = bend_offset
            source = (source.double() + rad * self.bend_modes[axis]).to(source.dtype)
        D = None  # predicted template-frame motion since the last frame (constant velocity)
        gap = frame.index - tr.index
        if source is not None and tr.prev_pose is not None and gap >= 1 and predict:
            run = self.config.run
            if run.predict_bend and gap == 1:  # the bend's change over the last frame, once more
                source = 2.0 * source - tr.prev_bent_template_frame
            if run.predict_motion:
                # the align stage starts ICP from the last pose P1; a source moved by D = P2^-1 P1
                # (the last frame's motion, in the template frame) starts it at P1 P2^-1 P1; after
                # ``gap`` frames (a re-acquisition) the motion ``gap`` times over
                D = np.linalg.matrix_power(self._frame_motion(tr), gap)
                if run.predict_twist is False:
                    D = self._without_twist(D)
                Dr, Dt = _pose_to_device(D, source.dtype, source.device)
                source = source @ Dr.T + Dt
            source = source.contiguous()
        seed = self.config.align.seed + frame.index
        family = self._recovery_family(frame) if source is None else []
        gsrc = None
        if family:
            # after a loss while the stick was bent: the global step on each template of the family
            # (the last measured bend scaled, the rest template among them), the best fitness kept
            best, best_fit, trials = None, -1.0, []
            for k, candidate in enumerate(family):
                self.align.lose()
                trial = self.align(frame.data["motion_points"], source=None, seed=seed, **self._global_kwargs(candidate))
                trials.append(trial)
                fit = float(trial.quality.numpy()[0]) if trial.mode == "global" else -1.0
                if fit > best_fit:
                    best, best_fit = k, fit
            if best is None:  # no template of the family aligned globally (e.g. too few points)
                frame.fail("alignment_failed", f"no global alignment of the {len(family)} recovery templates")
                return
            gsrc = family[best]
            frame.quality["align_recovery_scale"] = float(self.config.run.recover_scales[best])
        frame.data["global_source"] = gsrc
        if family and best == len(family) - 1:
            result = trial
        elif family:
            # the align stage tracks from its last call: the best one again, which is the same global
            # alignment (template, cloud and seed): its result made the last one, not computed again
            result = self.align.adopt(trials[best])
        else:
            result = self.align(frame.data["motion_points"], source=source, seed=seed, **self._global_kwargs(gsrc))
        pose = result.pose_numpy()
        fitness, rmse = (float(v) for v in result.quality.numpy()[:2])
        frame.quality.update(align_fitness=fitness, align_rmse_m=rmse, align_global=float(result.mode == "global"))
        if not np.isfinite(pose).all() or fitness <= 0.0:
            frame.fail("alignment_failed", f"ICP fitness {fitness:.3f}")
            return
        if result.mode == "global":
            result = self._confirm_global(frame, result, fitness)
            if result is None:
                return
            pose = result.pose_numpy()
            fitness, rmse = (float(v) for v in result.quality.numpy()[:2])
        if result.mode == "global" and self._jumped(frame, pose):
            return
        if result.mode == "global":
            self.reference_fitness = fitness
        elif self.reference_fitness is not None and fitness < self.config.align.lost_fitness * self.reference_fitness:
            # the template no longer matches the cloud (stick out of view, occluded, a jump): report
            # the frame rather than measure a stick that is not there; the next frame re-aligns.
            # (Not re-aligned globally in this frame: on a generated frame with the stick's points
            # taken out, the global alignment matched the rest of the cloud with a higher fitness,
            # 0.91, than the true stick's, 0.83, and its skeleton and curve looked healthy.)
            frame.fail("tracking_lost", f"ICP fitness {fitness:.3f} under {self.config.align.lost_fitness:g} x "
                                        f"{self.reference_fitness:.3f} (the fitness after the last global alignment)")
            return
        R, t = _pose_to_device(pose, torch.float32, self.device)
        src = source if source is not None else (gsrc if gsrc is not None else self.rest_surface)
        aligned = src @ R.T + t
        if D is not None and result.mode == "track":
            pose = pose @ D  # the ICP pose takes the moved source to the world
        run = self.config.run
        tracked = result.mode == "track"
        if self.config.run.refine_visible:
            from stickwarp.pipeline.refine import refine_visible

            normals = self._normals(aligned)
            if tracked and run.track_bend_mode:
                # pose and bend change together: a cantilever bend mode across the blade face is added
                # to the last frame's bend with an amplitude fitted with the pose, so a bend that grew
                # since (5-6 deg a frame on generated slap shots at 275 fps) moves the blade back into
                # the skeleton's gate instead of turning the rigid pose by 9-11 deg
                Rw = _pose_to_device(pose, torch.float64, self.device)[0]
                modes = self.bend_modes[list(run.bend_mode_axes)] @ Rw.T
                Rc, tc, inliers, amp = refine_visible(frame.data["motion_points"], aligned, normals, self.viewpoint,
                                                      radii_m=run.refine_visible_radii_m,
                                                      occluder_m=run.refine_occluder_m, modes=modes,
                                                      mode_range=run.track_bend_range,
                                                      mode_prior=math.radians(run.track_bend_prior_deg)
                                                      if run.track_bend_prior_deg else None)
                aligned = (aligned.double() + (amp[:, None, None] * modes).sum(0)).float()
            else:
                Rc, tc, inliers = refine_visible(frame.data["motion_points"], aligned, normals, self.viewpoint,
                                                 radii_m=run.refine_visible_radii_m, occluder_m=run.refine_occluder_m)
                amp = None
            correction = np.eye(4)
            # one host read for the correction, the inlier count and the amplitudes
            parts = _to_host(Rc, tc, inliers, *(() if amp is None else (torch.rad2deg(amp),)))
            correction[:3, :3], correction[:3, 3] = parts[0], parts[1]
            if amp is not None:
                for axis, a in zip(run.bend_mode_axes, parts[3]):
                    frame.quality[f"track_bend_{'xy'[axis]}_deg"] = float(a)
            pose = correction @ pose
            aligned = (aligned.double() @ Rc.T + tc).float().contiguous()
            frame.quality["refine_inliers"] = float(parts[2])
        if self.config.run.refine_pose:
            from stickwarp.pipeline.refine import refine_pose

            normals = _normals_like(aligned, self.template.surface_faces)  # a host round trip: opt-in
            Rc, tc, inliers = refine_pose(frame.data["motion_points"], aligned, normals, self.viewpoint,
                                          radii_m=self.config.run.refine_radii_m)
            correction = np.eye(4)
            correction[:3, :3], correction[:3, 3] = Rc.cpu().numpy(), tc.cpu().numpy()
            pose = correction @ pose
            aligned = (aligned.double() @ Rc.T + tc).float()
            frame.quality["refine_inliers"] = float(inliers)
        if run.align_seen_slide_m and frame.points is not None and frame.points.shape[0]:
            # the shaft is a prism and the blade a plate along it: ICP and the refinement leave a slide
            # along it loose; the free space around the blade fixes it (``run.align_seen_slide_m``)
            slide, axis = self._pose_slide(frame, aligned, pose, run.align_seen_slide_m)
            frame.quality["align_seen_slide_m"] = slide
            if slide:
                aligned = (aligned.double() + slide * axis).float().contiguous()
                pose = pose.copy()
                pose[:3, 3] += slide * pose[:3, 2]
        if result.mode == "track" and tr.pose is not None:
            # a tracked pose that turned further than the stick can in a frame is a slip (the twist
            # about the shaft is the weakly seen direction: on generated slap shots tracking flipped
            # the blade over, 176 deg, and went on "ok"): fail the frame, re-align the next. Measured
            # from the predicted pose (constant velocity) where there is one: near a slap shot's
            # impact the stick moves 9-11 cm a frame, steadily, which is no slip.
            angle, move = self._pose_change(pose, tr.pose)
            gap = max(1, frame.index - tr.index)
            frame.quality.update(track_turn_deg=angle, track_move_m=move)
            if D is not None:
                angle, move = self._pose_change(pose, tr.pose @ D)
                frame.quality.update(track_turn_from_predicted_deg=angle, track_move_from_predicted_m=move)
            run = self.config.run
            if angle > run.track_max_rotation_deg_per_frame * gap or move > run.track_max_motion_m_per_frame * gap:
                frame.fail("tracking_jump", f"tracking turned the stick {angle:.0f} deg and moved it {move * 1e3:.0f} mm "
                                            f"{'from its predicted pose ' if D is not None else ''}in {gap} frame(s)")
                return
        frame.data["pose"] = pose
        frame.data["aligned_vertices"] = aligned
        frame.data["align_mode"] = result.mode

    def _bend_search(self, frame: Frame) -> None:
        """On a tracked frame, scales the last frame's bend (vertex displacement from the straight
        template in the same pose, by ``run.bend_search_scales``) to the scale whose camera-facing
        surface has the most cloud points within the skeleton's gate, and hands that surface on as
        the aligned template. A bend growing by 5-6 deg per frame (generated slap shots at 275 fps)
        moves the blade further than the gate around the last frame's bend reaches."""
        run = self.config.run
        pose = np.asarray(frame.data["pose"])
        R, t = _pose_to_device(pose, torch.float64, self.device)
        bent = frame.data["aligned_vertices"].to(torch.float64)
        straight = self.rest_surface.to(torch.float64) @ R.T + t
        delta = bent - straight
        p = frame.data["motion_points"].to(torch.float64)
        gate = self.config.skeleton.prune.recentre_radius_m
        near = torch.cdist(p, bent).min(dim=1).values < 0.15
        p = p[near]
        if p.shape[0] < 10:
            return
        best, best_count, counts = None, -1.0, []
        for a in run.bend_search_scales:
            v = straight + a * delta
            n = self._normals(v)
            facing = ((self.viewpoint - v) * n).sum(-1) > 0
            d = torch.cdist(p, v[facing]).min(dim=1).values
            count = float((d < gate).sum())
            counts.append(count)
            if count > best_count:
                best, best_count = a, count
        frame.quality["bend_scale"] = float(best)
        if best != 1.0:
            frame.data["aligned_vertices"] = (straight + best * delta).float().contiguous()

    def _skeleton_points(self, frame: Frame) -> torch.Tensor:
        """The motion-pruned points the skeleton sees (N, 3), same order: those whose nearest vertex
        of the aligned template lies in the top hand's region (rest z under
        ``run.skeleton_butt_exclude_m``) are moved out of every gate's reach. The top glove wraps the
        butt: on generated slap shots its points passed the gate at the bend's rise and put the
        curve's first 15 cm 35-45 mm off the shaft, tilting its start toward the bend (read 5-6 deg
        low with the rest of the curve within 2-7 mm). The curve's start is then the butt anchor's
        (the pose), and curvature is zero above the top hand in the bend model anyway."""
        points = frame.data["motion_points"]
        cut = self.config.run.skeleton_butt_exclude_m
        if cut is None or points.shape[0] == 0:
            return points
        v = frame.data["aligned_vertices"].to(torch.float64)
        butt = self._butt_region
        p = points.to(torch.float64)
        near_butt = torch.cdist(p, v[butt]).min(dim=1).values
        cand = near_butt < 0.05
        if not bool(cand.any()):
            return points
        rest = torch.cdist(p[cand], v[~butt]).min(dim=1).values
        drop = torch.zeros_like(cand)
        drop[cand] = near_butt[cand] < rest
        frame.quality["skeleton_butt_dropped"] = float(drop.sum())
        far = torch.full_like(points, 1.0e3)
        return torch.where(drop[:, None], far, points).contiguous()

    def _skeleton(self, frame: Frame) -> None:
        if self.config.run.bend_search_scales and frame.data.get("align_mode") == "track":
            self._bend_search(frame)
        first = self.skeleton_wide if self.skeleton_wide is not None and frame.data.get("align_mode") == "track" else self.skeleton
        frame.data["skeleton_points"] = self._skeleton_points(frame)
        skeleton = first.run(frame.data["skeleton_points"], frame.data["aligned_vertices"])
        frame.data["skeleton"] = skeleton
        n = frame.data["motion_points"].shape[0]  # views of the stage's buffers (diagnostics)
        frame.data["prune_keep"] = first.pruned.keep[:n]
        frame.data["skeleton_input"] = wp.to_torch(first.pruner.skeleton_input)[:n]

    def _curve(self, frame: Frame) -> None:
        curve = self.curve.run(frame.data["skeleton"])
        # in-frame bend passes: the template bent along this fit gates and re-centres the skeleton's
        # points again (a bend that grew since the last frame moves the blade by centimetres, further
        # than the skeleton's gate around the last frame's bent template reaches)
        frame.data["aligned_icp"] = frame.data["aligned_vertices"]  # the alignment's, before the passes
        for _ in range(self.config.run.bend_passes):
            R = _pose_to_device(frame.data["pose"], torch.float64, self.device)[0]
            bent = self.skin(curve, R)
            frame.data["aligned_vertices"] = bent
            frame.data["skeleton"] = self.skeleton.run(frame.data["skeleton_points"], bent)
            n = frame.data["motion_points"].shape[0]
            frame.data["prune_keep"] = self.skeleton.pruned.keep[:n]
            frame.data["skeleton_input"] = wp.to_torch(self.skeleton.pruner.skeleton_input)[:n]
            curve = self.curve.run(frame.data["skeleton"])
        if self.config.run.bend_passes > 0 and self.config.run.refine_bent:
            # the pose again, now with this frame's bend: the rigid alignment of the last frame's
            # bend to a bend that changed by several degrees turns the template by a few degrees
            from stickwarp.pipeline.refine import refine_visible

            run = self.config.run
            R = _pose_to_device(frame.data["pose"], torch.float64, self.device)[0]
            bent = self.skin(curve, R)
            Rc, tc, _ = refine_visible(frame.data["motion_points"], bent, self._normals(bent), self.viewpoint,
                                       radii_m=run.refine_bent_radii_m, occluder_m=run.refine_occluder_m)
            correction = np.eye(4)
            correction[:3, :3], correction[:3, 3] = _to_host(Rc, tc)
            frame.data["pose"] = correction @ np.asarray(frame.data["pose"])
            bent = (bent.double() @ Rc.T + tc).float().contiguous()
            frame.data["aligned_vertices"] = bent
            frame.data["skeleton"] = self.skeleton.run(frame.data["skeleton_points"], bent)
            n = frame.data["motion_points"].shape[0]
            frame.data["prune_keep"] = self.skeleton.pruned.keep[:n]
            frame.data["skeleton_input"] = wp.to_torch(self.skeleton.pruner.skeleton_input)[:n]
            curve = self.curve.run(frame.data["skeleton"])
        quality = {**self.skeleton.quality(), **self.curve.quality()}
        frame.quality.update(_read_figures(quality))
        if frame.quality.get("curve_ok", 1.0) < 0.5:
            frame.fail("curve_failed", "too few skeleton points along the shaft to fit the bend curve")
            return
        frame.data["curve_points"] = curve.points(self.curve_u * curve.s_range[1])
        if self.config.run.surface_fit and self.config.bendfit.mode != "thesis":  # thesis: its quadratic alone
            try:
                self._surface_fit(frame, curve)
            except Exception as exc:  # the curve's result stands: the frame is still measured, and said so
                frame.data["curve_points"] = curve.points(self.curve_u * curve.s_range[1])
                frame.quality.update(surface_fit_used=0.0, surface_fit_error=1.0)
                if not self._surface_fit_warned:
                    import warnings

                    warnings.warn(f"surface fit failed ({type(exc).__name__}: {exc}); frames fall back to the bend "
                                  f"curve (quality 'surface_fit_error'); run.surface_fit = false turns it off",
                                  RuntimeWarning, stacklevel=2)
                    self._surface_fit_warned = True

    def _surface_fit(self, frame: Frame, curve: Any) -> None:
        """Pose and bend fitted to the cloud through the template's surface (``run.surface_fit``),
        started from the curve's plane-section skin; the FEM then follows its centreline."""
        from stickwarp.bendfit import surface as S

        run = self.config.run
        pose = np.asarray(frame.data["pose"], dtype=np.float64)
        R0, t0 = _pose_to_device(pose, torch.float64, self.device)
        skin = self.skin(curve, R0).double()
        rest = self._rest_surface64
        rest_sub = self._rest_sub64  # the skin is smooth: a few hundred vertices fix its parameters
        R, t, b = S.fit_to_vertices(rest_sub, skin[self._surface_subsample], R0, t0, length_m=self.shaft_length,
                                    bottom_knot_candidates_m=(0.40, 0.50, 0.60, 0.70, 0.80),
                                    use_kernels=run.surface_fit_kernels)
        passes = len(run.surface_fit_radii_m)
        k = min(max(run.surface_fit_raycast_passes, 0), passes)
        points = frame.data["motion_points"]
        s = self._surface_s
        if run.surface_fit_hand_zones and points.shape[0]:
            line = S.centreline(S.SurfaceFit(R, t, b, None, None, None), s, length_m=self.shaft_length)
            keep, held = S.hand_zones(points, line, off_axis_m=tuple(run.surface_fit_hand_band_m),
                                      min_points=run.surface_fit_hand_min_points, dilate_bins=0)
            points = points[keep]
            frame.quality["surface_hand_bins"] = float(held.sum())
        scales = tuple(run.surface_fit_start_scales)
        if not scales and not run.surface_fit_start_profiles:
            scales = (1.0,)
        starts = [(R, t, b) if sc == 1.0 else S.scaled_start(rest_sub, R, t, b, sc, length_m=self.shaft_length)
                  for sc in scales]
        # the blade's load point: the prior's (None: no prior) and the loadings' starts' (the
        # config's default point when the prior is off)
        beyond = run.surface_fit_load_beyond_heel_m
        load_arc = None if beyond is None else self.shaft_length + float(beyond)
        profile_load_arc = self.shaft_length + float(RunConfig.surface_fit_load_beyond_heel_m if beyond is None
                                                     else beyond)
        surfaces = [None] * len(starts)  # the starts' posed surfaces, where known
        for Rk, tk, bk, vk in S.profile_starts(rest_sub, R, t, b, tuple(run.surface_fit_start_profiles),
                                               length_m=self.shaft_length, load_arc_m=profile_load_arc,
                                               turn_from_m=run.surface_fit_profile_turn_from_m):
            starts.append((Rk, tk, bk))
            surfaces.append(vk)
        if run.surface_fit_straight_start and points.shape[0]:
            starts.append(self._straight_start(points, R, t, b))
            surfaces.append(None)
        crop_m = 0.05
        if len(starts) > 1 and points.shape[0]:
            # one crop for every start, so that their costs count the same points
            from stickwarp.pipeline.refine import _within

            near = torch.zeros(points.shape[0], dtype=torch.bool, device=points.device)
            points64 = points.double()
            for (Rk, tk, bk), vk in zip(starts, surfaces):
                if vk is None:
                    vk = S.deform_template(rest_sub, bk, length_m=self.shaft_length, sections=False)[0] @ Rk.T + tk
                near |= _within(points64, vk, crop_m, 4096)
            points, crop_m = points[near], None
        kwargs = dict(length_m=self.shaft_length, radii_m=tuple(run.surface_fit_radii_m),
                      iterations_per_radius=run.surface_fit_iterations, crop_m=crop_m,
                      association=("nearest",) * (passes - k) + ("raycast",) * k,
                      faces=self._faces_t, second_component_scale=run.surface_fit_out_of_plane,
                      exclude_below_m=run.skeleton_butt_exclude_m
                      if run.surface_fit_exclude_below_m is None else run.surface_fit_exclude_below_m,
                      pose_rotation_sd_rad=None if run.surface_fit_pose_prior_deg is None
                      else math.radians(run.surface_fit_pose_prior_deg),
                      pose_translation_sd_m=run.surface_fit_pose_prior_m, load_arc_m=load_arc,
                      load_curvature_sd_per_m=run.surface_fit_load_curvature_sd_per_m,
                      miss_from_m=None if run.surface_fit_miss_from_heel_m is None
                      else self.shaft_length + float(run.surface_fit_miss_from_heel_m),
                      miss_vertices=self._miss_vertices(),
                      use_kernels=run.surface_fit_kernels)
        # the fit's inputs, by reference (no copies), for replays of other fit settings on the
        # same frames (perf/benchmarks/pipeline.py replay)
        frame.data["surface_fit_inputs"] = {"points": points, "rest": rest, "rest_normals": self._rest_normals,
                                            "starts": starts, "viewpoint": self.viewpoint, "kwargs": kwargs,
                                            "profile_load_arc_m": profile_load_arc}
        fits = [S.fit_surface_bend(points, rest, self._rest_normals, Rk, tk, bk, self.viewpoint, **kwargs)
                for Rk, tk, bk in starts]
        frame.data["surface_fits"] = fits  # every start's result, by reference (for on_frame's analyses)
        if len(fits) > 1:
            costs = torch.stack([f.cost for f in fits])
            weight = run.surface_fit_seen_through_weight
            if weight and frame.points is not None and frame.points.shape[0]:
                # the points seen through each fit's surface: free space it claims (the robust cost
                # counts the points on a surface only, and a wrong bend onto the gloves scores as well)
                surfaces = [f.vertices for f in fits]
                counter = self._seen_through()
                seen = counter.count_cloud(frame.points, surfaces, self.viewpoint,
                                           margin_m=run.surface_fit_seen_through_margin_m)
                costs = costs + weight * seen.to(costs.dtype)
                frame.data["surface_seen_through"] = seen
            costs = torch.where(torch.isfinite(costs), costs, torch.full_like(costs, float("inf")))
            motion = frame.data["motion_points"]
            if run.surface_fit_glove_weight_per_mm and motion.shape[0]:
                # the fits explain the seen shaft alike (their costs a few points apart) and differ
                # under the top glove: the axis through the glove's middle is favoured
                spread, count = S.glove_spread(motion, fits, length_m=self.shaft_length,
                                               zone_m=tuple(run.surface_fit_glove_zone_m),
                                               band_m=tuple(run.surface_fit_glove_band_m))
                spread = spread.to(costs.dtype)
                by_glove = (count >= run.surface_fit_glove_min_points).all() & torch.isfinite(spread).all()
                glove_cost = (1e3 * run.surface_fit_glove_weight_per_mm) * spread
                best_t = torch.argmin(costs + torch.where(by_glove, glove_cost, torch.zeros_like(glove_cost)))
                best, glove, chosen = _to_host(torch.stack([best_t.to(costs.dtype), by_glove.to(costs.dtype),
                                                            spread[best_t]]))[0].tolist()
                best = int(best)
                frame.quality.update(surface_pick_glove=glove, surface_glove_spread_mm=chosen * 1e3)
                frame.data["surface_glove_spread"] = spread
            else:
                best = int(torch.argmin(costs))  # one small host sync per frame
            frame.quality["surface_start"] = float(best)  # index into scales, then profiles
        else:
            best = 0
        fit = fits[best]
        if run.surface_fit_seen_slide_m and points.shape[0] and frame.points is not None:
            fit = self._seen_slide(frame, fit, points, kwargs)
        if run.surface_fit_slides_m and points.shape[0]:
            # the tracking slid the stick along its shaft past the fit's reach on some frames
            slid, slide = S.slide_search(points, rest, self._rest_normals, fit, self.viewpoint,
                                         slides_m=tuple(run.surface_fit_slides_m),
                                         probe_iterations=run.surface_fit_slide_iterations,
                                         max_turn_deg=run.surface_fit_slide_max_turn_deg, **kwargs)
            frame.quality["surface_slide_m"] = slide
            if slid is not fit:
                fits.append(slid)
                fit = slid
        # the turn from the fit's own start: a loading's start is posed over the curve's surface, and
        # its butt section is already turned from the curve's by the bend it moved (measured against
        # the curve's, 8-22 deg on loaded generated frames, and the curve's result stood: 13 deg off)
        line = S.centreline(fit, s, length_m=self.shaft_length).float()
        # how far the curve's samples lie from the fit's centreline (nearest point: the two are
        # parametrised over different lengths)
        shift = torch.cdist(frame.data["curve_points"].float(), line).min(dim=1).values.max()
        inliers, rms, Rf, tf, Rs, shift = _to_host(fit.inliers, fit.residual_rms_m, fit.rotation, fit.translation,
                                                   starts[best][0], shift)
        inliers, rms, shift = float(inliers), float(rms), float(shift)
        fitted, start = np.eye(4), np.eye(4)
        fitted[:3, :3], fitted[:3, 3], start[:3, :3] = Rf, tf, Rs
        turn, _ = self._pose_change(fitted, start)
        frame.quality.update(surface_inliers=inliers, surface_rms_m=rms, surface_turn_deg=turn, surface_shift_m=shift)
        # too little of the surface seen, a fit that turned the stick away from its start's pose
        # (generated wrist shots: 40-50 deg about the shaft, and the next frame's tracking jumped), or
        # one whose centreline left the curve's (wrist three-point seed 4 frame 27: 80 inliers on
        # another surface, the stick 25 cm off, A-C read 138 deg and the frame stayed ok): the
        # curve's result stands
        max_shift = run.surface_fit_max_shift_m
        if (inliers < 50 or not math.isfinite(rms) or turn > run.surface_fit_max_turn_deg
                or not math.isfinite(shift) or (max_shift is not None and shift > max_shift)):
            frame.quality["surface_fit_used"] = 0.0
            return
        frame.data["curve_points"] = line
        if run.surface_fit_pose:
            frame.data["pose"] = fitted
        elif run.surface_fit_roll:
            # the fit's turn about the shaft only: its roll scatters half as much as the alignment's
            # (generated slap seed 0: sd 0.67 against 1.51 deg), and the FEM, which follows the
            # centreline, takes its roll from the pose
            twist = _roll_between(pose, fitted)
            frame.data["pose"] = _turned_about_shaft(pose, twist)
            frame.quality["surface_roll_deg"] = math.degrees(twist)
        frame.data["aligned_vertices"] = fit.vertices.float()
        frame.quality["surface_fit_used"] = 1.0

    def _seen_through(self):
        """The surface fit's :class:`~stickwarp.bendfit.visibility.SeenThrough`, built on first use."""
        if self._seen is None:
            from stickwarp.bendfit.visibility import SeenThrough

            self._seen = SeenThrough(self._faces_t, self.rest_surface.shape[0], self.rest_surface.device)
        return self._seen

    def _seen_slide(self, frame: Frame, fit: Any, points: torch.Tensor, kwargs: dict) -> Any:
        """The fit slid along its butt's axis to where the fewest of the frame's points are seen
        through it (``run.surface_fit_seen_slide_m``), refitted from there, and kept where its robust
        cost plus ``surface_fit_seen_through_weight`` times its seen-through count is lower.

        The shaft is a prism and the blade a plate along it: a slide changes none of their pairs, and
        the tracking slides the stick by 15 mm (median) on a fifth of the generated frames. Slid onto
        the floor or the body behind it, the surface covers points the camera saw; on generated slap
        seed 1 the count's minimum over 5 mm steps lay within 10 mm of the true slide on 27 of 30
        frames (slides of -43 to +10 mm), and found every large one."""
        from stickwarp.bendfit import surface as S

        run = self.config.run
        axis = fit.rotation[:, 2]
        counter = self._seen_through()
        margin = run.surface_fit_seen_through_margin_m
        slide, _, seen = self._best_slide(frame, fit.vertices, axis, run.surface_fit_seen_slide_m)
        frame.quality["surface_seen_through"] = float(seen[0])
        if slide == 0.0:
            return fit
        if not run.surface_fit_seen_slide_refit:
            # the fit moved as it is: its bend, and so the angles, unchanged
            moved = dataclasses.replace(fit, translation=fit.translation + slide * axis, vertices=fit.vertices + slide * axis)
            frame.quality["surface_seen_slide_m"] = slide
            frame.quality["surface_seen_through"] = float(seen.min())
            frame.data["surface_fits"].append(moved)
            return moved
        refit = S.fit_surface_bend(points, self._rest_surface64, self._rest_normals, fit.rotation,
                                   fit.translation + slide * axis, fit.bend, self.viewpoint, **kwargs)
        after = counter.count_cloud(frame.points, [refit.vertices], self.viewpoint, margin_m=margin)[0]
        weight = float(run.surface_fit_seen_through_weight or 1.0)
        cos_turn = ((torch.trace(refit.rotation.T @ fit.rotation) - 1.0) / 2.0).clamp(-1.0, 1.0)
        better = bool(torch.isfinite(refit.cost) & (refit.cost + weight * after < fit.cost + weight * seen[0])
                      & (cos_turn >= math.cos(math.radians(run.surface_fit_slide_max_turn_deg))))
        frame.quality["surface_seen_slide_m"] = slide if better else 0.0
        if not better:
            return fit
        frame.quality["surface_seen_through"] = float(after)
        frame.data["surface_fits"].append(refit)
        return refit

    def _straight_start(self, points: torch.Tensor, R: torch.Tensor, t: torch.Tensor, b: torch.Tensor):
        """A start for the surface fit with no bend and a pose of its own: the straight template
        overlaid on the given start (Kabsch), then fitted rigidly to the cloud (:func:`refine_visible`).
        The tracking carries a frame's pose and bend into the next one together, and where the pose
        tilted and the bend made up for it, every start posed over that bend inherits the tilt."""
        from stickwarp.bendfit import surface as S
        from stickwarp.pipeline.refine import refine_visible

        run = self.config.run
        Rs, ts, bs = S.scaled_start(self._rest_sub64, R, t, b, 0.0, length_m=self.shaft_length)
        straight = self._rest_surface64 @ Rs.T + ts
        Rc, tc, _ = refine_visible(points, straight.float(), self._rest_normals.double() @ Rs.T, self.viewpoint,
                                   radii_m=run.refine_visible_radii_m, occluder_m=run.refine_occluder_m)
        Rc, tc = Rc.to(Rs.dtype), tc.to(ts.dtype)
        return Rc @ Rs, Rc @ ts + tc, bs

    def _miss_vertices(self) -> torch.Tensor | None:
        """(V,) bool: the blade's vertices whose faces pair the points past the outline in the surface
        fit (``run.surface_fit_miss_from_heel_m`` on and ``run.surface_fit_miss_bottom_margin_m`` set):
        from the heel on, and at least the margin (rest z) above the blade's bottom edge at the same
        rest x (1 cm columns): the floor's points lie past the bottom edge. Computed once."""
        run = self.config.run
        if run.surface_fit_miss_from_heel_m is None or run.surface_fit_miss_bottom_margin_m is None:
            return None
        if self._miss_mask is None:
            rest = self._rest_surface64
            x, z = rest[:, 0], rest[:, 2]
            blade = z >= self.shaft_length + float(run.surface_fit_miss_from_heel_m)
            col = torch.floor(x / 0.01).long()
            col = col - col.min()
            bottom = torch.full((int(col.max()) + 1,), -float("inf"), dtype=z.dtype, device=z.device)
            bottom = bottom.scatter_reduce(0, col[blade], z[blade], reduce="amax")
            self._miss_mask = blade & (bottom[col] - z >= float(run.surface_fit_miss_bottom_margin_m))
        return self._miss_mask

    def _fem(self, frame: Frame) -> None:
        tr = self.tracking
        pose = frame.data["pose"]
        if tr.pose is None:
            self.bender.reset(pose[:3, :3], pose[:3, 3])
        else:
            delta = pose @ np.linalg.inv(tr.pose)
            self.bender.move_rigidly(delta[:3, :3], delta[:3, 3])
        surface = wp.to_torch(self.bender.bend(frame.data["curve_points"]))
        nodes = wp.to_torch(self.bender.solver.x)
        frame.data["surface_vertices"] = surface
        frame.data["bent_nodes"] = nodes
        R, t = _pose_to_device(pose, torch.float32, self.device)
        consecutive = tr.pose is not None and tr.index == frame.index - 1
        tr.prev_pose = tr.pose if consecutive else None
        tr.prev_bent_template_frame = tr.bent_template_frame if consecutive else None
        bent = ((surface.float() - t) @ R).contiguous()
        if self.config.run.track_butt_based and self.config.run.pose_butt_section_m:
            pose, bent = self._butt_based(pose, bent)
            self.bender.set_pose_rotation(pose[:3, :3])  # its twist constraints' roll: the based pose's
            frame.data["pose"] = pose
        tr.bent_template_frame = bent
        tr.pose = pose
        tr.index = frame.index

    def _butt_based(self, pose: np.ndarray, bent: torch.Tensor) -> tuple[np.ndarray, torch.Tensor]:
        """The pose and the bent surface (template frame) re-based onto the bent surface's butt
        section (``run.pose_butt_section_m``): ``pose G`` and ``G^-1 bent``, ``G`` the rigid motion
        (Kabsch) of the rest surface's butt section onto the bent one's. The world surface is the
        same; what changes is the split between pose and bend. Tracking aligns the last bent
        surface rigidly, so a rigid part of the bend passes into the pose and back unchecked: on
        generated shots the butt section had turned 25-48 deg from the rest's in the template frame
        by the end of a shot, and the pose's axis with it."""
        G = _rigid_onto((self._rest_surface64[self._butt_section], bent[self._butt_section]))[0]  # rest -> bent
        Gr, Gt = _pose_to_device(G, torch.float64, bent.device)
        return np.asarray(pose, dtype=np.float64) @ G, ((bent.double() - Gt) @ Gr).float().contiguous()

    def _measure(self, frame: Frame) -> None:
        from stickwarp.measure import bend_angles_deg

        nodes = frame.data["bent_nodes"].to(torch.float64)
        points = (self.marker_bary[..., None] * nodes[self.marker_nodes]).sum(dim=1).reshape(-1, 3, 3)
        deformed = {n: points[i] for i, n in enumerate(self.marker_names)}
        rest = {n: torch.as_tensor(self.rest_markers[i], device=self.device) for i, n in enumerate(self.marker_names)}
        angles = bend_angles_deg(deformed, rest, self.pairs)
        values = torch.stack(list(angles.values())).cpu().numpy()
        frame.data["markers"] = points
        if not np.isfinite(values).all():  # never a wrong number silently
            frame.fail("measure_failed", f"non-finite bend angles {values.tolist()} (degenerate marker frames)")
            return
        frame.data["angles_deg"] = dict(zip(angles, (float(v) for v in values)))
        self.last_ok = (frame.index, np.asarray(frame.data["pose"], dtype=np.float64))
        self.last_good_bent = (frame.index, self.tracking.bent_template_frame)
        self._last_track = dataclasses.replace(self.tracking)  # what a re-acquisition tracks from
        run = self.config.run
        fits = frame.data.get("surface_fits") if frame.quality.get("surface_fit_used") == 1.0 else None
        pairs = []  # the rigid fits the written results need, read to the host together
        if run.output_fit_roll and fits:
            fit = fits[int(frame.quality.get("surface_start", 0.0))]
            pairs.append((frame.data["surface_vertices"], fit.vertices))
        based = bool(run.pose_butt_section_m) and not run.track_butt_based
        if based:
            # the butt's frame of the written surface in the template frame: the output's rigid
            # moves below move the pose and the surface alike, so it holds after them too
            pairs.append((self._rest_surface64[self._butt_section],
                          self.tracking.bent_template_frame[self._butt_section]))
        moves = _rigid_onto(*pairs) if pairs else []
        if run.output_fit_roll and fits:
            self._output_roll(frame, moves[0])
        if run.output_seen_slide_m and frame.points is not None and frame.points.shape[0]:
            self._output_slide(frame)
        if based:  # the written pose: the butt's frame of the written surface (the tracking keeps its own)
            frame.data["pose"] = np.asarray(frame.data["pose"], dtype=np.float64) @ moves[-1]

    def _output_roll(self, frame: Frame, move: np.ndarray) -> None:
        """The frame's results (surface, markers, curve, pose) moved rigidly by ``move`` (4, 4), the
        least-squares motion of the written surface onto the chosen surface fit's
        (``run.output_fit_roll``). The FEM follows the fit's centreline but takes its roll from the
        tracked pose (its twist constraints); the fit's own roll scatters less than half as much
        about the truth (generated slap seed 0: RMS 0.75 against 1.70 deg). Before the output slide,
        after the tracking took its state: the next frames and the angles are as without it."""
        pose = np.asarray(frame.data["pose"], dtype=np.float64)
        turn = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(move[:3, :3]) - 1.0) / 2.0))))
        if turn > self.config.run.output_fit_roll_max_deg:
            # the fit and the FEM disagree by more than a roll's scatter: the fit is the suspect one
            frame.quality["output_fit_roll_skipped_deg"] = turn
            return
        frame.quality["output_fit_roll_deg"] = math.degrees(_roll_between(pose, move @ pose))
        R, t = _pose_to_device(move, torch.float64, self.device)
        for key in ("surface_vertices", "markers", "curve_points"):
            x = frame.data[key]
            frame.data[key] = (x.double() @ R.T + t).to(x.dtype)
        frame.data["pose"] = move @ pose

    def _pose_slide(self, frame: Frame, surface: torch.Tensor, pose: np.ndarray, reach_m: float
                    ) -> tuple[float, torch.Tensor]:
        """``(slide, axis)``: :meth:`_best_slide` along ``pose``'s shaft axis (its rotation's z; a
        float64 tensor on the surface's device)."""
        axis = torch.as_tensor(pose[:3, 2], dtype=torch.float64, device=surface.device)
        return self._best_slide(frame, surface, axis, reach_m)[0], axis

    def _best_slide(self, frame: Frame, surface: torch.Tensor, axis: torch.Tensor, reach_m: float):
        """:meth:`SeenThrough.best_slide` of a posed surface along ``axis`` on the frame's whole cloud,
        up to ``reach_m`` each way (metres), with the run's step, margin and least drop."""
        run = self.config.run
        return self._seen_through().best_slide(
            frame.points, surface.double(), axis, self.viewpoint, reach_m=reach_m,
            step_m=run.surface_fit_seen_slide_step_m, margin_m=run.surface_fit_seen_through_margin_m,
            min_drop=run.surface_fit_seen_slide_min_drop)

    def _output_slide(self, frame: Frame) -> None:
        """The frame's results (surface, pose, markers, curve) moved along the shaft to where the
        fewest cloud points are seen through the surface (``run.output_seen_slide_m``), after the
        tracking state was taken from them: the next frames track as without it, and a rigid move
        changes no angle. The tracking's slides along the shaft are a fifth of the generated frames'
        vertex error; moving the tracking itself with them moved the angles of the frames after
        (perf/results/2026-12-23-cpu-pipeline-accuracy-seen.md)."""
        pose = np.asarray(frame.data["pose"], dtype=np.float64)
        surface = frame.data["surface_vertices"]
        if self.config.run.output_slide_axis == "shaft":
            axis = self._shaft_axis(frame.data["curve_points"]).to(surface.device)
            slide = self._best_slide(frame, surface, axis, self.config.run.output_seen_slide_m)[0]
            axis_host = _to_host(axis)[0] if slide else None
        else:
            slide, axis = self._pose_slide(frame, surface, pose, self.config.run.output_seen_slide_m)
            axis_host = pose[:3, 2]
        frame.quality["output_seen_slide_m"] = slide
        if not slide:
            return
        shift = slide * axis
        # new tensors: the originals are views of the stages' buffers (the FEM's, the tracking's)
        frame.data["surface_vertices"] = (surface.double() + shift).to(surface.dtype)
        frame.data["markers"] = frame.data["markers"] + shift.to(frame.data["markers"].dtype)
        curve = frame.data["curve_points"]
        frame.data["curve_points"] = (curve.double() + shift).to(curve.dtype)
        moved = pose.copy()
        moved[:3, 3] += slide * axis_host
        frame.data["pose"] = moved

    @staticmethod
    def _shaft_axis(curve: torch.Tensor) -> torch.Tensor:
        """(3,) float64 unit direction a bent shaft slides along most freely: the principal axis of
        its centreline's tangents ``curve`` (S, 3), i.e. the direction ``a`` that moves the shaft
        least across itself (the smallest sum of ``|a x t(s)|^2``), oriented from the butt."""
        c = curve.double()
        t = torch.diff(c, dim=0)
        t = t / t.norm(dim=1, keepdim=True).clamp_min(1e-12)
        _, vecs = torch.linalg.eigh(t.T @ t)
        a = vecs[:, -1]
        return a if float(a @ (c[-1] - c[0])) >= 0.0 else -a

    def _confirm_global(self, frame: Frame, result: Any, fitness: float) -> Any:
        """Accepts a global alignment only if it matches well (``run.global_min_fitness``) and
        alignments with other RANSAC seeds land on the same pose (``run.global_confirm_seeds``);
        returns the last of them (the align stage tracks from it), or ``None`` with the frame failed.

        On generated wrist shots the first frame's global alignment turned the blade over (173 deg
        about the shaft, fitness 0.49) and different seeds gave different wrong poses; the correct
        ones agreed across seeds, with fitness 0.83-0.87."""
        run = self.config.run
        if fitness < run.global_min_fitness:
            frame.fail("alignment_unsure", f"global alignment fitness {fitness:.3f} under {run.global_min_fitness:g}")
            return None
        pose = result.pose_numpy()
        for k in range(run.global_confirm_seeds):
            other = self._global_seed(frame, k)
            other_pose = other.pose_numpy()
            angle, move = self._pose_change(other_pose, pose)
            frame.quality.update(align_confirm_deg=angle, align_confirm_m=move)
            if angle > run.global_agree_deg or move > run.global_agree_m:
                seen = [(pose, fitness), (other_pose, float(other.quality.numpy()[0]))]
                return self._tiebreak_global(frame, seen, k + 1, f"global alignments with two RANSAC seeds differ by "
                                                                 f"{angle:.1f} deg and {move * 1e3:.0f} mm")
            result = other
        return result

    def _global_seed(self, frame: Frame, k: int) -> Any:
        """The frame's global alignment again with its ``k + 1``-th other RANSAC seed."""
        self.align.lose()
        return self.align(frame.data["motion_points"], source=None,
                          seed=self.config.align.seed + frame.index + 7919 * (k + 1),
                          **self._global_kwargs(frame.data.get("global_source")))

    def _tiebreak_global(self, frame: Frame, seen: list, next_seed: int, detail: str) -> Any:
        """After two seeds disagree, up to ``run.global_tiebreak_seeds`` more: the first that lands on
        the pose of an earlier seed (one that reached ``run.global_min_fitness``) is accepted, since
        wrong poses scatter from seed to seed and correct ones agree; else the frame is ambiguous.
        Generated shots failed their first frame this way on 5 of 20 (slap and wrist, 10 seeds); 4 of
        them are settled by a third seed."""
        run = self.config.run
        for k in range(next_seed, next_seed + run.global_tiebreak_seeds):
            other = self._global_seed(frame, k)
            other_pose = other.pose_numpy()
            for p, f in seen:
                angle, move = self._pose_change(other_pose, p)
                if angle <= run.global_agree_deg and move <= run.global_agree_m and f >= run.global_min_fitness:
                    frame.quality["align_tiebreak_seeds"] = float(k + 1 - next_seed)
                    return other  # the align stage tracks on from its last call: this one
            seen.append((other_pose, float(other.quality.numpy()[0])))
        more = f", and {run.global_tiebreak_seeds} more agree with neither" if run.global_tiebreak_seeds else ""
        frame.fail("alignment_ambiguous", detail + more)
        return None

    def _bend_modes(self, surface: np.ndarray, top_m: float, load_beyond_m: float) -> np.ndarray:
        """Two linearised bend modes of the rest template, (2, V, 3) template-frame metres per radian
        of tangent angle at the heel: the shaft bent toward +x and toward +y as a cantilever clamped
        at ``top_m`` from the butt with the load ``load_beyond_m`` past the heel (curvature falling
        linearly to the load: the bendfit's model between the hands and the blade). A vertex at
        arc length ``s = min(z, L)`` with section offset ``o = (x, y, z - s)`` moves by
        ``w(s) e + phi(s) (e_z x e) x o`` (deflection ``w``, tangent angle ``phi``)."""
        L = self.shaft_length
        v = np.asarray(surface, np.float64)
        s = np.clip(v[:, 2], 0.0, L)
        off = np.stack([v[:, 0], v[:, 1], v[:, 2] - s], -1)
        a, q = top_m, L + load_beyond_m
        u = np.clip(s, a, None)
        # phi(s) = int_a^s (q - x) dx, w(s) = int_a^s phi, both zero above the clamp
        phi = q * (u - a) - (u * u - a * a) / 2.0
        w = q * (u - a) ** 2 / 2.0 - (u ** 3 - a ** 3) / 6.0 + a * a * (u - a) / 2.0
        uL = L
        phi_L = q * (uL - a) - (uL * uL - a * a) / 2.0
        modes = []
        for e in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
            axis = np.cross([0.0, 0.0, 1.0], e)
            modes.append((w[:, None] * e + phi[:, None] * np.cross(axis, off)) / phi_L)
        return np.stack(modes)

    def _recovery_family(self, frame: Frame) -> list:
        """After a loss, the templates the global step tries: the last measured frame's bend (its
        displacement from the rest template, template frame) scaled by each of
        ``run.recover_scales`` (0: the rest template, given as ``None``), when that frame is at most
        ``run.recover_window_frames`` old; else ``[]`` (the rest template alone). The rest template
        does not fit a stick bent by 10-20 deg: generated slap shots failed 4-10 frames per shot as
        ``alignment_unsure`` / ``alignment_ambiguous`` after a loss at the bend's rise."""
        good = self.last_good_bent
        run = self.config.run
        if good is None or run.recover_window_frames <= 0 or frame.index - good[0] > run.recover_window_frames:
            return []
        delta = good[1] - self.rest_surface
        return [None if a == 0.0 else (self.rest_surface + a * delta).contiguous() for a in run.recover_scales]

    def _global_kwargs(self, gsrc: torch.Tensor | None) -> dict:
        if gsrc is None:
            return {}
        # the same recovery template again (the confirming seeds): its normals once
        if self._normals_cache is None or self._normals_cache[0] is not gsrc:
            self._normals_cache = (gsrc, self._normals(gsrc).float().contiguous())
        return {"global_source": gsrc, "global_normals": self._normals_cache[1]}

    @staticmethod
    def _frame_motion(tr: _Tracking) -> np.ndarray:
        """The template-frame rigid motion of the last frame, ``P2^-1 P1`` (4, 4): the constant
        velocity the predictions use. (The mean motion over two frames lagged at the impact: on
        the 20 generated shots slap frames ok fell 96 -> 92 %.)"""
        return np.linalg.inv(tr.prev_pose) @ tr.pose

    def _without_twist(self, D: np.ndarray) -> np.ndarray:
        """The template-frame motion ``D`` (4, 4) without its turn about the shaft (+z), the
        template's centroid moving as before (swing-twist split of the rotation)."""
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(D[:3, :3]).as_quat()
        norm = math.hypot(w, z)
        if norm < 1e-12:
            return D
        twist = Rotation.from_quat([0.0, 0.0, z / norm, w / norm])
        swing = (Rotation.from_quat([x, y, z, w]) * twist.inv()).as_matrix()
        out = np.eye(4)
        c = self.rest_centroid
        out[:3, :3] = swing
        out[:3, 3] = D[:3, :3] @ c + D[:3, 3] - swing @ c
        return out

    def _pose_change(self, pose: np.ndarray, ref: np.ndarray) -> tuple[float, float]:
        """(rotation in degrees, move of the template's centroid in metres) from ``ref`` to ``pose``."""
        dR = pose[:3, :3] @ ref[:3, :3].T
        angle = float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0))))
        move = float(np.linalg.norm((pose[:3, :3] - ref[:3, :3]) @ self.rest_centroid + pose[:3, 3] - ref[:3, 3]))
        return angle, move

    def _jumped(self, frame: Frame, pose: np.ndarray) -> bool:
        """A global re-alignment that moves the stick further from its last measured pose than it
        can move in the frames between fails the frame (``alignment_jump``): on generated shots a
        re-alignment after a loss sometimes lands on the body or a glove 1 m away, and tracking
        then follows that (every later frame "ok", with the wrong angles)."""
        last = self.last_ok
        run = self.config.run
        if last is None or frame.index - last[0] > run.jump_window_frames:
            return False
        gap = max(1, frame.index - last[0])
        angle, move = self._pose_change(pose, last[1])
        frame.quality.update(align_jump_deg=angle, align_jump_m=move)
        track = self._last_track
        if track is not None and track.index == last[0] and track.prev_pose is not None:
            # or from the pose the last velocity predicts: near a slap shot's impact the stick
            # moves 10-15 cm a frame, and a correct re-alignment 3 frames on is 0.45 m away
            predicted = track.pose @ np.linalg.matrix_power(self._frame_motion(track), gap)
            p_angle, p_move = self._pose_change(pose, predicted)
            frame.quality.update(align_jump_from_predicted_deg=p_angle, align_jump_from_predicted_m=p_move)
            if p_move < move:
                angle, move = p_angle, p_move
        if angle > run.max_rotation_deg_per_frame * gap or move > run.max_motion_m_per_frame * gap:
            frame.fail("alignment_jump", f"the global re-alignment moved the stick {move:.2f} m and {angle:.0f} deg from "
                                         f"frame {last[0]}'s pose, {gap} frame(s) earlier")
            return True
        return False

    def _normals(self, vertices: torch.Tensor) -> torch.Tensor:
        """Area-weighted unit vertex normals (V, 3) float64 of a posed surface, on its device."""
        from stickwarp.bendfit.surface import surface_normals

        return surface_normals(vertices.to(torch.float64), self._faces_t)

    def skin(self, curve: Any, rotation: torch.Tensor) -> torch.Tensor:
        """The rest template's surface bent along ``curve`` by plane-section kinematics, (V, 3) float32
        world metres, the butt's section ``rotation`` (3, 3) (:class:`stickwarp.pipeline.skin.PlaneSectionSkin`;
        no FEM: for the in-frame passes)."""
        if self._skin is None:  # the rest template's sampling: the same every pass and frame
            from stickwarp.pipeline.skin import PlaneSectionSkin

            self._skin = PlaneSectionSkin(self.rest_surface, self.shaft_length, samples=self._skin_samples)
        return self._skin(curve, rotation)

    # ---------------------------------------------------------------- loop hooks
    def warm_up(self) -> None:
        """Compiles (or loads) every Warp module before the timed loop."""
        wp.force_load(device=self.device)

    def lost(self, frame: Frame) -> None:
        """A frame failed: the next one starts tracking afresh (global alignment, FEM from rest)."""
        self.align.lose()
        self.curve.reset()
        self.tracking = _Tracking()

    def restore(self, arrays: Any) -> None:
        """Resumes tracking from a frame's saved results (``frames/NNNNNN.npz``)."""
        if "pose" in arrays and "surface_vertices" in arrays:
            pose = np.asarray(arrays["pose"], dtype=np.float64)
            surface = torch.as_tensor(np.asarray(arrays["surface_vertices"]), dtype=torch.float32, device=self.device)
            R, t = _pose_to_device(pose, torch.float32, self.device)
            self.tracking = _Tracking(pose=None, bent_template_frame=((surface - t) @ R).contiguous())
        self.align.lose()

    def frame_arrays(self, frame: Frame) -> dict[str, np.ndarray]:
        """What is saved of a frame: bent surface, pose, markers, skeleton samples, curve."""
        sk = frame.data["skeleton"]
        active = sk.active.bool()
        arrays = {
            "surface_vertices": frame.data["surface_vertices"].float().cpu().numpy(),
            "pose": np.asarray(frame.data["pose"], dtype=np.float64),
            "markers": frame.data["markers"].float().cpu().numpy(),
            "skeleton": sk.samples[active].float().cpu().numpy(),
            "curve": frame.data["curve_points"].float().cpu().numpy(),
        }
        if self.config.run.write_stage_data:  # what the viewer shows of the earlier stages
            arrays["motion_points"] = frame.data["motion_points"].float().cpu().numpy()
            for side in ("left", "right"):
                mask = frame.data.get(f"mask_{side}")
                if mask is not None:
                    arrays[f"mask_{side}_packed"] = np.packbits(mask.bool().cpu().numpy(), axis=-1)
                    arrays["mask_shape"] = np.asarray(mask.shape, dtype=np.int32)
        return arrays


def _rigid_onto(*pairs: tuple[torch.Tensor, torch.Tensor]) -> list[np.ndarray]:
    """(4, 4) the least-squares rigid motion of points ``a`` onto ``b`` (both (N, 3), one device;
    Kabsch in float64) for each pair ``(a, b)``. The 3x3 SVDs run on the host after one read of 15
    numbers a pair (on CUDA an SVD is a solver launch and a sync of its own)."""
    parts = []
    for a, b in pairs:
        a, b = a.double(), b.double()
        ca, cb = a.mean(0), b.mean(0)
        parts += [(a - ca).T @ (b - cb), ca, cb]
    host = _to_host(*parts)
    out = []
    for H, ca, cb in zip(host[0::3], host[1::3], host[2::3]):
        U, _, Vh = np.linalg.svd(H)
        m = np.eye(4)
        m[:3, :3] = Vh.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vh.T @ U.T))]) @ U.T
        m[:3, 3] = cb - m[:3, :3] @ ca
        out.append(m)
    return out


def _roll_between(pose: np.ndarray, other: np.ndarray) -> float:
    """The twist about ``pose``'s shaft axis (its rotation's z, world) of the rotation from ``pose``
    to ``other`` (swing-twist decomposition), radians."""
    D = np.asarray(other, np.float64)[:3, :3] @ np.asarray(pose, np.float64)[:3, :3].T
    axis = np.asarray(pose, np.float64)[:3, 2]
    w = math.sqrt(max(1.0 + D[0, 0] + D[1, 1] + D[2, 2], 0.0)) / 2.0  # the quaternion's scalar part
    v = np.array([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) / 4.0  # its vector part x w
    return 2.0 * math.atan2(float(v @ axis), w * w) if w > 1e-9 else 0.0


def pose_with_roll_of(pose: np.ndarray, other: np.ndarray) -> np.ndarray:
    """``pose`` (4, 4) turned about its shaft axis (the line through its origin along its rotation's
    z) by the twist of ``other`` about that axis: ``other``'s roll, ``pose``'s swing and origin.

    Example:
        >>> import numpy as np
        >>> c, s = np.cos(0.1), np.sin(0.1)
        >>> other = np.eye(4); other[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        >>> bool(np.allclose(pose_with_roll_of(np.eye(4), other), other))
        True
    """
    return _turned_about_shaft(pose, _roll_between(pose, other))


def _turned_about_shaft(pose: np.ndarray, theta: float) -> np.ndarray:
    """``pose`` (4, 4) turned by ``theta`` (radians) about its shaft axis (its rotation's z, through
    its origin): the origin stays."""
    out = np.array(pose, dtype=np.float64, copy=True)
    a = out[:3, 2] / max(np.linalg.norm(out[:3, 2]), 1e-12)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    out[:3, :3] = (np.eye(3) + math.sin(theta) * K + (1.0 - math.cos(theta)) * (K @ K)) @ out[:3, :3]
    return out


def _retry(frame: Frame, quality: dict) -> None:
    """Clears a failed alignment try from ``frame`` (status, pose) before the next, with ``quality``."""
    frame.quality = quality
    frame.status, frame.detail = STATUS_OK, ""
    frame.data.pop("pose", None)


def _to_host(*tensors: torch.Tensor) -> list[np.ndarray]:
    """Float64 host copies of several device tensors with one transfer (one synchronisation on a
    GPU instead of one per tensor), each in its own shape."""
    # (a float64 tensor that needs no gradient as it is: each detach or cast is a dispatch, ~20 a frame)
    flat = torch.cat([x.reshape(-1) if x.dtype == torch.float64 and not x.requires_grad
                      else x.detach().reshape(-1).to(torch.float64) for x in tensors]).cpu().numpy()
    out, k = [], 0
    for x in tensors:
        out.append(flat[k:k + x.numel()].reshape(tuple(x.shape)))
        k += x.numel()
    return out


def _normals_like(vertices: torch.Tensor, faces: np.ndarray) -> torch.Tensor:
    """Vertex normals (V, 3) of a posed (bent) surface, on its device."""
    return torch.as_tensor(vertex_normals(vertices.detach().double().cpu().numpy(), faces), device=vertices.device)


def build_pipeline(shot: Shot, template: Any, config: PipelineConfig, device: str) -> Pipeline:
    """The stages for one shot on ``device`` (everything allocated here, once)."""
    return Pipeline(shot, template, config, device)
