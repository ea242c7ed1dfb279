"""Keep ROS 2 on loopback, with an explicit domain, before rclpy starts.

ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST alone only stops Fast DDS *sending* elsewhere: it still binds every socket
on 0.0.0.0, so a peer that knows this host's address could discover our nodes and publish to them. So
``configure_network`` writes a Fast DDS profile whose only transports are shared memory and UDPv4 allow-listed to
127.0.0.1 (Fast DDS 2.14 then binds each unicast socket to the allowed address, UDPv4Transport::
get_binding_interfaces_list), with discovery unicast on 127.0.0.1 and no multicast, and points Fast DDS at it before
rclpy.init. The range is then SYSTEM_DEFAULT, because LOCALHOST makes rmw_fastrtps add a UDP transport of its own
on every interface. A lab network is an explicit opt-in: ABF_ROS_NETWORK_INTERFACE names the one interface to
open besides loopback. This module does not import rclpy; every entry point calls ``configure_network`` first.
"""

from __future__ import annotations

import hashlib
import logging
import os
import socket
import stat
import sys
import tempfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from abf_ros.errors import ConfigError

#: Our default domain, used when neither --domain-id nor ROS_DOMAIN_ID says otherwise.
DEFAULT_DOMAIN_ID = 42
DOMAIN_ID_RANGE = (0, 101)  # 0..101 keeps Fast DDS's port arithmetic on Linux valid (REP/ROS docs)

#: The opt-in: the name of the one network interface DDS may use besides loopback (unset: loopback only).
INTERFACE_ENV = "ABF_ROS_NETWORK_INTERFACE"
#: Where Fast DDS 2.x reads its default profile (3.x reads FASTDDS_DEFAULT_PROFILES_FILE; the wheels are 2.14).
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"
#: The only RMW whose sockets the profile configures (and the only one the Jazzy wheels ship).
RMW = "rmw_fastrtps_cpp"

_log = logging.getLogger(__name__)

_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by abf_ros.ros.network.configure_network: shared memory, and UDPv4 on the allowlist only. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>abf_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>abf_udp</transport_id>
        <type>UDPv4</type>
        <maxInitialPeersRange>32</maxInitialPeersRange>
        <interfaces>
          <allowlist>
{allow}
          </allowlist>
        </interfaces>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="abf_ros" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>abf_shm</transport_id>
          <transport_id>abf_udp</transport_id>
        </userTransports>
{builtin}
      </rtps>
    </participant>
  </profiles>
</dds>
"""

# Loopback only: discovery by unicast to 127.0.0.1 (participants found by port, up to maxInitialPeersRange of
# them), and an explicit unicast list so that Fast DDS opens no multicast listener at all.
_LOOPBACK_DISCOVERY = """        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>"""


def configure_network(domain_id: int | None = None) -> int:
    """Bind DDS to loopback (or the opted-in interface) and set the domain id; returns the domain id in force."""
    if "rclpy" in sys.modules and getattr(sys.modules["rclpy"], "ok", lambda: False)():
        raise RuntimeError("configure_network() must run before rclpy.init()")
    rmw = os.environ.get("RMW_IMPLEMENTATION", "").strip()
    if rmw not in ("", RMW):
        raise ConfigError("RMW_IMPLEMENTATION", rmw, f"unset or {RMW} (the only RMW whose sockets we bind)")
    if os.environ.get("ROS_SECURITY_ENABLE") == "true":  # rcl's own test: exactly "true"
        raise ConfigError("ROS_SECURITY_ENABLE", os.environ["ROS_SECURITY_ENABLE"],
                          "unset or false: the PyPI Fast DDS 2.14 wheel is built without DDS Security, so rmw "
                          "refuses to create any node with it")
    interface = lab_interface()
    os.environ[PROFILE_ENV] = str(write_profile(fastdds_profile(interface)))
    os.environ["SKIP_DEFAULT_XML_FILE"] = "1"  # or Fast DDS also loads ./DEFAULT_FASTRTPS_PROFILES.xml
    os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated on Jazzy; the range below replaces it
    if interface is None:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SYSTEM_DEFAULT"  # the profile is the whole configuration
        os.environ.pop("ROS_STATIC_PEERS", None)
    else:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # multicast on the allowed interfaces + static peers
        _log.warning("%s=%s: ROS 2 discovery and every topic are open to that network, without authentication "
                     "(these Fast DDS wheels have no DDS Security): any host on it can publish to our nodes",
                     INTERFACE_ENV, interface)
    if domain_id is None:
        raw = os.environ.get("ROS_DOMAIN_ID", "").strip()
        domain_id = DEFAULT_DOMAIN_ID if raw == "" else parse_domain(raw)
    domain_id = parse_domain(domain_id)
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    return domain_id


def lab_interface() -> str | None:
    """The interface named by ABF_ROS_NETWORK_INTERFACE, checked to exist on this host; None when unset."""
    name = os.environ.get(INTERFACE_ENV, "").strip()
    if name == "":
        return None
    names = sorted(n for _, n in socket.if_nameindex())
    if name not in names or name == "lo":
        raise ConfigError(INTERFACE_ENV, name, "unset (loopback only) or one of this host's interfaces other "
                                               f"than lo: {', '.join(n for n in names if n != 'lo')}")
    return name


def fastdds_profile(interface: str | None) -> str:
    """The Fast DDS XML profile: loopback only, or loopback plus ``interface`` with Fast DDS's own discovery."""
    allowed = ["127.0.0.1"] + ([] if interface is None else [interface])
    allow = "\n".join(f"            <interface name={quoteattr(a)}/>" for a in allowed)
    return _PROFILE.format(allow=allow, builtin=_LOOPBACK_DISCOVERY if interface is None else "")


def write_profile(text: str) -> Path:
    """Write the profile into a directory only this user can write, atomically, named by its content hash.

    Why not /tmp: Fast DDS reads the file by path when rclpy creates a node, so anyone who could replace it there
    would choose our transports. A content-named file lets concurrent processes write the same bytes safely."""
    directory = _private_dir(Path(os.environ.get("ABF_ROS_CACHE") or Path.home() / ".cache" / "abf-ros")
                             .expanduser() / "fastdds")
    path = directory / f"profile-{hashlib.sha256(text.encode()).hexdigest()[:16]}.xml"
    try:
        if path.read_text() == text:
            return path
    except OSError:
        pass
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".profile-", suffix=".xml")  # mode 0600
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def _private_dir(directory: Path) -> Path:
    """``directory``, created 0700 if missing; refused if it is a link, another user's, or others can write it."""
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = os.lstat(directory)
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid():
        raise ConfigError("ABF_ROS_CACHE", str(directory.parent),
                          f"a directory whose fastdds/ is a real directory owned by uid {os.getuid()}")
    if st.st_mode & 0o022:
        os.chmod(directory, 0o700)
    return directory


def parse_domain(value: object, field: str = "ROS_DOMAIN_ID") -> int:
    lo, hi = DOMAIN_ID_RANGE
    try:
        d = int(str(value))
    except ValueError:
        raise ConfigError(field, value, f"an integer in [{lo}, {hi}]") from None
    if not lo <= d <= hi:
        raise ConfigError(field, value, f"an integer in [{lo}, {hi}]")
    return d
