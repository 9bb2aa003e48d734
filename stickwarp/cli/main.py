"""The ``stickwarp`` command line: one module per command, registered here.

Each command module exposes ``register(app: typer.Typer) -> None``. Errors meant for people
(bad input files, unknown devices) end the program with a one-line message and exit code 2,
never a traceback.
"""

from __future__ import annotations

import importlib
import sys

import typer

from stickwarp.device import DeviceError
from stickwarp.io.errors import ShotFormatError

COMMAND_MODULES = ["demo", "synth", "run", "batch", "view"]

app = typer.Typer(
    name="stickwarp",
    help="Hockey-stick bending from synchronised high-speed stereo video.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

for _name in COMMAND_MODULES:
    try:
        importlib.import_module(f"stickwarp.cli.{_name}").register(app)
    except ModuleNotFoundError as exc:  # a command whose module is not written yet
        if exc.name != f"stickwarp.cli.{_name}":
            raise


def _usage_errors() -> tuple[type, ...]:
    """Click's usage-error base classes: typer >= 0.29 ships its own copy of click."""
    import click

    bases = [click.ClickException]
    try:
        from typer._click.exceptions import ClickException

        bases.append(ClickException)
    except ImportError:
        pass
    return tuple(bases)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script; returns the exit code."""
    import warp as wp

    wp.config.log_level = wp.LOG_ERROR  # Warp's start-up banner and CPU-only warning are noise here
    try:
        # non-standalone click returns a command's typer.Exit code instead of raising it
        code = app(args=argv, standalone_mode=False)
    except (ShotFormatError, DeviceError, FileNotFoundError) as exc:
        print(f"stickwarp: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        from stickwarp.pipeline.loop import ShotFailedError

        if not isinstance(exc, ShotFailedError):
            raise
        print(f"stickwarp: error: {exc}", file=sys.stderr)
        return 3
    except typer.Exit as exc:
        return exc.exit_code
    except typer.Abort:
        print("stickwarp: aborted", file=sys.stderr)
        return 130
    except Exception as exc:  # usage errors arrive here in non-standalone mode
        if isinstance(exc, _usage_errors()):
            exc.show()
            return exc.exit_code
        raise
    return code if isinstance(code, int) else 0


if __name__ == "__main__":
    raise SystemExit(main())
