"""The live view's settings (``abf-run --live``), apart from abf_app.live so that abf-run without --live does not
import Rerun and foxglove-sdk (half a second at start-up)."""

from __future__ import annotations

from dataclasses import dataclass

from abf_ros.params import Param, check_settings, params_of, setting


@dataclass(frozen=True)
class LiveConfig:
    rate_hz: float = setting(10.0, "Most drawings per second of wall-clock time (Rerun still gets every pose, in "
                             "batches; Foxglove and RViz get the latest)", "Hz", (0.1, 1000.0))
    rerun_url: str = setting("", "A running Rerun viewer or server to stream to, e.g. rerun+http://127.0.0.1:9876/"
                             "proxy (empty: start one on 127.0.0.1)")
    rerun_port: int = setting(0, "Port of the Rerun viewer started on 127.0.0.1 (0: a free one)", range=(0, 65535))
    foxglove_port: int = setting(8765, "Port of the Foxglove WebSocket server on 127.0.0.1 (0: a free one); Foxglove "
                                 "connects to ws://127.0.0.1:PORT", range=(0, 65535))

    def __post_init__(self) -> None:
        check_settings(self)


LIVE_PARAMS: tuple[Param, ...] = params_of(LiveConfig, "live.")
