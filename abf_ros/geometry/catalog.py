"""Worlds by name: the default retinal network with its Stokes flow, built on first use and cached.

``get_world("retina")`` is what the SDE world and every command load by default. Built worlds are cached under
``$ABF_ROS_CACHE`` (default ``~/.cache/abf-ros``), keyed by a content hash of everything that determines them
(generator spec and version, solver config and version, file format), so a change to any of them builds anew
and an unchanged request loads in a second. A user's own worlds (``abf-pipeline`` ships them) live under
``$ABF_ROS_DATA`` (default ``~/.local/share/abf-ros``) in ``worlds/<name>.npz`` and load by that name.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

from abf_ros.errors import ConfigError, FlowError, GeometryError
from abf_ros.geometry.retina import RetinaSpec, place_target, retina_geometry
from abf_ros.geometry.world import FORMAT_VERSION, CapillaryFlow

#: The names get_world understands (besides a path to a saved .npz world).
WORLD_NAMES = ("retina", "retina-small", "toy-bifurcation")

#: Environment variable that overrides the cache directory.
CACHE_ENV = "ABF_ROS_CACHE"
#: Environment variable that overrides the user data directory (the user's worlds and policies).
DATA_ENV = "ABF_ROS_DATA"


def cache_dir() -> Path:
    """Where built worlds are kept: $ABF_ROS_CACHE, else ~/.cache/abf-ros."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "abf-ros").expanduser()


def data_dir() -> Path:
    """A user's own worlds and policies, kept (unlike the cache): $ABF_ROS_DATA, else $XDG_DATA_HOME/abf-ros,
    else ~/.local/share/abf-ros."""
    xdg = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(os.environ.get(DATA_ENV) or Path(xdg) / "abf-ros").expanduser()


def user_world_path(name: str) -> Path:
    """Where the user's world ``name`` lives (``get_world(name)`` loads it from there)."""
    return data_dir() / "worlds" / f"{name}.npz"


def content_hash(inputs: dict) -> str:
    """SHA-256 of the canonical JSON of ``inputs``: the cache key of the world they build."""
    return hashlib.sha256(json.dumps(inputs, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def retina_spec(name: str) -> RetinaSpec:
    """The RetinaSpec behind a catalogue name."""
    if name == "retina":
        return RetinaSpec()
    if name == "retina-small":
        return RetinaSpec.small()
    raise ConfigError("spec", name, "one of 'retina', 'retina-small'")


def build_retina(spec: RetinaSpec, config=None, progress: bool = False) -> CapillaryFlow:
    """Generate the network of ``spec``, solve its Stokes flow and place its target from that flow (no cache)."""
    from abf_ros.flow import StokesConfig, solve_world

    cfg = StokesConfig() if config is None else config
    t0 = time.perf_counter()
    world = retina_geometry(spec, progress=progress)
    t_geometry = time.perf_counter() - t0
    world = place_target(solve_world(world, cfg, progress=progress), spec)
    world.meta["provenance"]["content_hash"] = content_hash(_retina_inputs(spec, cfg))
    world.meta["provenance"]["seconds"] = {"geometry": t_geometry, "total": time.perf_counter() - t0}
    return world


def _retina_inputs(spec: RetinaSpec, cfg) -> dict:
    return {"kind": "retina", "spec": spec.to_dict(), "stokes": cfg.to_dict(), "format_version": FORMAT_VERSION}


def cached(inputs: dict, name: str, build: Callable[[], CapillaryFlow], progress: bool = False) -> CapillaryFlow:
    """Load the world keyed by ``inputs`` from the cache, or build, save and return it."""
    key = content_hash(inputs)
    path = cache_dir() / f"{name}-{key[:16]}.npz"
    if path.is_file():
        try:
            return CapillaryFlow.load(path)
        except GeometryError as e:  # a truncated or foreign file: rebuild it rather than fail forever
            print(f"rebuilding {path}: {e}", file=sys.stderr)
    if progress:
        print(f"building world {name!r} (first use; cached at {path})", file=sys.stderr)
    world = build()
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    world.save(tmp)
    os.replace(tmp, path)
    return world


def generated_world(spec: RetinaSpec, config=None, progress: bool = False) -> CapillaryFlow:
    """The network of ``spec`` with its Stokes flow and target, from the cache or built (and cached) now."""
    from abf_ros.flow import StokesConfig

    cfg = StokesConfig() if config is None else config
    return cached(_retina_inputs(spec, cfg), spec.name, lambda: build_retina(spec, cfg, progress), progress)


def get_world(spec: str = "retina", *, progress: bool = True) -> CapillaryFlow:
    """The world named ``spec``: a name in WORLD_NAMES, a path to a saved world (.npz), or the name of a user's
    world (``user_world_path``).

    "retina" is the default procedural network at the paper's size (576 x 528 x 24) with its Stokes flow,
    "retina-small" a 192 x 176 x 24 one for quick runs, "toy-bifurcation" the analytic Y of
    ``abf_ros.geometry.toy``. Networks are built on first use (about a minute for "retina") and cached; their
    default target sits in the cross-link of least net flow (``abf_ros.geometry.retina.place_target``).
    """
    if spec == "toy-bifurcation":
        from abf_ros.geometry.toy import bifurcation

        return bifurcation()
    if spec in ("retina", "retina-small"):
        return generated_world(retina_spec(spec), progress=progress)
    path = Path(spec).expanduser()
    if not (path.suffix == ".npz" or path.exists()) and user_world_path(spec).is_file():
        path = user_world_path(spec)
    if path.suffix == ".npz" or path.exists():
        world = CapillaryFlow.load(path)
        if world.meta.get("flow", "none") is None:
            raise FlowError(f"{path} holds a geometry without flow: run `abf-flow solve {path}` first")
        return world
    raise ConfigError("spec", spec, f"one of {', '.join(WORLD_NAMES)}, a path to a saved world (.npz) or a world "
                      f"of yours in {user_world_path('<name>')}")
