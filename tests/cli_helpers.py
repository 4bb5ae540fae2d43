"""What the command-level tests share: running `wnm3d` as a program, fingerprinting output folders."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

WNM3D = [sys.executable, "-m", "wnm3d_cli.cli"]


def run(*args, check=True, **kw) -> subprocess.CompletedProcess:
    """`wnm3d ARGS...` in a subprocess; with `check`, a non-zero exit fails the test with its output."""
    proc = subprocess.run([*WNM3D, *map(str, args)], capture_output=True, text=True, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def digests(folder: Path, pattern: str = "*") -> dict[str, str]:
    """sha256 of every file under `folder` matching `pattern`, by relative path."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(Path(folder).rglob(pattern)) if p.is_file()
    }
