"""The coil driver's parameters (one table for ROS parameters and the command line) and its assembly."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from abf_ros.coils import coil_model
from abf_ros.params import Param, params_of, setting
from coil_node.backends import BACKENDS, AmplifierBackend, make_backend
from coil_node.driver import CoilDriver, CoilDriverConfig, CoilLimits


@dataclass(frozen=True)
class CoilConfig:
    """The coil driver's amplifier link, limits, timeouts and clock."""

    backend: str = setting("tcp", "Amplifier backend: serial (pyserial, abf_ros.amplifier.protocol), tcp (the "
                           "same protocol on a socket) or emulated (the emulated lab's amplifier in this process)",
                           choices=BACKENDS)
    device: str = setting("", "serial only: the port, e.g. /dev/ttyUSB0 or a pseudo-terminal /dev/pts/N")
    baud: int = setting(115200, "serial only: baud rate", "", (1200, 4_000_000))
    host: str = setting("127.0.0.1", "tcp only: the amplifier's address (loopback unless a lab network is set up)")
    port: int = setting(5600, "tcp only: the amplifier's port", "", (1, 65535))
    coil_model: str = setting("helmholtz", "Coil calibration (as the field node's): its coil names, order and "
                              "ratings")
    rate_hz: float = setting(200.0, "Ticks per second: one SET (the heartbeat) and one measurement each", "Hz",
                             (1.0, 5000.0))
    max_current: float = setting(0.0, "Per-coil current limit (0: the calibration's rating)", "A", (0.0, 1e4))
    max_slew: float = setting(0.0, "Per-coil slew limit (0: the calibration's V/L)", "A/s", (0.0, 1e9))
    resistance: float = setting(1.0, "Winding resistance per coil (for the power limit)", "ohm", (1e-6, 1e6))
    max_power: float = setting(100.0, "Total power limit sum R I^2", "W", (1e-6, 1e7))
    input_timeout: float = setting(0.05, "No set point on /field/coils for this long: currents slew to zero", "s",
                                   (1e-4, 100.0))
    link_timeout: float = setting(0.1, "No measurement from the amplifier for this long: zero and latch LINK_LOST",
                                  "s", (1e-4, 100.0))
    fault_tolerance: float = setting(0.25, "How far a measured current may stray from its set points", "A",
                                     (1e-6, 1e4))
    fault_time: float = setting(0.05, "Window over which the driver trips (latched) when half the measurements "
                                "stray", "s", (0.0, 100.0))
    start_enabled: bool = setting(False, "Follow set points from the start; otherwise only after ~/enable")
    time_source: str = setting("wall", "The clock /field/coils stamps are checked against (msgs_schema.contract."
                               "TIME_RULE): wall, the system clock; sim, the simulator's /clock",
                               choices=("wall", "sim"))


COIL_PARAMS: tuple[Param, ...] = params_of(CoilConfig)


def build_driver(values: dict, t_s: float) -> CoilDriver:
    model = coil_model(str(values["coil_model"]))
    cur = float(values["max_current"])
    slew = float(values["max_slew"])
    limits = CoilLimits(max_current_a=np.minimum(model.max_current_a, cur) if cur > 0 else model.max_current_a,
                        max_slew_a_s=np.minimum(model.max_slew_a_s, slew) if slew > 0 else model.max_slew_a_s,
                        resistance_ohm=np.full(model.n_coils, float(values["resistance"])),
                        max_power_w=float(values["max_power"]))
    config = CoilDriverConfig(input_timeout_s=float(values["input_timeout"]),
                              link_timeout_s=float(values["link_timeout"]),
                              fault_tolerance_a=float(values["fault_tolerance"]),
                              fault_time_s=float(values["fault_time"]), start_enabled=bool(values["start_enabled"]))
    return CoilDriver(model.coil_names, limits, config, t_s)


def build_backend(values: dict, n_coils: int) -> AmplifierBackend:
    return make_backend(str(values["backend"]), n_coils, device=str(values["device"]), baud=int(values["baud"]),
                        host=str(values["host"]), port=int(values["port"]))
