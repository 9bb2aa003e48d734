"""``stickwarp run SHOT --out OUT``: the whole pipeline over a shot folder."""

from __future__ import annotations

from pathlib import Path

import typer


def parse_frames(text: str | None) -> tuple[int, int] | None:
    """``"a:b"`` (either side may be empty; negatives count from the end) -> ``(a, b)``."""
    if text is None:
        return None
    parts = text.split(":")
    if len(parts) != 2:
        raise typer.BadParameter(f"expected START:STOP (e.g. 0:120, :50, 10:), got {text!r}", param_hint="--frames")
    try:
        start = int(parts[0]) if parts[0].strip() else 0
        stop = int(parts[1]) if parts[1].strip() else None
    except ValueError:
        raise typer.BadParameter(f"expected integers in START:STOP, got {text!r}", param_hint="--frames") from None
    return start, stop


def config_with_bend_mode(cfg, bend_mode: str | None):
    """``cfg`` (a :class:`~stickwarp.pipeline.PipelineConfig`) with ``--bend-mode`` applied, if given."""
    if bend_mode is None:
        return cfg
    import dataclasses

    from stickwarp.bendfit.config import BEND_MODES

    if bend_mode not in BEND_MODES:
        raise typer.BadParameter(f"expected one of {', '.join(BEND_MODES)}, got {bend_mode!r}", param_hint="--bend-mode")
    return dataclasses.replace(cfg, bendfit=dataclasses.replace(cfg.bendfit, mode=bend_mode))


def run(
    shot: Path = typer.Argument(..., help="shot folder (acquisition format v1)"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder for bend.csv, summary.json, frames/"),
    frames: str = typer.Option(None, "--frames", help="frame range START:STOP, e.g. 0:120"),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto"),
    config: Path = typer.Option(None, "--config", help="JSON or TOML file with any stage's parameters"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted run in the same --out"),
    bend_mode: str = typer.Option(None, "--bend-mode",
                                  help="physical (default: the fit of how a shot loads the stick) or thesis (the quadratic)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no progress bar"),
) -> None:
    """Measure the bend of the stick in every frame of a shot."""
    from stickwarp.pipeline import load_config, run_shot

    cfg = config_with_bend_mode(load_config(config), bend_mode)
    result = run_shot(shot, out, config=cfg, device=device, frames=parse_frames(frames),
                      resume=resume, progress=not quiet)
    peaks = ", ".join(f"{k.replace('_', '-')} {v:.2f} deg" if v is not None else f"{k}: -" for k, v in result.max_angle_deg.items())
    typer.echo(f"{result.frames_ok}/{result.frames} frames ok on {result.device}, "
               f"{result.seconds_per_frame * 1e3:.1f} ms per frame; peak {peaks}")
    typer.echo(f"results in {out} (bend.csv, summary.json)")


def register(app: typer.Typer) -> None:
    app.command("run")(run)
