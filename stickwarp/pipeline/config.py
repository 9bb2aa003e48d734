"""Every stage's parameters in one file: ``stickwarp run --config FILE`` and ``OUT/config.json``.

A config file is JSON (``.json``) or TOML (``.toml``) with one table per stage, each holding any
subset of that stage's dataclass fields (nested tables for nested configs)::

    {"motion": {"flow_threshold": 0.05, "flow": {"levels": 2}}, "fem": {"outer_iterations": 4}}

Unknown stages or fields, and values of the wrong type, are errors that name the file and the
field. The resolved configuration (defaults filled in) is written beside the results.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import Any, Literal

from stickwarp.io.errors import ShotFormatError

__all__ = ["PipelineConfig", "RunConfig", "load_config", "config_to_dict", "config_from_dict"]


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """The frame loop's own settings.

    Attributes:
        template_resolution: tetrahedral resolution of the template built from the shot's surface
            (``coarse``, ``medium``, ``fine``).
        read_ahead_frames: frames decoded ahead by the reader thread.
        checkpoint_frames: bend.csv is committed every this many frames, so ``--resume`` loses
            at most that many frames of an interrupted run.
        write_meshes: write the bent template, skeleton and curve of each frame (``frames/``).
        time_stages: synchronise after every stage to time it (costs a little on CUDA).
        write_stage_data: also save each frame's motion masks (bit-packed) and motion-pruned
            points in ``frames/`` (for the viewer's recording; ~0.2 MB per frame).
        refine_visible: after the alignment, correct the pose template-to-cloud on the camera-facing
            vertices only, point-to-plane with Tukey weights, leaving out pairs whose cloud point
            lies in front of the vertex (an occluding glove or arm):
            :func:`stickwarp.pipeline.refine.refine_visible`. The align stage's ICP pairs every
            template vertex, the back and the glove-hidden ones included, with its nearest cloud
            point: from the true pose on generated slap frames it converges 16-21 mm off (12-18 mm
            toward the camera, 1.3-1.8 deg turned); with this refinement 4-6 mm.
        refine_visible_radii_m: its pairing distances and Tukey cut-offs per pass, metres.
        refine_occluder_m: a cloud point this far in front of its vertex along the ray is an occluder, m.
        refine_pose: after the alignment, refine the pose with the cloud's points onto the
            camera-facing template surface (``stickwarp.pipeline.refine``). Off: on the generated
            slap shot it does not beat the alignment while the motion-pruned cloud holds the gloves'
            and arms' points (from the true pose, 21 mm RMS with them, 2.4-6.7 mm with the stick's
            points alone).
        refine_radii_m: the refinement's Tukey cut-offs per pass, metres.
        jump_window_frames: a global re-alignment within this many frames of the last measured
            frame is checked against that frame's pose (``alignment_jump``).
        max_rotation_deg_per_frame, max_motion_m_per_frame: what the stick can turn (degrees) and
            its centroid move (metres) per frame, generously (at 275 fps a slap shot's swing turns
            it ~2 deg and moves it ~3 cm per frame).
        track_max_rotation_deg_per_frame, track_max_motion_m_per_frame: the same limits for a
            tracked frame's pose against the pose predicted at constant velocity (the last frame's
            when there is no prediction; ``tracking_jump``). At a slap shot's impact the prediction
            is 10 cm off (the blade stops on the ice), hence 0.15 m. History, against the last
            pose: the pose is the bent
            template's: while the bend grows by 5-6 deg per frame it turns 9-11 deg and its rest
            centroid moves 8-11 cm per frame (generated slap seed 0), so these limits fail the
            frames of a fast bend rise; a slip that flips the blade turns it 170-180 deg. Measured
            on slap seed 0 with ``predict_bend`` on and 20 deg / 0.2 m: the peak is read 4.6 / 3.3
            deg low (A-B / A-C; 15.9 / 24.1 with the defaults, whose peak frames fail), but the
            recoil frames after it read 6-10 deg high and stay ok (angle RMS 4.6 against 1.8 deg),
            so the defaults keep the tighter limits and no bend prediction.
        global_min_fitness: a global alignment whose ICP fitness (the template's inlier fraction)
            is lower fails the frame (``alignment_unsure``); correct first frames of generated shots
            scored 0.83-0.87, wrong ones (blade turned over) 0.49-0.65.
        global_confirm_seeds: further global alignments with other RANSAC seeds that must land
            on the same pose (``alignment_ambiguous`` otherwise); 0: off. Each costs one global
            alignment, on global frames only.
        global_tiebreak_seeds: when the confirming seed disagrees, up to this many more seeds; the
            first whose pose agrees with an earlier seed's (of fitness at least
            ``global_min_fitness``) is accepted (``align_tiebreak_seeds`` in the frame's quality),
            since wrong poses scatter from seed to seed. 0: the disagreement fails the frame.
        global_agree_deg, global_agree_m: what "the same pose" allows (rotation, centroid move).
        predict_motion: track from the pose predicted at constant velocity (the last frame's
            rigid motion once more) instead of the last pose.
        predict_bend: track with the last bent template plus its change over the last frame
            (the bend at constant rate) instead of the last bent template. Off: on the generated
            slap shot (seed 0) it brought the peak A-B angle within 0.5 deg (18.0 against 18.5),
            but A-C overshot (34.1 against 28.3) and on the wrist shot (seed 0) tracking was lost
            after the peak (17/30 frames ok against 28/30).
        predict_twist: keep the last frame's turn about the shaft in the constant-velocity motion
            (off: the shaft's twist is seen by the blade alone, and repeating its frame-to-frame
            noise made tracking flip the blade over on generated slap shots).
        bend_passes: after the bend fit, this many more passes of skeleton and fit, each with the
            template bent along the last fit (plane sections, no FEM) as the skeleton's gate and
            re-centring surface (0: the thesis's single pass around the last frame's bent template).
        refine_bent: after the bend passes, refine the pose once more (``refine_visible``) with the
            template bent along this frame's fit, then one more skeleton and fit.
        refine_bent_radii_m: that refinement's pairing distances and Tukey cut-offs, metres.
        first_gate_m: on tracked frames with bend passes, the first skeleton's gate and re-centring
            distance (``skeleton.prune.recentre_radius_m`` of a second skeleton stage), metres: wide
            enough to catch a blade the growing bend has moved away from the last frame's template;
            the passes after it use the skeleton's own. ``None``: the skeleton's own throughout.
        bend_search_scales: on tracked frames, the last frame's bend is scaled by each of these and
            the scale whose surface has the most cloud points within the skeleton's gate gates the
            skeleton (:meth:`Pipeline._bend_search`); empty: off.
        reacquire_window_frames: after a loss, while the last measured frame is at most this many
            frames old, each frame first tracks from that frame's pose (moved on at its velocity,
            ``predict_motion``) and bent template, under the usual tracking checks, and goes to the
            global step only if that fails (0: straight to the global step).
        still_crop_m, still_min_points: a frame whose motion mask keeps too few points (a stick that
            hardly moves) takes the cloud's points within ``still_crop_m`` (m) of the last tracked bent
            template instead, if there are at least ``still_min_points`` and that frame is at most
            ``reacquire_window_frames`` old (``still_crop_m = None``: the frame fails
            ``no_stick_points``, the thesis's behaviour, the default). Off by default: on a generated
            100-frame slap shot 0.08 m kept 96 of 100 frames ok (43 without), but the still frames read
            +3 to +5 deg with a true bend of 0 (the gloves' points on the unloaded shaft, the bias
            the slowly moving frames after the shot show too), and the angle RMS rose 2.4 -> 3.4 deg.
        still_support_fraction, still_support_crop_m, still_support_blade: a frame whose motion
            mask kept fewer than this share of the cloud's points within ``still_support_crop_m`` (m)
            of the last tracked bent template's shaft (and blade: ``still_support_blade``; quality
            ``motion_stick_support``) takes those points too, beside the moving ones, while the
            tracked stick moved less than half that crop over its last frame. A stick slowing down
            after the shot fades from the mask while the arms still move (more than the 200 moving
            points of the rule above): on generated wrist shots the mask kept 50-80 % of the points
            near the stick from the shot's peak on, and the tracking slipped 3-40 cm. The blade's
            crop holds the floor under it, static: left out by default. Measured on the 40
            generated shots (10 seeds each of slap and wrist, cantilever and three-point, 2-core
            CPU; ``perf/results/2026-12-17-cpu-pipeline-accuracy-support.md``), off -> shaft only:
            wrist ok 92.0 -> 97.0 %, angle RMS A-B/A-C 1.66/2.10 -> 1.11/1.15 deg, vertex RMS 27.6 ->
            13.8 mm; wrist three-point 93.0 -> 95.7 %, 1.62/2.10 -> 1.21/1.48, 25.2 -> 12.9 mm; slap
            within 0.02 deg (its stick moves too fast for the gate until the shot is over); with the
            blade's crop too, wrist 94.3 %, 1.47/1.63. ``still_support_fraction = None``: off.
        recover_window_frames: after a loss, the global step also tries the last measured frame's
            bend when that frame is at most this many frames old (0: the rest template only), with
            the bend scaled by each of ``recover_scales`` (0: the rest template); the best ICP fitness
            is kept. The rest template does not fit a stick bent by 10-20 deg (generated slap shots:
            ``alignment_unsure`` / ``alignment_ambiguous`` for 4-10 frames per shot). Each scale costs
            one global alignment on lost frames only.
        track_bend_mode: on tracked frames, refine pose and bend together: ``refine_visible`` with the
            linearised cantilever bend modes of ``bend_mode_axes`` (0: toward the blade, +x; 1: across
            the blade face, +y, the shot's load) added to the last frame's bend, their amplitudes
            (radians of heel tangent angle, within ``track_bend_range``, Gaussian prior of sd
            ``track_bend_prior_deg``) fitted with the pose. Without it the rigid ICP of the last
            frame's bend onto a bend that grew by 5-6 deg turned the pose by 9-11 deg and the blade
            left the skeleton's gate (slap seed 0: frames 5-11 failed or read 7 deg low). Both axes:
            the toward-the-blade mode trades with the slide along the shaft (50 mm off, measured).
        track_retry_bend_deg: a tracked frame that jumps (``tracking_jump``) is tracked again from
            the last bend plus each of these (degrees of heel tangent angle) along each mode of
            ``bend_mode_axes``; the best ICP fitness of the tries that pass is kept
            (``track_retry_bend_deg`` in the frame's quality). At a slap shot's bend rise the rigid
            ICP of the last bend slipped (slap seed 7: 26 deg from its prediction, frames 6-11
            lost). Only on the frame right after a measured one: in re-acquisitions (gap > 1) the
            tries passed with wrong bends (slap three-point seed 3 frames 13-14 read +9 and +6 deg).
            Each costs one tracking ICP, on jumping frames only; empty: off.
        bend_mode_top_m, bend_mode_load_m: the modes' clamp (arc length from the butt, m) and load
            point (past the heel, m): curvature falling linearly from the clamp to the load.
        skeleton_butt_exclude_m: cloud points whose nearest aligned-template vertex has rest z under
            this (the top hand's glove wraps the butt) are kept from the skeleton (None: off). On the
            bend's rise on generated slap shots the glove's points put the curve's first 15 cm 35-45
            mm off the shaft and the bend read 5-6 deg low (seed 0); 0.10 m left them in.
        surface_fit: after the curve, fit the pose and the bend model of :mod:`stickwarp.bendfit.model`
            to the cloud through the bent template's surface (:func:`stickwarp.bendfit.surface.fit_surface_bend`,
            started from the curve's plane-section skin) and bend the FEM along that centreline.
            On by default, with ``surface_fit_pose`` off: on the 20 generated shots
            (``perf/results/2026-12-16-cpu-pipeline-accuracy-reacquire.md``, tag sfnp) against the curve
            alone, slap angle RMS 1.94/2.15 -> 1.63/1.59 deg, peak error 2.33/3.25 -> 2.17/2.96, vertex RMS
            13.8 -> 11.4 mm, 96.0 -> 96.3 % ok; wrist 2.54/2.81 -> 2.16/2.07 deg, peak error 2.41/2.64 ->
            1.59/1.80, vertex RMS 19.3 -> 16.2 mm, but 96.7 -> 95.3 % ok; about 0.2-0.3 s a frame more on
            the 2-core CPU. From the curve's start it stops 3-5 deg off on near-straight frames where the
            true bend has the lower cost (from the true pose it reaches 0.45 / 0.50 deg): a basin problem,
            see :mod:`stickwarp.bendfit.surface`.
        surface_fit_radii_m: its passes' pairing distances and Tukey cut-offs, metres.
        surface_fit_raycast_passes: the last this many passes pair each cloud point with its camera
            ray's hit on the bent surface (a Warp mesh query); the passes before pair each facing
            vertex with its nearest point (a wider basin: a ray that misses pulls nothing).
        surface_fit_iterations: Gauss-Newton iterations per pass.
        surface_fit_out_of_plane: the bend toward the blade (out of the shot's load plane) is held
            this many times tighter to zero than the bend across the blade face.
        surface_fit_max_turn_deg: a fit that turns the butt's section further from its start's (degrees)
            is not used (the curve's result stands): a guard against fits that turned the stick 40-50
            deg about the shaft on generated wrist shots (the next frame's tracking then jumped). At 8
            deg it rejected sound fits on loaded frames, where the curve's result stood 5-14 deg off
            (generated slap 3p seeds 7 and 9: angle RMS A-B 3.13 and 3.85 deg; at 25, 1.21 and 1.39).
        surface_fit_max_shift_m: a fit whose centreline lies further than this (metres, the largest
            distance over the shaft's samples) from the curve's is not used (``surface_shift_m`` in
            the frame's quality; None: no limit): on wrist three-point seed 4 frame 27 a fit on 80
            inliers of another surface put the stick 25 cm off and A-C read 138 deg, marked ok.
        surface_fit_pose: the fit's pose (the butt's section) becomes the frame's pose (the FEM's rigid
            warm start, the next frame's tracking start); off (the default): the alignment's stays, the
            FEM follows the fit's centreline only. On, the fitted poses jitter from frame to frame and
            tracking slips: on the 20 shots 88 % of frames ok against 96 % (tag sf3).
        surface_fit_roll: (with ``surface_fit_pose`` off) the frame's pose is turned about its shaft
            axis by the fit's twist from it: the fit's roll, the alignment's swing and position. The
            FEM follows the fit's centreline, which fixes no roll, so the output's roll is the pose's;
            the fit's scatters half as much (generated slap seed 0, sd about the truth 0.67 against
            1.51 deg; wrist seed 1 0.65 against 1.57). Off by default: on the 40 generated shots (CPU,
            session 13) the output's roll sd fell (slap seed 0: 1.50 -> 0.89 deg) but the tracking
            from the turned pose went elsewhere; means over the four sets peak error 1.00 / 0.95 ->
            1.04 / 0.99 deg, angle RMS 1.35 / 1.57 -> 1.36 / 1.51, vertex RMS 13.4 -> 12.3 mm, with
            wrist worse (RMS 1.13 -> 1.85 deg, 12.1 -> 14.1 mm) and wrist three-point better (1.92 ->
            1.31 deg, 18.0 -> 13.2 mm). Caveat: the twist is taken between the alignment's pose (the
            rigid frame of the bent template) and the fit's (its butt section's frame), which differ
            on a bent stick by more than the roll's error: the same twist applied to the output only
            (the tracking untouched) made slap seed 0 worse, vertex RMS 5.2 -> 7.3 mm. The twist
            should come from the fit's vertices against the output's (a rigid fit of the one onto
            the other); not measured yet.
        surface_fit_pose_prior_deg, surface_fit_pose_prior_m: standard deviations of a prior holding
            the fitted pose near the curve's (degrees, metres); ``None``: free. Measured on the 20
            generated shots at 2 deg / 10 mm: worse than free on every mean (slap peak error 4.21 / 5.93
            against 3.77 / 5.10 deg, RMS 1.69 / 1.74 against 1.49 / 1.39; wrist RMS 2.04 / 2.05 against
            1.98 / 1.90): the fit's gain is in its pose.
        surface_fit_exclude_below_m: the template's stretch from the butt to this arc length (metres)
            takes no part in the surface fit: neither as a vertex to pair nor as a camera ray's hit (the
            top hand's glove wraps it, its points 2-5 cm off the axis out to ~0.21 m on generated shots,
            and a fit that turns the butt into the glove explains some of them and reads the bend low).
            ``None``: ``skeleton_butt_exclude_m``. Replayed on generated slap seed 0 / wrist seed 3, angle RMS
            A-B/A-C: 1.40/1.31 and 2.58/2.26 deg with the vertices below 0.15 m left out but their ray
            hits kept (before); 1.30/1.25 and 2.25/1.90 leaving the hits out too; 1.27/1.20 and 1.93/1.60
            at 0.20 m; 1.26/1.23 and 2.02/1.71 at 0.25 m.
        surface_fit_start_scales: the fit runs from the curve's bend with its curvature times each of
            these (posed over the curve's surface, :func:`stickwarp.bendfit.surface.scaled_start`) and
            keeps the result of lowest robust cost on one common crop of the cloud. The cost's valley
            along the bend's size is flat and the fit stops near its start; the curve reads loaded
            frames low (glove points pull its skeleton), so a start with more bend reaches the deeper
            minimum. Replayed on generated slap seed 0 / wrist seed 3 with the hand zones on: angle
            RMS 1.37/1.28 and 2.38/2.04 deg from (1.0,) against 1.31/1.26 and 2.20/1.87 from (1.0, 1.5).
            On the 20 generated shots (``perf/results/2026-12-16-cpu-pipeline-accuracy-gloves.md``) with
            (1.0, 1.5): wrist peak error 1.66/1.69 -> 1.17/1.27 deg, but the near-straight frames over-read
            (true bend 0.5-3 deg: RMS 1.9 -> 2.6-2.9) and slap RMS rises a little; each start costs one more
            fit (0.12-0.2 s a frame on the 2-core CPU). Default ``()``: the profiles' starts alone (with
            neither, the curve's own start, ``(1.0,)``).
        surface_fit_start_profiles: more starts, after the scaled ones: the curve's turn from the top
            knot to the heel redistributed along each named loading's curvature
            (:func:`stickwarp.bendfit.surface.profile_start`: ``cantilever``, ``three_point``,
            ``between``); the
            lowest robust cost on the common crop (plus the seen-through count and the top glove's
            spread, ``surface_fit_glove_weight_per_mm``) wins, per frame. The cloud hardly sees the shaft
            above marker A (the top glove, ``surface_fit_exclude_below_m``), where the two loadings
            differ most, and the fit keeps its start's distribution of the bend there. Replayed on
            generated shots (angle RMS A-B/A-C, deg; the load prior on in all): slap seed 0
            (cantilever loading) 1.31/1.19 from the curve alone, 0.75/0.75 from the cantilever start,
            0.88/0.85 with the curve's and the two; slap seed 0 three-point 1.09/1.12, 0.55/0.69 from the
            three-point start, 0.76/0.86 with the three; wrist seed 3 2.06/1.73, 1.60/1.42, 1.74/1.52. The
            cost picks the loading imperfectly per frame, and summed over the frames it picked the
            cantilever on the three-point shot (1.07/1.10): per frame is the default. The curve's own
            start (``surface_fit_start_scales=(1.0,)``) beside the two adds nothing (0.88/0.85 against
            0.87/0.88, 0.76/0.86 against 0.76/0.86, 1.74/1.52 against 1.71/1.50) and costs one more fit.
        surface_fit_profile_turn_from_m: the profiles' starts keep the curve's turn from this arc
            length (metres; the top knot where that lies lower) to the heel, the stretch the cloud and
            the curve see (the default: ``surface_fit_exclude_below_m``'s 0.2 m), instead of from the
            top knot (``None``). From the top knot, a cantilever's start puts the curve's turn where
            its curvature is largest, above marker A, where the top glove hides the shaft, and read
            the loaded generated frames' A-C a further 2-4 deg below the curve's (which is itself
            low). With the glove's pick, on the 40 generated shots (peak error / angle RMS A-B/A-C,
            deg, None -> 0.2): slap 0.55/0.62 -> 0.30/0.40 (signed -0.52/-0.50 -> -0.24/-0.17) and
            0.66/0.79 -> 0.74/0.83; wrist 0.40/0.51 -> 0.36/0.46 and 1.15/1.31 -> 1.04/1.23; slap
            three-point 0.60/0.59 -> 1.08/0.77 and 0.80/0.82 -> 0.85/0.85; wrist three-point
            1.13/0.90 -> 0.69/0.69 and 1.35/1.59 -> 1.14/1.32 (0.25 m, without the glove, read worse
            than 0.2 on three sets: not a trend past the fit's own exclusion).
        surface_fit_glove_weight_per_mm: with several starts, each fit's cost in the pick also counts
            this many points per millimetre of the spread of the top glove's points' distances from
            its axis (:func:`stickwarp.bendfit.surface.glove_spread`), where every fit has
            ``surface_fit_glove_min_points`` glove points (0: off): the top hand holds the butt and
            its glove wraps the shaft, and the loadings' fits, which explain the seen shaft alike
            (robust costs a few points apart), differ most under it. The spread's standard error is
            about 0.5 mm (~250 glove points); at 50 a fit whose cost is more than 50 points higher
            needs a 1 mm tighter glove to win. On the 40 generated shots (slap, wrist, each loading,
            10 seeds) against the cost alone: angle RMS A-B/A-C slap 1.02/1.05 -> 0.66/0.79, slap
            three-point 1.17/1.44 -> 0.80/0.82, wrist 1.11/1.11 -> 1.15/1.31, wrist three-point
            1.33/1.67 -> 1.35/1.59 deg; peak error slap three-point 1.01/0.84 -> 0.60/0.59, wrist
            0.50/0.72 -> 0.40/0.51, wrist three-point 0.85/0.78 -> 1.13/0.90
            (``perf/results/2026-12-24-cpu-pipeline-accuracy-glove.md``). ``surface_fit_glove_zone_m``:
            the glove's stretch of arc length (metres from the butt; negative: beyond it),
            ``surface_fit_glove_band_m``: its points' distances from the axis (metres).
        surface_fit_slides_m: after the starts, the winning fit is slid along its butt's axis by each
            of these (metres) and refitted briefly (``surface_fit_slide_iterations`` iterations a
            radius); from the probe of lowest robust cost it is refitted in full, and that fit replaces
            the winner where its cost is lower. The shaft is a prism: sliding along it changes no
            shaft pair, only the blade's and the butt's, and those lie past the fit's cut-offs
            (2-1 cm) when the tracking slid 4-6 cm (generated shots: a fifth of the frames over 10 mm
            of vertex error, axial slides of 15 mm median among them). ``()`` (the default): off.
            Measured on the 40 generated shots (CPU, session 13): with (-0.06, -0.04, -0.02, 0.02, 0.04,
            0.06) and a 3 deg turn limit the means over the four sets went vertex RMS 13.4 -> 11.0 mm,
            angle RMS 1.35 / 1.57 -> 1.28 / 1.45 deg, peak error 1.00 / 0.95 -> 0.99 / 0.96 deg, but
            single shots got much worse (wrist seed 5: RMS 0.79 -> 3.81 deg, 6.6 -> 22.6 mm; slap
            three-point seeds 3 and 4: peak 1.1 -> 3.4 deg): a lower robust cost also buys a wrong bend
            with the slide. It costs 6 probes and a refit a frame (~+230 ms on the 2-core CPU, ~+18 ms
            on an H200): off until the cost tells the slides apart more surely
            (perf/results/2026-12-22-cpu-pipeline-accuracy-slide.md).
        surface_fit_slide_iterations: Gauss-Newton iterations a radius of each slid probe.
        surface_fit_slide_max_turn_deg: a slid refit that turned the stick further than this from the
            fit it would replace (degrees) is not kept.
        surface_fit_seen_through_weight: the starts' fits are compared by their robust cost plus this
            many cost units per cloud point seen *through* the fit's surface (its camera ray crosses
            the surface more than ``surface_fit_seen_through_margin_m`` in front of the point:
            :class:`stickwarp.bendfit.visibility.SeenThrough` on the frame's whole cloud). The robust
            cost counts the points on a surface only, and a wrong bend that lays the shaft onto the
            gloves and arms scores as well as the true one; the floor, the body and the wall seen
            through it tell them apart (generated frames 6-15 deg off: 100-230 points seen through the
            chosen fit, 15-40 through the true surface). ``0``: the robust cost alone. Measured on the
            40 generated shots (CPU, session 14; mean peak error A-B/A-C, angle RMS, vertex RMS), 0 -> 1:
            slap 0.69/0.83 -> 0.53/0.73 deg, 1.03/1.06 -> 1.02/1.05 deg, 11.7 -> 10.5 mm; wrist
            0.82/0.99 -> 0.50/0.72, 1.13/1.21 -> 1.11/1.11, 12.1 -> 12.2; slap three-point 1.49/1.03 ->
            1.01/0.84, 1.33/1.55 -> 1.17/1.44, 11.8 -> 11.6; wrist three-point 1.01/0.94 -> 0.85/0.78,
            1.92/2.46 -> 1.33/1.67, 18.0 -> 14.9 (perf/results/2026-12-23-cpu-pipeline-accuracy-seen.md).
            About 10 ms a frame on the 2-core CPU (two surfaces, the culled cloud).
        surface_fit_seen_through_margin_m: how far in front of a point the surface must cross its ray
            to count, metres (above the cloud's depth noise).
        surface_fit_straight_start: one more start, unbent, posed by a rigid fit of the straight
            template to the cloud (the tracking carries a tilted pose and the bend that made up for it
            together). Off: measured with the weight at 1 on four generated shots, worse on three.
        surface_fit_seen_slide_m: after the starts, the winning fit is slid along its butt's axis in
            steps of ``surface_fit_seen_slide_step_m`` up to this far each way (metres), and moved to
            the slide with the fewest points seen through it where that is at least
            ``surface_fit_seen_slide_min_drop`` fewer than unslid (the shaft is a prism and the blade a
            plate along it: the cloud's points on them do not see a slide, the free space around the
            blade does). ``surface_fit_seen_slide_refit``: refit from the slid pose and keep it where
            its cost plus the weighted count is lower (off: the fit moved as it is, its bend and angles
            unchanged). ``0``: off. Measured with 0.06 m, 5 mm steps, a drop of 10, the weight at 1
            (session 14): vertex RMS slap 10.5 -> 7.3 mm, wrist 12.2 -> 8.5, slap three-point 11.6 ->
            6.6, wrist three-point 14.9 -> 15.8; angle RMS 1.02/1.05 -> 0.94/0.98, 1.11/1.11 ->
            1.08/1.07, 1.17/1.44 -> 1.05/1.04, but 1.33/1.67 -> 1.80/2.35 deg on wrist three-point, peak
            errors 0.1-0.4 deg worse on every set, and slap seed 5 lost 7 frames (the next frames track
            from the slid surface): off until it helps the angles as it helps the vertices.
        align_seen_slide_m: the same slide search on the aligned template right after the alignment's
            refinement (before the skeleton, the curve and the surface fit), its pose moved with it;
            metres each way, ``0``: off. On four generated shots (wrist three-point 6, slap three-point
            9, slap 1, wrist 5; the weight at 1): angle RMS 1.14/0.96 -> 1.79/2.76, 3.14/5.62 ->
            2.74/4.69, 0.69/0.76 -> 1.06/1.01, 0.87/0.83 -> 0.53/0.51 deg, and slap three-point 9 lost 3
            frames: off.
        output_seen_slide_m: the frame's results (bent surface, markers, pose, curve) moved along the
            pose's shaft axis to the slide with the fewest points seen through the surface (the search
            of ``surface_fit_seen_slide_m``: this far each way, metres), after the tracking took its
            state from them: the next frames track as without it, and no angle changes (a rigid move).
            ``0``: off. On the 40 generated shots (session 14, the weight at 1), 0 -> 0.06: the same
            angles and frames; vertex RMS slap 10.5 -> 8.3 mm, wrist 12.2 -> 11.7, slap three-point
            11.6 -> 10.1, wrist three-point 14.9 -> 15.1; frames over 10 mm 56 -> 41, 53 -> 43,
            49 -> 37, 57 -> 45. ~30 ms a frame on the 2-core CPU (25 slid surfaces on the culled cloud).
        output_slide_axis: the direction the output slide moves along: ``"pose"``, the tracked pose's
            z (which drifts from the butt's axis with the rigid part of the bend, see
            ``pose_butt_section_m``), or ``"shaft"``, the principal direction of the frame's fitted
            centreline's tangents (the direction that moves a bent shaft least across itself). On the
            40 generated shots (session 15), vertex RMS slap / wrist / slap three-point / wrist
            three-point: pose 8.3 / 11.7 / 10.1 / 15.1 mm, shaft 11.5 / 10.3 / 14.7 / 12.1, the
            butt's axis 10.0 / 10.9 / 13.0 / 12.7 (angles unchanged): the tracked pose's axis is best
            on average and on the slap shots.
        pose_butt_section_m: the written pose is the butt's frame of the written surface: the rest
            surface's vertices with rest z under this (metres) fitted rigidly onto the bent ones
            (template frame), the fit moved into the pose. The tracking's own pose splits the world
            surface into a rigid motion and a bend freely: it drifted 25-48 deg from the butt's frame
            over generated shots, so as written it said little about where the stick points. The
            surface, markers and angles are the same either way. ``None``/``0``: the tracked pose.
        output_fit_roll: the frame's written results (surface, markers, curve, pose) moved rigidly onto
            the chosen surface fit's surface (least squares over the vertices) where the fit was
            used, before the output slide and after the tracking took its state (no angle or later
            frame changes). The FEM follows the fit's centreline but takes the section's roll from
            the tracked pose; the fit's own roll is closer to the truth (RMS 0.75 against 1.70 deg on
            generated slap seed 0, 0.77 against 2.15 on wrist seed 1). On the 40 generated shots
            (session 15), the median frame's vertex error 4.8 / 4.5 / 4.8 / 4.8 -> 4.1 / 4.0 / 3.9 /
            4.2 mm (slap, wrist, slap three-point, wrist three-point), the roll's median error
            0.9-1.05 -> 0.45-0.53 deg.
        output_fit_roll_max_deg: that move is skipped where it would turn the results by more than
            this (degrees): the fit and the FEM then disagree by more than a roll's scatter, and the
            fit is the suspect (a wrong basin rolled the wrist set's results by up to tens of degrees).
        track_butt_based: the tracking itself re-based the same way every frame (pose and bent
            surface, the FEM's twist constraints with them). Off: on the 40 generated shots (session
            15) vertex RMS wrist 11.7 -> 8.7, wrist three-point 15.1 -> 8.8 mm but slap 8.3 -> 16.8,
            slap three-point 10.1 -> 17.5, frames ok on slap 99.7 -> 96.3 %, angle RMS 0.0-0.16 deg
            worse on three sets.
        surface_fit_load_beyond_heel_m: where the blade's load acts, past the heel along the shaft,
            metres: a prior holds the curvature near zero there (``load_arc_m`` of
            :func:`stickwarp.bendfit.surface.fit_surface_bend`; past the bottom hand the blade's load is
            the only one, and the moment falls linearly to zero at it). The blade is ~0.3 m long; the
            puck meets it between the heel and the toe. ``None``: no prior. From the true bend the fit
            then keeps to 0.57/0.70 deg (slap seed 0) and 0.69/0.79 (wrist seed 3) against 0.88/0.93
            and 0.80/0.86 without.
        surface_fit_load_curvature_sd_per_m: that prior's standard deviation, 1/m (scaled as the fit's
            other priors).
        surface_fit_hand_zones: before the surface fit, drop the cloud's points along the stretches of
            shaft a hand holds (:func:`stickwarp.bendfit.surface.hand_zones`: at least
            ``surface_fit_hand_min_points`` points per 5 cm in the ``surface_fit_hand_band_m`` band
            around the curve's centreline, metres): the shaft is hidden there, and the glove's points
            near it let a wrongly bent fit explain them (generated wrist shots keep more glove than
            stick points near the shaft). Replayed on wrist seed 3: angle RMS 2.58/2.26 -> 2.38/2.04 deg;
            with every glove and arm point removed by label it would be 1.77/1.59. Off: on the 20 shots it
            held arms as hands too, dropped the stick's points with them, and slap read worse (peak error
            2.17/2.96 -> 2.55/3.55 deg before the butt's ray exclusion).
        surface_fit_miss_from_heel_m: in the surface fit's ray passes, cloud points past the blade's
            outline pair with its closest surface point (``miss_from_m`` of
            :func:`stickwarp.bendfit.surface.fit_surface_bend`, from this far along the shaft from the
            heel, metres; negative: before it); ``None`` (default): a ray that misses the template
            takes no part. Measured at 0.0 on the generated slap and wrist shots (10 seeds each, CPU):
            worse, vertex RMS 11.7 / 12.1 -> 16.3 / 16.8 mm, peak error A-B 0.69 / 0.82 -> 1.10 / 0.85
            deg; the template slid toward the blade on almost every frame (mean +4 -> +10 mm): at the
            true pose every point past the outline is not the stick's (the generator's stick points lie
            on its surface), and the floor's next to the blade, kept by the motion mask's support,
            pull the blade into the ice. It needs the floor's points out first: with the floor's points
            removed by their labels (an oracle), the same term gave slap 11.7 -> 7.9 mm, the slide's
            RMS 11.3 -> 6.5 mm, the angles unchanged within their spread.
        surface_fit_miss_bottom_margin_m: with ``surface_fit_miss_from_heel_m``, the blade's faces
            within this of its bottom edge (rest z, per 1 cm of rest x) pair no miss: the floor's points
            lie past the bottom edge (metres; ``None``: the whole blade from the heel on).
        surface_fit_kernels: the surface fit's iterations as Warp kernels (the default); off: the same
            iterations as torch ops, the reference (tests compare the two to float rounding; a second
            rounding of the same estimator shows how far a run's figures move under it).
        plot: write ``angles.png`` (the bend angles over time) after the run.
        overlay_video: write ``overlay.mp4`` (the bent template projected onto the left images).
        recording: write ``recording.rrd`` for the Rerun viewer when ``rerun-sdk`` is installed.
    """

    template_resolution: str = "medium"
    read_ahead_frames: int = 4
    checkpoint_frames: int = 25
    write_meshes: bool = True
    time_stages: bool = True
    write_stage_data: bool = True
    refine_visible: bool = True
    refine_visible_radii_m: tuple[float, ...] = (0.03, 0.02, 0.015, 0.012)
    refine_occluder_m: float = 0.008
    refine_pose: bool = False
    refine_radii_m: tuple[float, ...] = (0.03, 0.02, 0.012, 0.008)
    jump_window_frames: int = 10
    max_rotation_deg_per_frame: float = 10.0
    max_motion_m_per_frame: float = 0.10
    track_max_rotation_deg_per_frame: float = 10.0
    track_max_motion_m_per_frame: float = 0.15
    global_min_fitness: float = 0.7
    global_confirm_seeds: int = 1
    global_tiebreak_seeds: int = 2
    global_agree_deg: float = 5.0
    global_agree_m: float = 0.03
    predict_motion: bool = True
    predict_bend: bool = False
    predict_twist: bool = False
    bend_passes: int = 2
    first_gate_m: float | None = None
    refine_bent: bool = True
    refine_bent_radii_m: tuple[float, ...] = (0.02, 0.015, 0.012, 0.01)
    bend_search_scales: tuple[float, ...] = ()
    recover_window_frames: int = 10
    reacquire_window_frames: int = 3
    still_crop_m: float | None = None
    still_min_points: int = 60
    still_support_fraction: float | None = 0.85
    still_support_crop_m: float = 0.05
    still_support_blade: bool = False
    recover_scales: tuple[float, ...] = (0.0, 0.5, 1.0)
    track_bend_mode: bool = True
    track_retry_bend_deg: tuple[float, ...] = (-6.0, 6.0, -12.0, 12.0)
    track_bend_range: tuple[float, float] = (-0.35, 0.35)
    track_bend_prior_deg: float | None = 8.0
    bend_mode_axes: tuple[int, ...] = (1,)
    skeleton_butt_exclude_m: float | None = 0.15
    bend_mode_top_m: float = 0.06
    bend_mode_load_m: float = 0.1
    surface_fit: bool = True
    surface_fit_radii_m: tuple[float, ...] = (0.03, 0.02, 0.015, 0.01)
    surface_fit_raycast_passes: int = 2
    surface_fit_iterations: int = 4
    surface_fit_out_of_plane: float = 0.02
    surface_fit_max_turn_deg: float = 25.0
    surface_fit_max_shift_m: float | None = 0.10
    surface_fit_pose: bool = False
    surface_fit_roll: bool = False
    surface_fit_pose_prior_deg: float | None = None
    surface_fit_pose_prior_m: float | None = None
    surface_fit_exclude_below_m: float | None = 0.20
    surface_fit_start_scales: tuple[float, ...] = ()
    surface_fit_start_profiles: tuple[Literal["cantilever", "three_point", "between"], ...] = ("cantilever", "three_point")
    surface_fit_profile_turn_from_m: float | None = 0.2
    surface_fit_glove_weight_per_mm: float = 50.0
    surface_fit_glove_zone_m: tuple[float, float] = (-0.10, 0.20)
    surface_fit_glove_band_m: tuple[float, float] = (0.025, 0.09)
    surface_fit_glove_min_points: int = 50
    surface_fit_slides_m: tuple[float, ...] = ()
    surface_fit_seen_through_weight: float = 1.0
    surface_fit_seen_through_margin_m: float = 0.02
    surface_fit_straight_start: bool = False
    surface_fit_seen_slide_m: float = 0.0
    surface_fit_seen_slide_step_m: float = 0.005
    surface_fit_seen_slide_min_drop: int = 10
    surface_fit_seen_slide_refit: bool = False
    align_seen_slide_m: float = 0.0
    output_seen_slide_m: float = 0.06
    output_slide_axis: Literal["pose", "shaft"] = "pose"
    pose_butt_section_m: float | None = 0.3
    track_butt_based: bool = False
    output_fit_roll: bool = True
    output_fit_roll_max_deg: float = 4.0
    surface_fit_slide_iterations: int = 1
    surface_fit_slide_max_turn_deg: float = 3.0
    surface_fit_load_beyond_heel_m: float | None = 0.14
    surface_fit_load_curvature_sd_per_m: float = 0.05
    surface_fit_hand_zones: bool = False
    surface_fit_hand_band_m: tuple[float, float] = (0.03, 0.065)
    surface_fit_hand_min_points: int = 30
    surface_fit_miss_from_heel_m: float | None = None
    surface_fit_miss_bottom_margin_m: float | None = None
    surface_fit_kernels: bool = True
    plot: bool = True
    overlay_video: bool = True
    recording: bool = True


def _stage_configs() -> dict[str, type]:
    from stickwarp.align.config import AlignConfig
    from stickwarp.bendfit.config import BendFitConfig
    from stickwarp.curve.config import CurveConfig
    from stickwarp.fem.config import FemConfig
    from stickwarp.motion.config import MotionConfig
    from stickwarp.skeleton.config import SkeletonConfig
    from stickwarp.stereo.config import StereoConfig

    return {"run": RunConfig, "motion": MotionConfig, "align": AlignConfig, "skeleton": SkeletonConfig,
            "curve": CurveConfig, "bendfit": BendFitConfig, "fem": FemConfig, "stereo": StereoConfig}


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """The configuration of a whole run: one dataclass per stage, thesis defaults throughout."""

    run: Any = None
    motion: Any = None
    align: Any = None
    skeleton: Any = None
    curve: Any = None
    bendfit: Any = None
    fem: Any = None
    stereo: Any = None  # last: positional construction of the others keeps working

    def __post_init__(self) -> None:
        for name, cls in _stage_configs().items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, cls())


def _check_value(value: Any, annotation: Any, where: str, path: Path) -> Any:
    """Checks ``value`` against a field's type annotation; returns it converted (lists -> tuples)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if annotation is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _check_value(value, arg, where, path)
            except ShotFormatError as exc:
                errors.append(exc.expected)
        raise ShotFormatError(path, where, " or ".join(errors), value)
    if origin is typing.Literal:
        if value not in args:
            raise ShotFormatError(path, where, "one of " + ", ".join(repr(a) for a in args), value)
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ShotFormatError(path, where, "a list", value)
        item = args[0] if args else Any
        return tuple(_check_value(v, item, f"{where}[{i}]", path) for i, v in enumerate(value))
    if annotation is bool:
        if not isinstance(value, bool):
            raise ShotFormatError(path, where, "true or false", value)
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ShotFormatError(path, where, "an integer", value)
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ShotFormatError(path, where, "a number", value)
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ShotFormatError(path, where, "a string", value)
        return value
    if dataclasses.is_dataclass(annotation):
        return _build(annotation, value, where, path)
    return value


def _build(cls: type, table: Any, where: str, path: Path) -> Any:
    if not isinstance(table, dict):
        raise ShotFormatError(path, where or "(top level)", "a table of settings", table)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs = {}
    for key, value in table.items():
        name = f"{where}.{key}" if where else key
        if key not in fields:
            raise ShotFormatError(path, name, "one of " + ", ".join(sorted(fields)), "an unknown setting")
        kwargs[key] = _check_value(value, hints[key], name, path)
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ShotFormatError(path, where or "(top level)", f"valid settings ({exc})") from None


def config_from_dict(table: dict[str, Any], *, source: str | Path = "<config>") -> PipelineConfig:
    """A :class:`PipelineConfig` from nested dicts (stage -> field -> value); errors name ``source``."""
    path = Path(source)
    stages = _stage_configs()
    if not isinstance(table, dict):
        raise ShotFormatError(path, None, "a table with one entry per stage", table)
    built = {}
    for stage, value in table.items():
        if stage not in stages:
            raise ShotFormatError(path, stage, "a stage name: one of " + ", ".join(stages), "an unknown stage")
        built[stage] = _build(stages[stage], value, stage, path)
    return PipelineConfig(**built)


def load_config(path: str | Path | None) -> PipelineConfig:
    """Reads a JSON or TOML config file (``None``: all defaults)."""
    if path is None:
        return PipelineConfig()
    path = Path(path)
    if not path.is_file():
        raise ShotFormatError(path, None, "an existing config file (.json or .toml)")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            table = tomllib.loads(text)
        else:
            table = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ShotFormatError(path, None, f"valid {'TOML' if path.suffix.lower() == '.toml' else 'JSON'}", str(exc)) from None
    return config_from_dict(table, source=path)


def config_to_dict(config: PipelineConfig) -> dict[str, Any]:
    """Nested plain dicts (JSON-ready) of every setting, defaults included."""
    def plain(x: Any) -> Any:
        if dataclasses.is_dataclass(x):
            return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x) if f.init}
        if isinstance(x, tuple):
            return [plain(v) for v in x]
        return x

    return {name: plain(getattr(config, name)) for name in _stage_configs()}
