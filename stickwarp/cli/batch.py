"""``stickwarp batch SHOT... --out OUT``: many shots in one process, one result folder each."""

from __future__ import annotations

from pathlib import Path

import typer

from stickwarp.cli.run import config_with_bend_mode, parse_frames


def batch(
    shots: list[Path] = typer.Argument(..., help="shot folders, or folders of shot folders"),
    out: Path = typer.Option(..., "--out", "-o", help="output folder: one subfolder per shot, batch.csv, batch.json"),
    frames: str = typer.Option(None, "--frames", help="frame range START:STOP of every shot, e.g. 0:120"),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto"),
    config: Path = typer.Option(None, "--config", help="JSON or TOML file with any stage's parameters (all shots)"),
    resume: bool = typer.Option(False, "--resume", help="continue an interrupted batch in the same --out"),
    bend_mode: str = typer.Option(None, "--bend-mode",
                                  help="physical (default: the fit of how a shot loads the stick) or thesis (the quadratic)"),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="no per-shot lines"),
) -> None:
    """Measure the bend in every frame of many shots; a shot that fails is recorded and the rest go on."""
    from stickwarp.pipeline import load_config
    from stickwarp.pipeline.batch import find_shots, run_batch

    cfg = config_with_bend_mode(load_config(config), bend_mode)
    paths = find_shots(shots)  # bad paths end here, before any work
    n = len(paths)
    done = [0]

    def on_shot(rec) -> None:
        done[0] += 1
        if quiet:
            return
        if rec.status == "ok":
            peaks = ", ".join(f"{k} {v:.2f}" if v is not None else f"{k} -" for k, v in rec.max_angle_deg.items())
            typer.echo(f"[{done[0]}/{n}] {rec.shot}: {rec.frames_ok}/{rec.frames} frames ok, "
                       f"{rec.seconds_per_frame * 1e3:.1f} ms/frame, peak deg {peaks}")
        else:
            typer.echo(f"[{done[0]}/{n}] {rec.shot}: failed: {rec.message}", err=True)

    result = run_batch(paths, out, config=cfg, device=device, frames=parse_frames(frames), resume=resume,
                       on_shot=on_shot)
    typer.echo(f"{len(result.shots) - len(result.failed)}/{len(result.shots)} shots done on {result.device} in "
               f"{result.wall_s:.1f} s ({result.shots_per_hour:.0f} shots/hour); records in {out / 'batch.csv'}")
    if result.failed:
        names = ", ".join(s.shot for s in result.failed)
        typer.echo(f"stickwarp: {len(result.failed)} shot(s) failed: {names} (reasons in batch.csv)", err=True)
        raise typer.Exit(3)


def register(app: typer.Typer) -> None:
    app.command("batch")(batch)
