"""The emulated lab's parameters (ROS parameters and command line) and the assembly of its parts."""

from __future__ import annotations

from abf_ros.params import Param
from abf_ros.units import D_SIM
from sim_node.worlds.sde import SDEParams

_SDE = SDEParams()

#: The lab's field: ABF labs rotate at tens of Hz (a 1 kHz field cannot be streamed as set points).
LAB_FREQUENCY_HZ = 10.0

LAB_PARAMS: tuple[Param, ...] = (
    Param("geometry", "toy-bifurcation", "Capillary world on the chip: a name (retina, retina-small, "
          "toy-bifurcation) or a .npz file"),
    Param("seed", 0, "Random seed of the swimmer's noise (walker id = episode), camera noise and faults",
          (0, 2**31 - 1)),
    Param("episodes", 1, "Episodes before the lab stops and prints its summary", (1, 100_000)),
    Param("noise_D", D_SIM, "D of the SDE, simulation units (D_sim = 0.0123 in blood)", (0.0, 1000.0)),
    Param("swim_speed", _SDE.swim_speed, "ABF speed at the operating field (field_frequency, 3 mT), units of U_in",
          (0.0, 100.0)),
    Param("field_frequency", LAB_FREQUENCY_HZ, "Operating rotation frequency at which the ABF swims at "
          "swim_speed, Hz", (0.1, 1e4)),
    Param("step_out_frequency", 3 * LAB_FREQUENCY_HZ, "Step-out frequency at 3 mT, Hz", (0.1, 1e5)),
    Param("time_unit", 0.05, "Wall-clock seconds per simulation time unit: the chip's slow flow (0.05: U_in = 20 "
          "um/s with 1 unit = 1 um; the ABF then swims at 4 um/s)", (1e-4, 100.0)),
    Param("dt", _SDE.dt, "Physics step, simulation time units", (1e-4, 10.0)),
    Param("substeps", _SDE.substeps, "Euler-Maruyama substeps per physics step", (1, 1000)),
    Param("target_radius", _SDE.target_radius, "Success distance to the target, um", (1e-3, 1e4)),
    Param("t_max", _SDE.t_max, "Episode time limit, simulation time units", (1.0, 1e7)),
    Param("start_timeout", 60.0, "Wall seconds to wait for the field to come on before an episode is aborted",
          (0.1, 3600.0)),
    Param("coil_model", "helmholtz", "Coil calibration: the actuation matrix that gives B at the swimmer"),
    Param("amp_link", "tcp", "How the amplifier is reached: tcp (127.0.0.1:amp_port) or serial (a "
          "pseudo-terminal whose path is written to ready_file)", None, ("tcp", "serial")),
    Param("amp_port", 5600, "tcp port of the amplifier on 127.0.0.1 (0: any free one, see ready_file)",
          (0, 65535)),
    Param("amp_tau", 1e-3, "L/R time constant of each coil with its amplifier, s", (1e-7, 10.0)),
    Param("amp_latency", 0.0, "One-way latency of the amplifier link, s", (0.0, 10.0)),
    Param("amp_watchdog", 0.05, "The amplifier zeroes its currents after this long without a command, s",
          (1e-4, 10.0)),
    Param("drop_probability", 0.0, "Fault: share of amplifier packets lost", (0.0, 1.0)),
    Param("extra_delay", 0.0, "Fault: extra delay of every amplifier packet, s", (0.0, 10.0)),
    Param("fps", 30.0, "Camera frame rate, frames/s", (0.1, 1000.0)),
    Param("camera_latency", 0.0, "Time from a frame's capture to its publication, s", (0.0, 10.0)),
    Param("exposure_time", 0.01, "Exposure per frame (motion blur window), s", (0.0, 1.0)),
    Param("exposure", 1.0, "Scene gain (light and exposure): 1 as designed", (0.01, 100.0)),
    Param("blob_sigma", 1.5, "Width of the ABF's image (Gaussian sigma), um", (0.05, 100.0)),
    Param("read_noise", 0.01, "Camera read noise, share of full scale", (0.0, 1.0)),
    Param("lost_frame_probability", 0.0, "Fault: share of frames never published", (0.0, 1.0)),
    Param("ready_file", "", "Written (JSON: tcp port or serial path) once the amplifier listens; empty: none"),
)
