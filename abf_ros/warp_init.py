"""Warp set up in one place for every user: no banner on stdout, and no CUDA-driver warning unless a GPU was asked
for (issue 23). Importing this module configures Warp; call ``init(device)`` before Warp's first use."""

from __future__ import annotations

import os
import sys
import tempfile

import warp as wp

wp.config.log_level = wp.LOG_WARNING  # the banner and module-load lines are INFO, on stdout (1.19 ignores .quiet)
wp.config.quiet = True  # the same for Warp < 1.19

#: What Warp's native code prints on fd 2 when it finds no CUDA driver, on every process of a CPU-only machine.
NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"

_done = False


def init(device: object = None) -> None:
    """Initialise Warp for ``device`` (None: the CPU), once.

    Warp 1.19 has no option to skip its CUDA driver probe (wp.init always runs the native cuda_init), so for a
    CPU request fd 2 is caught around the first wp.init and everything but the no-driver line is passed on."""
    global _done
    if _done:
        return
    _done = True
    if str(device).startswith("cuda"):
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        lines = caught.read().decode(errors="replace").splitlines(keepends=True)
    sys.stderr.write("".join(line for line in lines if NO_DRIVER not in line))
