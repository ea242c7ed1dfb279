"""The simulator's side of the closed loop, without ROS: episodes and the control-step clock.

The node (``sim_node/node.py``) only moves messages in and out of a ``SimLoop``; which command answers which pose
is ``sim_node.lockstep``'s to say. A ``SimLoop`` owns the simulation clock: step k has stamp t_k = k * dt exactly
(integer nanoseconds), it advances the world over [t_k, t_k + dt] with the field command that answers the pose
stamped t_k, and it decides when an episode ends (within target_radius of the target: reached; at t_max: timed
out). Worlds plug in through ``LoopWorld``, so the
SDE world, the DPD world and, later, a hardware bridge are interchangeable.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from abf_ros.errors import ConfigError
from abf_ros.field import RotatingField
from abf_ros.geometry.world import CapillaryFlow
from abf_ros.periodic import minimum_image
from abf_ros.units import CLOCK_SPAN_S, UnitSystem


class LoopWorld(Protocol):
    """What the loop needs of a world; positions in simulation length units."""

    def reset(self, episode: int, start: np.ndarray) -> None: ...

    def advance(self, command: RotatingField | None, t0_s: float, duration_s: float) -> None:
        """Integrate over [t0, t0 + duration] (seconds simulated, from 0 whatever the clock origin; the command's
        times on the same scale) under ``command`` (None: field off)."""
        ...

    @property
    def position(self) -> np.ndarray: ...

    @property
    def orientation(self) -> np.ndarray:
        """Unit quaternion (x, y, z, w) of the body frame (helix axis = body x)."""
        ...

    @property
    def reached(self) -> bool:
        """True once the world saw the swimmer within target_radius (during the last advance)."""
        ...

    def describe(self, control_step_s: float) -> str:
        """One line for the log at start: what is simulated, and what one control step costs."""
        ...


class CheckpointableWorld(LoopWorld, Protocol):
    """A world whose state can outlive the process (the DPD world: runs longer than one sitting)."""

    def save_state(self, path: str, loop_state: dict) -> None:
        """Write the world's state and ``loop_state`` (JSON-able) to ``path`` atomically."""
        ...

    def load_state(self, path: str) -> dict:
        """Take the state saved at ``path``; returns the ``loop_state`` saved with it."""
        ...


@dataclass(frozen=True)
class LoopCheckpoint:
    """Where and how often a ``SimLoop`` saves itself and its world, so a stopped run resumes where it was."""

    path: str
    every: int = 1
    """Control steps between checkpoints (and one when the run ends)."""

    def __post_init__(self) -> None:
        if not self.path:
            raise ConfigError("checkpoint path", self.path, "a file path")
        if self.every < 1:
            raise ConfigError("checkpoint every", self.every, "an integer >= 1 (control steps)")


@dataclass
class Event:
    """An episode event for /abf/episode."""

    episode: int
    outcome: str
    t_ns: int
    elapsed_s: float
    distance: float
    """Distance to the target, simulation length units."""
    steps: int
    reason: str = ""
    """Why the run stopped, for an aborted one."""


@dataclass
class SimLoop:
    world: LoopWorld
    flow: CapillaryFlow
    dt: float
    """Control step, simulation time units."""
    t_max: float
    """Episode time limit, simulation time units."""
    target_radius: float
    episodes: int = 1
    units: UnitSystem = field(default_factory=UnitSystem)
    starts: list[np.ndarray] | None = None
    """Start position per episode (simulation units); default: the flow's inlet."""
    checkpoint: LoopCheckpoint | None = None
    """Save the run every so many control steps (the world must be a ``CheckpointableWorld``); ``resume``."""
    clock_origin_ns: int = 0
    """The clock's reading at step 0: stamps are this plus the time simulated, which the world sees alone."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError("episodes", self.episodes, "an integer >= 1")
        self.dt_ns = int(round(self.dt * self.units.time_s * 1e9))
        if self.dt_ns <= 0:
            raise ConfigError("dt", self.dt, "a control step of at least 1 ns of physical time")
        self.max_steps = int(np.ceil(self.t_max / self.dt - 1e-9))
        if self.episodes * self.max_steps * self.dt_ns >= CLOCK_SPAN_S * 1_000_000_000:
            raise ConfigError("episodes", self.episodes, f"at most {CLOCK_SPAN_S} s of simulated time in a run "
                              f"(episodes x t_max; nodes refuse a /clock beyond it): fewer than "
                              f"{CLOCK_SPAN_S * 1_000_000_000 // (self.max_steps * self.dt_ns)} episodes")
        self.k = 0  # global step counter: the clock never goes back, across episodes too
        self.episode = -1
        self.episode_start_k = 0
        self.finished = False
        self.outcomes: list[Event] = []
        if self.checkpoint is not None and not hasattr(self.world, "save_state"):
            raise ConfigError("checkpoint", self.checkpoint.path, f"a world that can save its state (the DPD world), "
                                                                  f"not {type(self.world).__name__}")

    # -- time ---------------------------------------------------------------------------------------------
    @property
    def t_ns(self) -> int:
        """The simulation clock: the stamp of the current pose."""
        return self.clock_origin_ns + self.k * self.dt_ns

    @property
    def steps_in_episode(self) -> int:
        return self.k - self.episode_start_k

    # -- state for publishing --------------------------------------------------------------------------------
    def pose_si(self) -> tuple[np.ndarray, np.ndarray]:
        """(position in metres, orientation quaternion xyzw)."""
        return self.world.position * self.units.length_m, self.world.orientation

    def target_si(self) -> np.ndarray:
        return self.flow.target * self.units.length_m

    def distance(self) -> float:
        g = self.flow.grid
        return float(np.linalg.norm(minimum_image(self.world.position - self.flow.target, g.lengths, g.periodic)))

    # -- episodes ------------------------------------------------------------------------------------------
    def start_next(self) -> Event:
        self.episode += 1
        self.episode_start_k = self.k
        start = self.flow.inlet if self.starts is None else self.starts[self.episode % len(self.starts)]
        self.world.reset(self.episode, np.asarray(start, dtype=float))
        return self._event("started")

    def _event(self, outcome: str, reason: str = "") -> Event:
        ev = Event(self.episode, outcome, self.t_ns, self.steps_in_episode * self.dt * self.units.time_s,
                   self.distance(), self.steps_in_episode, reason)
        if outcome != "started":
            self.outcomes.append(ev)
        return ev

    def advance(self, command: RotatingField | None) -> list[Event]:
        """One control step under ``command``; returns the episode events it caused (end, next start)."""
        if self.finished:
            return []
        self.world.advance(command, self.k * self.dt_ns / 1e9, self.dt_ns / 1e9)
        self.k += 1
        events = self._after_step()
        if self.checkpoint is not None and (self.finished or self.k % self.checkpoint.every == 0):
            self._save()
        return events

    def _after_step(self) -> list[Event]:
        if self.world.reached:
            end = self._event("reached")
        elif self.steps_in_episode >= self.max_steps:
            end = self._event("timed_out")
        else:
            return []
        if self.episode + 1 >= self.episodes:
            self.finished = True
            return [end]
        return [end, self.start_next()]

    def resume(self) -> bool:
        """Continue from the checkpoint file if there is one (True), else leave the run unstarted (False)."""
        if self.checkpoint is None or not os.path.exists(self.checkpoint.path):
            return False
        state = self.world.load_state(self.checkpoint.path)
        if state["finished"]:
            raise ConfigError("checkpoint", self.checkpoint.path, f"the checkpoint of an unfinished run (this one "
                                                                  f"ended after {len(state['outcomes'])} episodes; "
                                                                  f"remove it or name another file to start anew)")
        if state["dt_ns"] != self.dt_ns:
            raise ConfigError("checkpoint dt_ns", state["dt_ns"], f"this run's control step, {self.dt_ns} ns")
        self.k, self.episode, self.episode_start_k = state["k"], state["episode"], state["episode_start_k"]
        self.outcomes = [Event(**e) for e in state["outcomes"]]
        return True

    def _save(self) -> None:
        state = {"k": self.k, "episode": self.episode, "episode_start_k": self.episode_start_k,
                 "dt_ns": self.dt_ns, "finished": self.finished, "outcomes": [asdict(e) for e in self.outcomes]}
        self.world.save_state(self.checkpoint.path, state)

    def abort(self, reason: str) -> Event | None:
        """End the run now for ``reason`` (the loop broke: no answer arrived, Ctrl-C, ...); None if no episode had
        started (nothing to end)."""
        self.finished = True
        return self._event("aborted", reason) if self.episode >= 0 else None

    def summary(self) -> dict:
        """The run's outcome, as printed by abf-run and stored in the recording's metadata."""
        reached = [e for e in self.outcomes if e.outcome == "reached"]
        return {
            "episodes": len(self.outcomes),
            "reached": len(reached),
            "success_rate": len(reached) / max(1, len(self.outcomes)),
            "time_to_target_s": [e.elapsed_s for e in reached],
            "outcomes": [{"episode": e.episode, "outcome": e.outcome, "elapsed_s": e.elapsed_s,
                          "distance_to_target": e.distance, "steps": e.steps, **({"reason": e.reason} if e.reason
                                                                                  else {})} for e in self.outcomes],
        }
