"""Progress bars for the waits that last more than a few seconds (map builds, solves, DPD steps), with tqdm's
estimate; on a terminal only, so redirected logs and captured output stay clean (issue 23)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tqdm import tqdm

#: No bar for a wait shorter than this (seconds): most control steps and cached loads show nothing.
DELAY_S = 2.0


def progress(iterable: Iterable | None = None, *, desc: str, total: float | None = None, unit: str = "it",
             enabled: bool = True, **kwargs: Any) -> tqdm:
    """A tqdm bar on stderr, shown only if ``enabled``, stderr is a terminal (``disable=None``) and DELAY_S passed."""
    kwargs.setdefault("leave", False)
    return tqdm(iterable, desc=desc, total=total, unit=unit, delay=DELAY_S, disable=None if enabled else True,
                **kwargs)
