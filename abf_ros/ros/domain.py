"""One ROS domain per run on this host: abf-run claims a domain that no other run here uses, for as long as it runs.

Two runs on one domain would answer each other's nodes (a run could "reach" with another's trajectory). A claim
is an exclusive ``flock`` on one file per domain in a private folder of this user, held by the launcher and
released by the kernel however it ends; the nodes it starts inherit the domain, not the lock. With no domain
asked for, the first free one is taken, skipping any that another DDS participant already uses on this host
(Fast DDS's first unicast discovery port of that domain is bound), from 42 on; domain 0, every ROS tool's
default, last of all never. A domain asked for (``--domain-id`` or
``ROS_DOMAIN_ID``) that another abf-run holds is refused with a one-line error. No rclpy here.
"""

from __future__ import annotations

import fcntl
import os
import socket
import stat
import tempfile
from dataclasses import dataclass
from pathlib import Path

from abf_ros.errors import ConfigError
from abf_ros.ros.network import DEFAULT_DOMAIN_ID, DOMAIN_ID_RANGE, parse_domain

#: Fast DDS's default port mapping (RTPS 2.x, section 9.6.1.1): participant 0's metatraffic unicast port.
_PORT_BASE, _DOMAIN_GAIN, _UNICAST_OFFSET = 7400, 250, 10


def _lock_dir() -> Path:
    base = Path(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir()) / f"abf-ros-domains-{os.getuid()}"
    base.mkdir(mode=0o700, exist_ok=True)
    st = os.lstat(base)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise ConfigError("domain lock folder", str(base), "a folder of this user's alone (mode 0700)")
    return base


def dds_port_in_use(domain_id: int) -> bool:
    """Whether some DDS participant on this host already listens on the domain's first unicast port."""
    port = _PORT_BASE + _DOMAIN_GAIN * domain_id + _UNICAST_OFFSET
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


@dataclass
class DomainClaim:
    """A domain held by this process until ``release()`` (or its end)."""

    domain_id: int
    path: Path
    _fd: int

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _try_lock(domain_id: int) -> DomainClaim | None:
    path = _lock_dir() / f"{domain_id}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return DomainClaim(domain_id, path, fd)


def _holder(domain_id: int) -> str:
    try:
        return f"pid {(_lock_dir() / f'{domain_id}.lock').read_text().strip()}"
    except OSError:
        return "another process"


def claim_domain(requested: object | None = None) -> DomainClaim:
    """The domain ``requested`` (refused if another run holds it), or the first free one when None."""
    if requested is not None:
        d = parse_domain(requested)
        claim = _try_lock(d)
        if claim is None:
            raise ConfigError("ROS domain", d, f"a domain no other abf-run uses: {_holder(d)} runs on it; leave "
                                               "--domain-id and ROS_DOMAIN_ID unset to get a free one")
        return claim
    lo, hi = DOMAIN_ID_RANGE
    for d in [*range(DEFAULT_DOMAIN_ID, hi + 1), *range(lo + 1, DEFAULT_DOMAIN_ID)]:  # 0 is every ROS tool's default
        if dds_port_in_use(d):
            continue
        claim = _try_lock(d)
        if claim is not None:
            return claim
    raise ConfigError("ROS domain", None, f"a free domain in [{lo}, {hi}]: every one is in use on this host")
