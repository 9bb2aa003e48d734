"""The streaming frame loop: shot folder in, ``bend.csv``, ``summary.json`` and per-frame results out.

The loop owns reading ahead (a background decoder thread), the order of the stages, timing per
stage, failure handling and writing; the stages (``stickwarp.pipeline.stages``) do no I/O.
A frame without a cloud file is reconstructed from its stereo pair (:mod:`stickwarp.stereo`, CPU
work in OpenCV) by one more background thread between the reader and the loop.
Memory is constant in the number of frames: one frame in flight plus the reader's and the stereo
thread's queues.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import os
import tempfile
import time
import traceback
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stickwarp.io import BendCsvWriter, ShotFormatError, open_shot, write_summary
from stickwarp.io.shot import FrameData, Shot
from stickwarp.pipeline.config import PipelineConfig, config_to_dict
from stickwarp.pipeline.frame import Frame

__all__ = ["RunResult", "run_shot", "ShotFailedError", "load_template"]

log = logging.getLogger("stickwarp.run")


class ShotFailedError(RuntimeError):
    """No frame of the shot could be processed; the message says why."""


@dataclass
class RunResult:
    """What a run produced (also written to ``summary.json``)."""

    out_dir: Path
    frames: int
    frames_ok: int
    max_angle_deg: dict[str, float | None]
    seconds_per_frame: float
    device: str
    stage_ms: dict[str, float] = field(default_factory=dict)
    statuses: dict[str, int] = field(default_factory=dict)
    views: dict[str, Any] = field(default_factory=dict)


def load_template(shot: Shot, resolution: str):
    """The shot's template surface as a :class:`~stickwarp.template.StickTemplate` (tet mesh built).

    The spec's shaft axis and marker frames are used when the acquisition gives them.
    """
    from stickwarp.template import TemplateError, template_from_mesh

    vertices, faces = shot.template_mesh()
    acq = shot.acquisition
    try:
        return template_from_mesh(vertices, faces, shaft=acq.shaft, markers=acq.markers or None, resolution=resolution)
    except TemplateError as exc:
        raise ShotFormatError(acq.template, None, "a closed stick surface that can be tetrahedralised", str(exc)) from None


def _parse_range(frames: tuple[int, int] | None, n: int) -> tuple[int, int]:
    if frames is None:
        return 0, n
    start, stop = frames
    start = max(0, start if start >= 0 else n + start)
    stop = n if stop is None else min(n, stop if stop >= 0 else n + stop)
    if start >= stop:
        raise ValueError(f"--frames selects no frame of a {n}-frame shot ({frames[0]}:{frames[1]})")
    return start, stop


def _atomic_npz(path: Path, **arrays: np.ndarray) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o644)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.chmod(tmp, 0o644)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class _Progress:
    """A one-line progress report on stderr: frames done, frames per second, frames failed."""

    def __init__(self, total: int, enabled: bool) -> None:
        import sys

        self.total, self.enabled, self.stream = total, enabled, sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.perf_counter()
        self.last = 0.0

    def update(self, done: int, failed: int) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if done < self.total and now - self.last < (0.2 if self.tty else 5.0):
            return
        self.last = now
        fps = done / max(now - self.start, 1e-9)
        width = 30
        filled = int(width * done / max(self.total, 1))
        line = f"[{'#' * filled}{'.' * (width - filled)}] {done}/{self.total} frames  {fps:6.1f} fps  {failed} failed"
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        if self.tty and done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


_GREY = (0.299, 0.587, 0.114)  # cv2.COLOR_RGB2GRAY, as the motion stage's to_grey


def _to_device_grey(image: np.ndarray, device: str) -> torch.Tensor:
    """(H, W) or (H, W, 3) uint8 -> (H, W) float32 grey on ``device`` (one upload per image)."""
    t = torch.from_numpy(np.ascontiguousarray(image)).to(device, non_blocking=True)
    t = t.to(torch.float32)
    if t.dim() == 3:
        t = t[..., 0] * _GREY[0] + t[..., 1] * _GREY[1] + t[..., 2] * _GREY[2]
    return t.contiguous()


class _ImageCache:
    """Device copies (grey float32) of the last frames' images, by frame index.

    Frame t's images are frame t-1's "next" images: handing the motion stage the *same* tensors
    lets it reuse their polynomial expansion (``MotionConfig.reuse_expansion``) and saves an upload
    and a grey conversion per image. Holds at most three frames (constant memory).
    """

    def __init__(self, device: str) -> None:
        self.device = device
        self.images: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def get(self, fd: FrameData) -> tuple[torch.Tensor, torch.Tensor]:
        if fd.index not in self.images:
            self.images[fd.index] = (_to_device_grey(fd.left, self.device), _to_device_grey(fd.right, self.device))
            for k in sorted(self.images)[:-3]:
                del self.images[k]
        return self.images[fd.index]


@dataclass
class _StereoFrameData(FrameData):
    """A frame that had no cloud file, after the stereo thread: ``cloud`` reconstructed, or ``stereo_error``."""

    stereo_points: int = 0
    stereo_valid_pixels: int = 0
    stereo_ms: float = 0.0
    stereo_error: str | None = None


def _with_stereo(frames: Iterator[FrameData], rig: Any, config: Any, depth: int, wanted: set[int]) -> Iterator[FrameData]:
    """``frames`` with every cloudless, readable frame in ``wanted`` reconstructed from its stereo pair.

    One worker thread (OpenCV releases the GIL: it overlaps the loop's stages) works up to ``depth``
    frames ahead of the consumer; frames come out in order. The rig is rectified on the first frame
    that needs it (a shot with all its clouds never pays for it).
    """
    from stickwarp.stereo import StereoStage

    stage: list[Any] = []  # [StereoStage] or [error message], once built
    min_points = config.min_points

    def work(fd: FrameData) -> FrameData:
        if fd.error is not None or fd.cloud is not None or fd.index not in wanted:
            return fd  # (the frame read past the range only lends its images to the last frame's flow)
        base = (fd.index, fd.time_s, fd.left, fd.right, None, None)
        if not stage:
            try:
                stage.append(StereoStage(rig, config))
            except ValueError as exc:  # StereoError: a rig that cannot be rectified
                stage.append(f"the rig cannot be rectified: {exc}")
        if isinstance(stage[0], str):
            return _StereoFrameData(*base, stereo_error=f"stereo reconstruction is not possible ({stage[0]})")
        t0 = time.perf_counter()
        try:
            cloud = stage[0](fd.left, fd.right)
        except Exception as exc:  # noqa: BLE001 - the frame fails with the reason, the run goes on
            return _StereoFrameData(*base, stereo_error=f"stereo reconstruction failed ({type(exc).__name__}: {exc})")
        ms = (time.perf_counter() - t0) * 1e3
        n = len(cloud.points)
        if n < min_points:
            return _StereoFrameData(*base, stereo_points=n, stereo_valid_pixels=cloud.valid_pixels, stereo_ms=ms,
                                    stereo_error=f"stereo reconstruction matched only {n} points "
                                                 f"(stereo.min_points = {min_points})")
        return _StereoFrameData(fd.index, fd.time_s, fd.left, fd.right, (cloud.points, cloud.colors), None,
                                stereo_points=n, stereo_valid_pixels=cloud.valid_pixels, stereo_ms=ms)

    pending: deque = deque()
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="stickwarp-stereo")
    try:
        for fd in frames:
            pending.append(pool.submit(work, fd))
            if len(pending) > depth:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True)
        close = getattr(frames, "close", None)
        if close is not None:
            close()  # stops the reader thread when the loop leaves early


def _make_frame(fd: FrameData, nxt: FrameData | None, device: str, cache: _ImageCache | None = None,
                fallback: FrameData | None = None) -> Frame:
    frame = Frame(index=fd.index, time_s=fd.time_s)
    if fd.error is not None:
        frame.fail("unreadable_input", str(fd.error))
        return frame
    cache = cache or _ImageCache(device)
    frame.left, frame.right = cache.get(fd)
    if nxt is not None and nxt.error is None:
        frame.left_next, frame.right_next = cache.get(nxt)
    elif fallback is not None and fallback.error is None:  # unreadable successor: the flow to the predecessor
        frame.left_next, frame.right_next = cache.get(fallback)
    if isinstance(fd, _StereoFrameData):
        frame.quality["stereo_points"] = float(fd.stereo_points)
        frame.quality["stereo_valid_pixels"] = float(fd.stereo_valid_pixels)
        frame.quality["stereo_ms"] = fd.stereo_ms
    if fd.cloud is None:
        why = fd.stereo_error if isinstance(fd, _StereoFrameData) else "stereo reconstruction is off (stereo.enabled = false)"
        frame.fail("no_cloud", f"frame {fd.index}: no point cloud file, and {why}")
        return frame
    points = np.asarray(fd.cloud[0], dtype=np.float32)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        frame.quality["nonfinite_points"] = float((~finite).sum())
        points = points[finite]
    if len(points) == 0:
        frame.fail("empty_cloud", f"frame {fd.index}: the cloud has no finite point")
        return frame
    frame.points = torch.from_numpy(points).to(device, non_blocking=True)
    return frame


def run_shot(
    shot_dir: str | Path,
    out_dir: str | Path,
    *,
    config: PipelineConfig | None = None,
    device: str = "auto",
    frames: tuple[int, int] | None = None,
    resume: bool = False,
    progress: bool = False,
    on_frame: Callable[[Frame], None] | None = None,
) -> RunResult:
    """Runs the whole pipeline over a shot.

    Args:
        shot_dir: the shot folder (acquisition format v1).
        out_dir: where ``bend.csv``, ``summary.json``, ``config.json`` and ``frames/`` go.
        config: every stage's parameters (defaults: the thesis's).
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto``.
        frames: ``(start, stop)`` half-open frame range; ``None`` for all.
        resume: keep the frames an earlier run of the same output already wrote, do the rest.
        progress: print a progress line on stderr.
        on_frame: called with each finished frame (for viewers and tests), before it is written.

    Returns:
        The run's summary. Raises :class:`ShotFormatError` for an unreadable shot and
        :class:`ShotFailedError` when no frame at all could be processed.
    """
    from stickwarp.device import resolve_device, shared_stream

    dev = resolve_device(device)
    # one CUDA stream for torch and Warp: every stage's tensors and kernels (and graph replays) in order
    with shared_stream(dev):
        try:
            return _run_shot(shot_dir, out_dir, config=config, device=dev, frames=frames, resume=resume,
                             progress=progress, on_frame=on_frame)
        finally:
            # the shot's pipeline (solvers, buffers, CUDA graphs) sits in reference cycles (its stage
            # list holds its bound methods, among others): refcounts do not free it, a full
            # collection does, and Python's own comes rarely. Without this a batch grew by each
            # shot's pipeline: ~230 MB of host memory a shot (2-core CPU, 10 generated shots in one
            # `stickwarp batch`: 0.8 -> 2.8 GB), and on CUDA its device buffers with it (H200: 247 MiB
            # a shot). The surface fit's plans cached by template go too (no later shot's template
            # is the same tensor).
            from stickwarp.bendfit.surface import release_cached_plans

            release_cached_plans()
            gc.collect()


def _run_shot(
    shot_dir: str | Path,
    out_dir: str | Path,
    *,
    config: PipelineConfig | None = None,
    device: str = "auto",
    frames: tuple[int, int] | None = None,
    resume: bool = False,
    progress: bool = False,
    on_frame: Callable[[Frame], None] | None = None,
) -> RunResult:
    """The body of :func:`run_shot` (inside its stream)."""
    from stickwarp.device import resolve_device
    from stickwarp.pipeline.stages import build_pipeline

    config = config or PipelineConfig()
    dev = resolve_device(device)
    shot = open_shot(shot_dir)
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    start, stop = _parse_range(frames, shot.n_frames)
    acq = shot.acquisition
    if not acq.angles:
        raise ShotFormatError(acq.path, "angles", "at least one pair of marker frames to measure")

    template = load_template(shot, config.run.template_resolution)
    pipeline = build_pipeline(shot, template, config, dev)
    _atomic_text(out / "config.json", json.dumps({"device": dev, "frames": [start, stop], **config_to_dict(config)}, indent=2) + "\n")
    faces = np.asarray(template.surface_faces, dtype=np.int32)
    if config.run.write_meshes:
        from stickwarp.io import write_mesh

        write_mesh(out / "template.obj", template.surface_vertices, faces)

    pairs = [tuple(p) for p in acq.angles]
    keys = [f"{p}_{q}" for p, q in pairs]
    writer = BendCsvWriter(out / "bend.csv", pairs, resume=resume)
    done = set(writer.frames_done) if resume else set()
    if resume and done:
        last = max(i for i in done if i < stop) if any(i < stop for i in done) else None
        if last is not None and (out / "frames" / f"{last:06d}.npz").exists():
            pipeline.restore(np.load(out / "frames" / f"{last:06d}.npz"))

    todo = [i for i in range(start, stop) if i not in done]
    todo_set = set(todo)
    stage_totals: dict[str, float] = {}
    statuses: dict[str, int] = {}
    stereo = {"frames": 0, "ms": 0.0}  # frames of this run whose cloud was reconstructed
    max_angle = {k: None for k in keys}
    n_done = 0
    bar = _Progress(len(todo), progress)
    cache = _ImageCache(dev)
    pipeline.warm_up()  # kernel compilation is start-up, not frame time
    loop_start = time.perf_counter()
    try:
        if todo:
            # one frame past the range: the last frame's flow uses its true successor when there is one,
            # so a frame's result does not depend on where the range ends (causal: frames <= t + 1)
            frames_iter = shot.read_ahead(todo[0], min(todo[-1] + 2, shot.n_frames), depth=config.run.read_ahead_frames)
            if config.stereo.enabled:
                frames_iter = _with_stereo(frames_iter, shot.rig, config.stereo, config.run.read_ahead_frames, todo_set)
            previous: FrameData | None = None
            current: FrameData | None = None
            for fd in frames_iter:
                if current is not None and current.index in todo_set:
                    _process(current, fd, pipeline, dev, writer, out, config, keys, stage_totals, statuses, max_angle, on_frame, cache, previous,
                             stereo)
                    n_done += 1
                    bar.update(n_done, n_done - statuses.get("ok", 0))
                    if n_done % config.run.checkpoint_frames == 0:
                        writer.close()
                        writer = BendCsvWriter(out / "bend.csv", pairs, resume=True)
                previous, current = current, fd
            if current is not None and current.index in todo_set:
                _process(current, previous, pipeline, dev, writer, out, config, keys, stage_totals, statuses, max_angle, on_frame, cache, None,
                         stereo)
                n_done += 1
                bar.update(n_done, n_done - statuses.get("ok", 0))
    finally:
        writer.close()
    elapsed = time.perf_counter() - loop_start
    n_ok = statuses.get("ok", 0)

    if resume and done:  # the summary covers every frame in bend.csv, earlier runs included
        from stickwarp.io import read_bend_csv

        rows = [r for r in read_bend_csv(out / "bend.csv") if start <= r["frame"] < stop]
        total = len(rows)
        ok_total = sum(r["status"] == "ok" for r in rows)
        for k in keys:
            vals = [r.get(f"angle_{k}_deg") for r in rows if r.get(f"angle_{k}_deg") is not None]
            max_angle[k] = max(vals) if vals else None
    else:
        total, ok_total = n_done, n_ok
    spf = elapsed / n_done if n_done else float("nan")
    result = RunResult(out, total, ok_total, max_angle, spf, dev,
                       {k: v / max(n_done, 1) for k, v in stage_totals.items()}, statuses)
    write_summary(out / "summary.json", frames=total, frames_ok=ok_total, max_angle_deg=max_angle,
                  seconds_per_frame=spf, device=dev, stage_ms_per_frame=result.stage_ms, statuses=statuses,
                  shot=str(Path(shot_dir).resolve()), frames_reconstructed=int(stereo["frames"]),
                  stereo_ms_per_frame=stereo["ms"] / stereo["frames"] if stereo["frames"] else None)
    if config.run.plot or config.run.overlay_video or config.run.recording:
        from stickwarp.viewer import write_views

        views = write_views(out, shot_dir, plot=config.run.plot, video=config.run.overlay_video and ok_total > 0,
                            recording=config.run.recording and ok_total > 0)
        result.views = views
        for name, what in views.items():
            if isinstance(what, str):
                log.info("%s %s", name, what)
    if total and ok_total == 0:
        reasons = ", ".join(f"{k} ({v})" for k, v in sorted(statuses.items(), key=lambda kv: -kv[1]))
        raise ShotFailedError(f"no frame of {shot_dir} could be processed: {reasons}; details in {out / 'log.txt'}")
    return result


def _process(fd: FrameData, nxt: FrameData | None, pipeline: Any, dev: str, writer: BendCsvWriter, out: Path,
             config: PipelineConfig, keys: list[str], stage_totals: dict[str, float], statuses: dict[str, int],
             max_angle: dict[str, float | None], on_frame: Callable[[Frame], None] | None, cache: _ImageCache,
             fallback: FrameData | None, stereo: dict[str, float]) -> None:
    frame = _make_frame(fd, nxt, dev, cache, fallback)
    if isinstance(fd, _StereoFrameData) and fd.cloud is not None:
        stereo["frames"] += 1
        stereo["ms"] += fd.stereo_ms
    for name, stage in pipeline.stages:
        if not frame.ok:
            break
        t0 = time.perf_counter()
        try:
            stage(frame)
        except (ShotFormatError, ValueError, RuntimeError, torch.cuda.OutOfMemoryError) as exc:
            frame.fail(f"{name}_error", f"{type(exc).__name__}: {exc}")
            _log_failure(out, frame, traceback.format_exc())
        if config.run.time_stages:
            if dev.startswith("cuda"):
                torch.cuda.synchronize(dev)
            ms = (time.perf_counter() - t0) * 1e3
            frame.stage_ms[name] = ms
            stage_totals[name] = stage_totals.get(name, 0.0) + ms
    if not frame.ok:
        pipeline.lost(frame)
        if frame.detail and "error" not in frame.status:
            _log_failure(out, frame, None)
    angles = frame.data.get("angles_deg") if frame.ok else None
    if angles is not None:
        angles = {k: float(v) for k, v in angles.items()}
        for k in keys:
            v = angles.get(k)
            if v is not None and math.isfinite(v) and (max_angle[k] is None or v > max_angle[k]):
                max_angle[k] = v
    statuses[frame.status] = statuses.get(frame.status, 0) + 1
    if on_frame is not None:
        on_frame(frame)
    writer.write_row(frame.index, frame.time_s, frame.status, angles if frame.ok else None)
    if config.run.write_meshes and frame.ok:
        _atomic_npz(out / "frames" / f"{frame.index:06d}.npz", **pipeline.frame_arrays(frame))


def _log_failure(out: Path, frame: Frame, tb: str | None) -> None:
    with open(out / "log.txt", "a", encoding="utf-8") as f:
        f.write(f"frame {frame.index}: {frame.status}: {frame.detail}\n")
        if tb:
            f.write(tb + "\n")
