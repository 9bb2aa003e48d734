"""Running a check of the CUDA layout's lanes on CPU blocks, in a process of its own.

On CPU Warp runs a block as one thread unless ``wp.config.enable_cpu_blocks``; that flag changes how
every module is built, so a check that needs real blocks runs in a subprocess with it on, with a
kernel cache of its own (a module whose tile-reduction operator changed kept its old build in a
shared cache: Warp 1.20.1's module hash missed the operator's body)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

_PRELUDE = textwrap.dedent('''
    import sys
    import warp as wp
    wp.config.log_level = wp.LOG_ERROR
    wp.config.enable_cpu_blocks = True
    wp.init()
''')


def run_on_cpu_blocks(script: str, tmp_path: Path, *, paths: tuple[Path, ...] = (), marker: str = "ok",
                      timeout_s: float = 900.0) -> None:
    """Runs ``script`` (Python source; it prints ``marker`` when every check held) with CPU blocks on,
    ``paths`` ahead on its import path, and fails with the tail of its output otherwise. The script is
    written to a file under ``tmp_path`` (Warp reads a kernel's source)."""
    file = tmp_path / "cpu_blocks_check.py"
    file.write_text(_PRELUDE + "sys.path[:0] = " + repr([str(p) for p in paths]) + "\n" + textwrap.dedent(script))
    env = {**os.environ, "WARP_CACHE_PATH": str(tmp_path / "kernels")}
    done = subprocess.run([sys.executable, str(file)], capture_output=True, text=True, env=env,
                          cwd=Path(__file__).resolve().parents[1], timeout=timeout_s)
    assert done.returncode == 0 and done.stdout.strip().endswith(marker), done.stdout[-2000:] + done.stderr[-4000:]
