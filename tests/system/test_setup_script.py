"""scripts/setup.sh refuses an unsupported Python in its first second, and nothing in it is tied to cp311."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_an_unsupported_python_is_refused_at_once(tmp_path):
    fake = tmp_path / "python3.10"
    fake.write_text(f"#!/bin/sh\nexec {sys.executable} -c 'print(\"3.10\")'\n")
    fake.chmod(0o755)
    for py, expected in ((str(fake), "Python 3.10"), (str(tmp_path / "none"), "is not a Python interpreter")):
        t0 = time.monotonic()
        out = subprocess.run([str(ROOT / "scripts/setup.sh")], capture_output=True, text=True, timeout=30,
                             env={**os.environ, "PYTHON": py})
        assert time.monotonic() - t0 < 1.0
        assert out.returncode == 2 and expected in out.stderr and "set PYTHON=python3.12" in out.stderr, out.stderr


def test_the_interface_build_names_no_python_version():
    text = (ROOT / "scripts/build_interfaces.sh").read_text()
    assert "cp311" not in text and "python3.11" not in text
