"""Many shots in one process: the high-throughput use of the pipeline.

A batch runs :func:`~stickwarp.pipeline.run_shot` on each shot in turn, in one process, so the
Warp modules are compiled and loaded once, the CUDA context and Torch start once, and only the
per-shot state (template, solvers, background model) is allocated per shot. A shot that cannot be
processed is recorded with its reason and the batch goes on. After every shot the batch's own
``batch.csv`` and ``batch.json`` are rewritten atomically, so an interrupted batch leaves a
consistent record and ``resume`` continues where it stopped.
"""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from stickwarp.io import ShotFormatError
from stickwarp.pipeline.config import PipelineConfig
from stickwarp.pipeline.loop import RunResult, ShotFailedError, run_shot

__all__ = ["ShotRecord", "BatchResult", "find_shots", "run_batch", "BATCH_CSV_COLUMNS"]

BATCH_CSV_COLUMNS = ("shot", "status", "frames", "frames_ok", "seconds_per_frame", "wall_s", "max_angle_deg", "out", "message")


@dataclass
class ShotRecord:
    """One shot of a batch.

    Attributes:
        shot: the shot's name (its folder's name; made unique within the batch).
        path: the shot folder.
        out: its output folder (``<batch out>/<shot>``).
        status: ``ok`` (every frame processed, some may be marked failed in ``bend.csv``),
            ``failed`` (no frame could be processed, or the shot could not be read) or ``pending``.
        frames, frames_ok: the run's frame counts.
        max_angle_deg: the run's peak angle per marker pair (``{"A_B": 23.6, ...}``).
        seconds_per_frame: the frame loop's wall time per frame (start-up excluded).
        wall_s: the whole shot's wall time, start-up (template, kernels) included.
        message: why a failed shot failed, for people.
    """

    shot: str
    path: str
    out: str
    status: str = "pending"
    frames: int = 0
    frames_ok: int = 0
    max_angle_deg: dict[str, float | None] = field(default_factory=dict)
    seconds_per_frame: float | None = None
    wall_s: float | None = None
    message: str = ""


@dataclass
class BatchResult:
    """What a batch produced (also written to ``batch.json``)."""

    out_dir: Path
    device: str
    shots: list[ShotRecord]
    wall_s: float

    @property
    def failed(self) -> list[ShotRecord]:
        return [s for s in self.shots if s.status == "failed"]

    @property
    def shots_per_hour(self) -> float:
        done = [s for s in self.shots if s.status != "pending"]
        return len(done) / self.wall_s * 3600.0 if self.wall_s > 0 else float("nan")


def find_shots(paths: Iterable[str | Path]) -> list[Path]:
    """The shot folders named by ``paths``.

    Each path is a shot folder (it holds ``acquisition.json``) or a folder of shot folders (its
    direct children that hold one, in name order).

    Raises:
        ShotFormatError: a path that does not exist or holds no shot.
    """
    shots: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if (path / "acquisition.json").is_file():
            shots.append(path)
            continue
        if not path.is_dir():
            raise ShotFormatError(path, "shot", "a shot folder (with acquisition.json) or a folder of shot folders", "no such folder")
        children = sorted(p for p in path.iterdir() if (p / "acquisition.json").is_file())
        if not children:
            raise ShotFormatError(path, "shot", "a shot folder (with acquisition.json) or a folder of shot folders",
                                  "no acquisition.json in it or in its subfolders")
        shots.extend(children)
    return shots


def _unique_names(shots: list[Path]) -> list[str]:
    names, seen = [], {}
    for s in shots:
        base = s.resolve().name
        n = seen.get(base, 0)
        seen[base] = n + 1
        names.append(base if n == 0 else f"{base}-{n + 1}")
    return names


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_record(out: Path, device: str, records: list[ShotRecord], wall_s: float) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(BATCH_CSV_COLUMNS)
    for r in records:
        angles = ";".join(f"{k}={v:.4f}" if v is not None else f"{k}=" for k, v in r.max_angle_deg.items())
        w.writerow([r.shot, r.status, r.frames, r.frames_ok,
                    "" if r.seconds_per_frame is None else f"{r.seconds_per_frame:.6f}",
                    "" if r.wall_s is None else f"{r.wall_s:.3f}", angles, r.out, r.message])
    _atomic_write(out / "batch.csv", buf.getvalue())
    done = [r for r in records if r.status != "pending"]
    doc = {
        "format": "stickwarp-batch/1",
        "device": device,
        "shots": len(records),
        "shots_done": len(done),
        "shots_failed": sum(r.status == "failed" for r in records),
        "wall_s": round(wall_s, 3),
        "shots_per_hour": round(len(done) / wall_s * 3600.0, 3) if wall_s > 0 and done else None,
        "records": [asdict(r) for r in records],
    }
    _atomic_write(out / "batch.json", json.dumps(doc, indent=2) + "\n")


def run_batch(
    shots: Iterable[str | Path],
    out_dir: str | Path,
    *,
    config: PipelineConfig | None = None,
    device: str = "auto",
    frames: tuple[int, int] | None = None,
    resume: bool = False,
    progress: bool = False,
    on_shot: Callable[[ShotRecord], None] | None = None,
) -> BatchResult:
    """Runs the pipeline over many shots, one after the other, in this process.

    Args:
        shots: shot folders, or folders of shot folders (see :func:`find_shots`).
        out_dir: the batch's output folder: one subfolder per shot (``bend.csv``, ``summary.json``
            ... as ``stickwarp run`` writes them) and ``batch.csv`` / ``batch.json``.
        config: every stage's parameters, the same for all shots.
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto``.
        frames: ``(start, stop)`` half-open frame range of every shot; ``None`` for all.
        resume: keep what an interrupted batch in the same ``out_dir`` finished: each shot's run
            resumes (a finished shot costs only its start-up).
        progress: per-frame progress lines on stderr.
        on_shot: called with each finished shot's record.

    Returns:
        The batch's records. A shot that fails (unreadable, or no frame processed) is recorded
        with ``status == "failed"`` and its message; the others still run.
    """
    from stickwarp.device import resolve_device

    paths = find_shots(shots)
    dev = resolve_device(device)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    records = [ShotRecord(shot=name, path=str(p), out=str(out / name)) for name, p in zip(_unique_names(paths), paths)]
    t0 = time.perf_counter()
    _write_record(out, dev, records, 0.0)
    for rec in records:
        t_shot = time.perf_counter()
        try:
            result: RunResult = run_shot(rec.path, rec.out, config=config, device=dev, frames=frames,
                                         resume=resume, progress=progress)
        except (ShotFormatError, ShotFailedError, FileNotFoundError) as exc:
            rec.status, rec.message = "failed", str(exc)
        except Exception as exc:  # noqa: BLE001 - one shot's bug must not end a night's batch
            rec.status, rec.message = "failed", f"{type(exc).__name__}: {exc}"
        else:
            rec.status = "ok"
            rec.frames, rec.frames_ok = result.frames, result.frames_ok
            rec.max_angle_deg = dict(result.max_angle_deg)
            rec.seconds_per_frame = result.seconds_per_frame
        rec.wall_s = time.perf_counter() - t_shot
        _write_record(out, dev, records, time.perf_counter() - t0)
        if on_shot is not None:
            on_shot(rec)
    return BatchResult(out_dir=out, device=dev, shots=records, wall_s=time.perf_counter() - t0)
