"""The emulated lab's configuration (ROS parameters and command line)."""

from __future__ import annotations

from dataclasses import dataclass

from abf_ros.params import Param, params_of, setting
from abf_ros.sde_params import SDEParams
from abf_ros.units import D_SIM

#: The lab's field: ABF labs rotate at tens of Hz (a 1 kHz field cannot be streamed as set points).
LAB_FREQUENCY_HZ = 10.0


@dataclass(frozen=True)
class LabConfig:
    """The chip, the swimmer's model (``sde.*``), the amplifier, the camera and the faults to inject."""

    geometry: str = setting("toy-bifurcation", "Capillary world on the chip: a name (retina, retina-small, "
                            "toy-bifurcation) or a .npz file")
    seed: int = setting(0, "Random seed of the swimmer's noise (walker id = episode), camera noise and faults", "",
                        (0, 2**31 - 1))
    episodes: int = setting(1, "Episodes before the lab stops and prints its summary", "", (1, 100_000))
    field_frequency: float = setting(LAB_FREQUENCY_HZ, "Operating rotation frequency at which the ABF swims at "
                                     "sde.swim_speed", "Hz", (0.1, 1e4))
    step_out_frequency: float = setting(3 * LAB_FREQUENCY_HZ, "Step-out frequency at 3 mT", "Hz", (0.1, 1e5))
    time_unit: float = setting(0.05, "Wall-clock seconds per simulation time unit: the chip's slow flow (0.05: U_in "
                               "= 20 um/s with 1 unit = 1 um; the ABF then swims at 4 um/s)", "s", (1e-4, 100.0))
    start_timeout: float = setting(60.0, "Wall seconds to wait for the field to come on before an episode is "
                                   "aborted", "s", (0.1, 3600.0))
    coil_model: str = setting("helmholtz", "Coil calibration: the actuation matrix that gives B at the swimmer")
    amp_link: str = setting("tcp", "How the amplifier is reached: tcp (127.0.0.1:amp_port) or serial (a "
                            "pseudo-terminal whose path is written to ready_file)", choices=("tcp", "serial"))
    amp_port: int = setting(5600, "tcp port of the amplifier on 127.0.0.1 (0: any free one, see ready_file)", "",
                            (0, 65535))
    amp_tau: float = setting(1e-3, "L/R time constant of each coil with its amplifier", "s", (1e-7, 10.0))
    amp_latency: float = setting(0.0, "One-way latency of the amplifier link", "s", (0.0, 10.0))
    amp_watchdog: float = setting(0.05, "The amplifier zeroes its currents after this long without a command", "s",
                                  (1e-4, 10.0))
    drop_probability: float = setting(0.0, "Fault: share of amplifier packets lost", "", (0.0, 1.0))
    extra_delay: float = setting(0.0, "Fault: extra delay of every amplifier packet", "s", (0.0, 10.0))
    fps: float = setting(30.0, "Camera frame rate", "frames/s", (0.1, 1000.0))
    camera_latency: float = setting(0.0, "Time from a frame's capture to its publication", "s", (0.0, 10.0))
    exposure_time: float = setting(0.01, "Exposure per frame (motion blur window)", "s", (0.0, 1.0))
    exposure: float = setting(1.0, "Scene gain (light and exposure): 1 as designed", "", (0.01, 100.0))
    blob_sigma: float = setting(1.5, "Width of the ABF's image (Gaussian sigma)", "um", (0.05, 100.0))
    read_noise: float = setting(0.01, "Camera read noise, share of full scale", "", (0.0, 1.0))
    lost_frame_probability: float = setting(0.0, "Fault: share of frames never published", "", (0.0, 1.0))
    ready_file: str = setting("", "Written (JSON: tcp port or serial path) once the amplifier listens; empty: none")
    sde: SDEParams = SDEParams(noise_D=D_SIM)
    """The swimmer's reduced-order model, at the blood noise level D_sim."""


LAB_PARAMS: tuple[Param, ...] = params_of(LabConfig)
