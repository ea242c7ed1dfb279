"""A learned policy as a small file, and the loader ``policy_node.policies.load_policy`` calls for ``*.pt``.

The file (``torch.save`` of plain tensors, lists and numbers; a few tens of kB) holds:
  format, format_version    "abf-ros/vracer-policy", 1
  state_dict                the network's weights, with the observation normalisation (centre, half_length)
  hidden                    hidden layer widths
  observation               {"centre": [3], "half_length": [3]}: s = (x - centre) / half_length, per axis
  config                    the VRacerConfig of the training run (VRacerConfig.to_dict())
  world                     {"name", "hash", "fingerprint"}: the network it was trained on (see ``world_identity``)
  metrics                   final or best evaluation metrics of the run
Acting is deterministic: the direction is the policy mean mu(s); the environment normalises it.
"""

from __future__ import annotations

import hashlib
import pickle
import re
from pathlib import Path

import numpy as np
import torch

from abf_ros.errors import ConfigError
from abf_ros.geometry.world import CapillaryFlow
from policy_node.rl.config import VRacerConfig
from policy_node.rl.network import PolicyValueNet

FORMAT = "abf-ros/vracer-policy"
FORMAT_VERSION = 1
SHIPPED_DIR = Path(__file__).resolve().parents[1] / "data"
"""Where the learned policies that ship with abf-ros live, one ``<world name>-vracer.pt`` per world (a user's own
are looked for first, in ``user_policy_dir()``)."""


FINGERPRINT_RTOL = 1e-4
"""Relative tolerance of a world fingerprint match: far above the last-bit differences of a Stokes solve on another
CPU, far below what a rebuilt network or a moved target changes."""


def world_fingerprint(flow: CapillaryFlow) -> list[float]:
    """Moments of the SDF and the velocity, the grid's shape and spacing, the inlet and the target (float64)."""
    g = flow.grid
    sdf, u = flow.sdf.astype(np.float64), flow.velocity.astype(np.float64)
    return [*map(float, g.shape), float(g.spacing), float(sdf.mean()), float(np.abs(sdf).mean()),
            *map(float, u.mean(axis=(0, 1, 2))), float(np.abs(u).mean()), float((u * u).mean()),
            *map(float, flow.inlet), *map(float, flow.target)]


def world_identity(flow: CapillaryFlow) -> dict:
    """Name, content hash (sha256 of SDF, velocity, inlet and target, first 16 hex digits: exact, for the record)
    and fingerprint (``world_fingerprint``: what a policy file is checked against, to FINGERPRINT_RTOL, so that the
    same network built on another machine still matches)."""
    h = hashlib.sha256()
    for a in (flow.sdf, flow.velocity, flow.inlet.astype(np.float64), flow.target.astype(np.float64)):
        h.update(np.ascontiguousarray(a).tobytes())
    return {"name": flow.name, "hash": h.hexdigest()[:16], "fingerprint": world_fingerprint(flow)}


def same_world(saved: dict, ident: dict) -> bool:
    """Whether a policy file's world entry matches ``world_identity`` of a world (files without a fingerprint,
    written before it existed, by their exact hash)."""
    if "fingerprint" not in saved:
        return saved["hash"] == ident["hash"]
    a, b = np.asarray(saved["fingerprint"]), np.asarray(ident["fingerprint"])
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=FINGERPRINT_RTOL, atol=1e-9))


def save_policy(path: str | Path, net: PolicyValueNet, config: VRacerConfig, flow: CapillaryFlow,
                metrics: dict) -> Path:
    """Write a learned-policy file (atomically: a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "state_dict": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "hidden": list(net.hidden),
        "observation": {"centre": net.centre.tolist(), "half_length": net.half_length.tolist()},
        "config": config.to_dict(), "world": world_identity(flow), "metrics": dict(metrics),
    }
    tmp = path.with_name(path.name + ".part")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


class LearnedPolicy:
    """The deterministic policy mu(s) of a V-RACER network, with its state value V(s) for figures."""

    def __init__(self, net: PolicyValueNet, config: VRacerConfig, world: dict, metrics: dict,
                 name: str = "vracer") -> None:
        self.net = net.eval()
        self.config = config
        self.world = world
        self.metrics = metrics
        self.name = name

    @torch.no_grad()
    def _forward(self, x: np.ndarray):
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != 3:
            raise ConfigError("x", x.shape, "positions of shape (N, 3)")
        return self.net(torch.from_numpy(np.ascontiguousarray(x)))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Swimming directions p_hat = mu(s), shape (N, 3), not normalised."""
        return self._forward(x)[1].numpy().astype(float)

    def value(self, x: np.ndarray) -> np.ndarray:
        """State value V(s), shape (N,), in reward units (expected return from x under the training policy)."""
        return self._forward(x)[0].numpy().astype(float) * self.config.reward_scale

    def distribution(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(mu, sigma) of the Gaussian policy, each (N, 3): what exploration looked like at x."""
        _, mu, sigma = self._forward(x)
        return mu.numpy().astype(float), sigma.numpy().astype(float)


WEIGHTS_ONLY = "tensors, numbers, strings, None and dicts, lists and tuples of them"
"""What a file must hold for torch.load(weights_only=True), the only way this project reads torch files."""


def load_weights_only(path: Path, field: str, what: str) -> object:
    """``torch.load(path, weights_only=True)`` on the CPU; ConfigError (one line) for a file it cannot read.

    Why our own message: torch's answer to a file that needs pickle advises loading it with weights_only=False,
    which runs whatever code the file names. Ours says what is allowed and which global the file asked for."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for a corrupt or foreign file
        text = str(e)
        if isinstance(e, pickle.UnpicklingError) or "weights_only" in text:
            wants = re.search(r"GLOBAL (\S+)", text)
            asks = f" (it asks pickle for {wants.group(1)})" if wants else ""
            raise ConfigError(field, str(path), f"{what} holding only {WEIGHTS_ONLY}; refused, because loading "
                                                f"it would run code{asks}") from None
        first = text.strip().splitlines()[0] if text.strip() else type(e).__name__
        raise ConfigError(field, str(path), f"{what} that torch can read ({first})") from None


def read_policy_file(path: str | Path) -> dict:
    """The raw contents of a learned-policy file, validated."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("policy", str(path), "an existing learned-policy file")
    d = load_weights_only(path, "policy", f"an {FORMAT} file")
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ConfigError("policy", str(path), f"a {FORMAT} file")
    if d.get("format_version") != FORMAT_VERSION:
        raise ConfigError("policy.format_version", d.get("format_version"), str(FORMAT_VERSION))
    return d


def load_policy(path: str | Path, flow: CapillaryFlow | None = None, check_world: bool = True,
                name: str | None = None) -> LearnedPolicy:
    """Load a learned policy. With ``flow`` and check_world, refuse one trained on another world: a different
    name, or the same name with other content (a rebuilt network, a moved target). A position-to-direction map
    means nothing elsewhere; check_world=False loads it anyway."""
    d = read_policy_file(path)
    config = VRacerConfig.from_dict(d["config"])
    obs = d["observation"]
    net = PolicyValueNet.of(config, np.asarray(obs["centre"]), np.asarray(obs["half_length"]))
    net.load_state_dict(d["state_dict"])
    if flow is not None and check_world:
        ident = world_identity(trained_world(flow))
        if ident["name"] != d["world"]["name"]:
            raise ConfigError("policy", str(path), f"a policy trained on world {ident['name']!r}; this one was "
                              f"trained on {d['world']['name']!r} (pass check_world=False to use it anyway)")
        if not same_world(d["world"], ident):
            raise ConfigError("policy", str(path), f"a policy trained on this {ident['name']!r} (content hash "
                              f"{ident['hash']}); this one was trained on a {d['world']['name']!r} with content hash "
                              f"{d['world']['hash']}: retrain it with abf-train, or pass check_world=False")
    return LearnedPolicy(net, config, d["world"], d.get("metrics", {}), name=name or Path(path).stem)


NETWORK_FIELDS = ("hidden", "position_octaves", "shortest_period", "mean_bound", "sigma_max")
"""The VRacerConfig fields that shape the network: a policy file can start a run only where all of them agree."""


def initial_weights(config: VRacerConfig, flow: CapillaryFlow) -> dict[str, torch.Tensor]:
    """The network weights of ``config.init_policy``, checked to fit this run's world and network."""
    if not Path(config.init_policy).is_file():
        raise ConfigError("init_policy", config.init_policy, "an existing learned-policy file (a relative path is "
                          f"taken from the working directory, {Path.cwd()})")
    policy = load_policy(config.init_policy, flow)
    differ = {f: (getattr(policy.config, f), getattr(config, f)) for f in NETWORK_FIELDS
              if getattr(policy.config, f) != getattr(config, f)}
    if differ:
        raise ConfigError("init_policy", config.init_policy, "a policy with this run's network; it differs in "
                          + ", ".join(f"{f} (file {a}, run {b})" for f, (a, b) in differ.items()))
    return policy.net.state_dict()


def trained_world(flow: CapillaryFlow) -> CapillaryFlow:
    """The world a policy for ``flow`` was trained on: ``flow`` itself, or the parent of a crop
    (``abf_ros.geometry.crop``: a crop keeps its parent's coordinates, so the parent's policy reads it unchanged),
    loaded again so that the policy file is still checked against the world it learned."""
    crop = flow.meta.get("crop")
    if not crop:
        return flow
    from abf_ros.geometry.catalog import get_world

    return get_world(crop["parent"], progress=False)


def user_policy_dir() -> Path:
    """Where a user's own policies live (``abf-pipeline`` ships there): ``policies/`` of the user data directory
    (``abf_ros.geometry.catalog.data_dir``: $ABF_ROS_DATA, else ~/.local/share/abf-ros)."""
    from abf_ros.geometry.catalog import data_dir

    return data_dir() / "policies"


def shipped_policy(flow: CapillaryFlow, **options) -> LearnedPolicy:
    """The V-RACER policy for ``flow``'s world (the registered policy name "vracer"): ``<world>-vracer.pt`` from
    the user's policy folder, else from the shipped ones; the first trained on this very world (a user's file
    for a rebuilt network of the same name does not hide the shipped one, nor the other way round)."""
    flow = trained_world(flow)  # a crop's policy is its parent's
    candidates = [d / f"{flow.name}-vracer.pt" for d in (user_policy_dir(), SHIPPED_DIR)]
    found = [p for p in candidates if p.is_file()]
    if not found:
        shipped = sorted(p.name for d in (user_policy_dir(), SHIPPED_DIR) for p in d.glob("*-vracer.pt"))
        raise ConfigError("policy", "vracer", f"a world with a shipped policy ({', '.join(shipped) or 'none'}); "
                          f"for {flow.name!r} train one: `abf-train --geometry {flow.name} --ship policy_node/data` "
                          f"or `abf-pipeline --geometry <its .npz, mesh or generator options>` (ships to "
                          f"{user_policy_dir()}), or pass the .pt file of your own run")
    ident = world_identity(flow)
    for path in found[:-1]:
        if same_world(read_policy_file(path)["world"], ident):
            return load_policy(path, flow, name="vracer", **options)
    return load_policy(found[-1], flow, name="vracer", **options)  # refused with the reason if it does not match
