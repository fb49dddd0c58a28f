"""Helpers of the tests that run ``flexfence run`` as a subprocess."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def flexfence_command(*args: str) -> list[str]:
    """The command line of ``flexfence ARGS`` with this interpreter."""
    return [sys.executable, "-m", "flexfence.cli", *args]


def start_run(tmp_path: Path, data_dir: Path, *args: str) -> subprocess.Popen[str]:
    """A headless ``flexfence run`` of at most 60 s with ``args``, its output piped."""
    return subprocess.Popen(
        flexfence_command(
            "run", "--headless", "--json", "--seconds", "60", "--data-dir", str(data_dir), *args
        ),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
