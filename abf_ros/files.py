"""Files that a kill in the middle of writing them must not destroy (worlds, checkpoints)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def write_aside(path: str | Path, write: Callable[[BinaryIO], object]) -> Path:
    """``write(file)`` into ``path``.part, then rename it to ``path``: a kill mid-write keeps the previous file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        write(f)
    tmp.replace(path)
    return path
