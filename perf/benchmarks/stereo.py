"""Benchmark of the open stereo reconstruction (:mod:`stickwarp.stereo`), with its accuracy.

    python perf/run.py --device cpu --runs 10 stereo.match
    python perf/run.py --device cpu --quick stereo.match

``stereo.match``: one 672x608 stereo pair of a generated slap shot (seed 0, frame 10) through
:class:`stickwarp.stereo.StereoStage`: remap of both images into the rectified layout, OpenCV SGBM
(3-way, 272 disparities for 2.2-8 m, block 3 px) on the pair and on the mirrored pair for the
left-right check, ``cv2.reprojectImageTo3D`` to world and the 100k subsample. OpenCV's CPU work
only: it runs the same on a GPU machine's host. The rig's rectification (maps, once per shot) is
timed apart (``rectify_rig_ms``), and so are the steps (``steps_median_ms``) and the matching
without the left-right check (``no_lr_check_median_ms``). No peer: the thesis's reconstruction,
Agisoft PhotoScan, is proprietary.

The row also carries the reconstructed clouds' accuracy against the generator's truth next to the
same figures of the shot's given clouds (which the generator makes with ``z^2 0.4 px / (f b)`` of
depth noise along each ray; :func:`stickwarp.stereo.evaluate.cloud_accuracy`), averaged over
frames 0, 5, 10, 15, 19 (quick: 0, 3, 5): the ice and the wall against their planes (median
implied disparity error, RMS of the points within 5 cm, RMS of all, mismatches over 3 px) and the
stick's points against the true surface's vertices (median, 90th percentile, beyond 3 cm).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from harness import Context, Value, benchmark


def _timed(fn, runs: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


@benchmark("stereo.match")
def bench_match(ctx: Context) -> Value:
    import dataclasses

    import cv2
    import numpy as np

    from stickwarp.io import open_shot
    from stickwarp.stereo import StereoConfig, StereoStage, disparity_to_points, match_disparity, rectify_images, rectify_rig
    from stickwarp.stereo.evaluate import cloud_accuracy, point_labels
    from stickwarp.synth import SynthConfig, generate_shot, read_truth

    frames = 6 if ctx.quick else 20
    eval_frames = (0, 3, 5) if ctx.quick else (0, 5, 10, 15, 19)
    with tempfile.TemporaryDirectory(prefix="stickwarp-perf-stereo-") as tmp:
        shot_dir, truth_dir = Path(tmp) / "slap-seed0", Path(tmp) / "slap-seed0_truth"
        generate_shot(shot_dir, shot="slap", seed=0, frames=frames, truth_dir=truth_dir)
        shot, truth = open_shot(shot_dir), read_truth(truth_dir)
        config = StereoConfig()
        t0 = time.perf_counter()
        rectify_rig(shot.rig, min_depth_m=config.min_depth_m, max_depth_m=config.max_depth_m,
                    block_size_px=config.block_size_px)
        rectify_ms = (time.perf_counter() - t0) * 1e3
        stage = StereoStage(shot.rig, config)
        rect = stage.rect
        left, right = shot.frame_pair(min(10, frames - 1))
        load_start = os.getloadavg()[0]
        times = _timed(lambda: stage(left, right), ctx.runs, ctx.warmup)

        # the steps apart (fewer runs), and the matching without the left-right check
        lr, rr = rectify_images(left, right, rect)
        disp = match_disparity(lr, rr, rect, config, stage._matchers[1])
        steps_runs = max(3, ctx.runs // 2)
        steps = {
            "rectify_images": _timed(lambda: rectify_images(left, right, rect), steps_runs, 1),
            "match_with_lr_check": _timed(lambda: match_disparity(lr, rr, rect, config, stage._matchers[1]), steps_runs, 1),
            "reproject": _timed(lambda: disparity_to_points(disp, rect, min_depth_m=config.min_depth_m,
                                                            max_depth_m=config.max_depth_m), steps_runs, 1),
        }
        no_lr = dataclasses.replace(config, lr_max_diff_px=-1)
        no_lr_ms = _timed(lambda: match_disparity(lr, rr, rect, no_lr, stage._matchers[1]), steps_runs, 1)
        load_end = os.getloadavg()[0]

        wall_y = SynthConfig().wall_y_m
        geo = dict(centre=shot.rig.left.center, axis=rect.world_R[:, 2], focal_px=rect.focal_px,
                   baseline_m=rect.baseline_m, wall_y_m=wall_y)
        ours, given = [], []
        for i in eval_frames:
            cloud = stage(*shot.frame_pair(i))
            labels = point_labels(cloud.points, shot.rig.left, truth.labels(i).left)
            ours.append(cloud_accuracy(cloud.points, labels, truth.vertices[i], **geo))
            gp, _ = shot.cloud(i)
            finite = np.isfinite(gp).all(axis=1)
            given.append(cloud_accuracy(gp[finite], truth.labels(i).cloud[finite], truth.vertices[i], **geo))

    def mean(rows: list[dict]) -> dict:
        return {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]}

    med = statistics.median(times)
    extra = {
        "median_ms": round(med, 4), "min_ms": round(min(times), 4), "max_ms": round(max(times), 4), "runs": len(times),
        "rectify_rig_ms": round(rectify_ms, 2),
        "steps_median_ms": {k: round(statistics.median(v), 3) for k, v in steps.items()},
        "no_lr_check_median_ms": round(statistics.median(no_lr_ms), 3),
        "rectified_size": list(rect.size), "num_disparities": rect.num_disparities,
        "config": {"mode": config.mode, "block_size_px": config.block_size_px, "lr_max_diff_px": config.lr_max_diff_px,
                   "min_depth_m": config.min_depth_m, "max_depth_m": config.max_depth_m},
        "opencv_threads": cv2.getNumThreads(),
        "load_avg_1min": [round(load_start, 2), round(load_end, 2)],
        "accuracy_frames": list(eval_frames),
        "accuracy_reconstructed": mean(ours),
        "accuracy_given_clouds": mean(given),
        "given_clouds_noise": "z^2 * 0.4 px / (f b) along each ray, 3 % random outliers, 35 % of the stick's points dropped",
    }
    return Value(value=round(med, 4), unit="ms", size=f"672x608 stereo pair -> {config.max_points // 1000}k points", extra=extra)
