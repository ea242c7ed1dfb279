"""A peer on another host can neither discover our nodes nor publish to them, unless a lab interface is opted in.

Two private network namespaces joined by a veth pair stand for two hosts: A (10.231.0.1) runs four subscribers of
/abf/direction at once, configured our way (``ours``), our way with ABF_ROS_NETWORK_INTERFACE naming the veth
(``lab``), with the discovery range of our earlier fix only (``localhost``) and not at all (``default``); B runs
a peer that knows A's address (ROS_STATIC_PEERS) and publishes directions, with its own /dev/shm as a remote host
would have. The three others are the controls: in the same run, B finds and reaches them, so nothing but the
configuration keeps it from ``ours``. Needs root and iproute2; skipped elsewhere. Both namespaces are ours and
deleted afterwards; nothing is sent anywhere else.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest

pytestmark = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                                reason="needs root and ip to make network namespaces")

A_ADDR, B_ADDR = "10.231.0.1", "10.231.0.2"
MODES = ("ours", "lab", "localhost", "default")

TARGET = textwrap.dedent("""
    import json, os, sys, time
    mode, seconds = sys.argv[1], float(sys.argv[2])
    if mode in ("ours", "lab"):
        from abf_ros.ros.network import configure_network
        if mode == "lab":
            os.environ["ABF_ROS_NETWORK_INTERFACE"] = "vA"
        configure_network(int(os.environ["ROS_DOMAIN_ID"]))
    else:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST" if mode == "localhost" else "SUBNET"
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    rclpy.init()
    node = rclpy.create_node("target_" + mode)
    got = []
    node.create_subscription(Vector3Stamped, "/abf/direction", got.append, 10)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    inodes = set()  # this process's sockets, to pick its own rows out of the namespace's tables
    for fd in os.listdir("/proc/self/fd"):
        try:
            link = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    bound = []
    for table in ("udp", "tcp", "udp6", "tcp6"):
        for row in open(f"/proc/net/{table}").read().splitlines()[1:]:
            cols = row.split()
            if cols[9] in inodes:
                hexaddr, port = cols[1].split(":")
                addr = ".".join(str(int(hexaddr[i:i + 2], 16)) for i in (6, 4, 2, 0)) if len(hexaddr) == 8 else hexaddr
                bound.append(f"{table} {addr}:{int(port, 16)}")
    print(json.dumps({"mode": mode, "received": len(got), "bound": bound}), flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")

PEER = textwrap.dedent("""
    import json, sys, time
    import rclpy
    from geometry_msgs.msg import Vector3Stamped
    rclpy.init()
    node = rclpy.create_node("peer")
    pub = node.create_publisher(Vector3Stamped, "/abf/direction", 10)
    seen = set()
    end = time.monotonic() + float(sys.argv[1])
    while time.monotonic() < end:
        msg = Vector3Stamped()
        msg.vector.x = 1.0
        pub.publish(msg)
        rclpy.spin_once(node, timeout_sec=0.05)
        seen.update(n for n in node.get_node_names() if n.startswith("target_"))
    print(json.dumps({"seen": sorted(seen)}), flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)


@pytest.fixture(scope="module")
def two_hosts():
    """Namespaces A and B joined by veth vA (A_ADDR) <-> vB (B_ADDR), both links up; deleted afterwards."""
    a, b = f"abfA{os.getpid()}", f"abfB{os.getpid()}"
    try:
        _ip("netns", "add", a)
    except subprocess.CalledProcessError as e:
        pytest.skip(f"cannot make a network namespace here: {e.stderr.strip()[:200]}")
    try:
        _ip("netns", "add", b)
        _ip("-n", a, "link", "add", "vA", "type", "veth", "peer", "name", "vB", "netns", b)
        for ns, dev, addr in ((a, "vA", A_ADDR), (b, "vB", B_ADDR)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", "lo", "up")
            _ip("-n", ns, "link", "set", dev, "up")
        deadline = time.monotonic() + 5.0  # a peer's first announcements are lost on a link still coming up
        while time.monotonic() < deadline and not all(
                "state UP" in subprocess.run(["ip", "-n", ns, "-o", "link", "show", dev], capture_output=True,
                                             text=True).stdout for ns, dev in ((a, "vA"), (b, "vB"))):
            time.sleep(0.05)
        yield a, b
    finally:
        for ns in (a, b):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


@pytest.fixture(scope="module")
def attack(two_hosts):
    """What each subscriber in A received from B's peer, the sockets it had bound, and what B discovered."""
    a, b = two_hosts
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("ROS_AUTOMATIC", "ROS_STATIC", "ROS_LOCALHOST", "FASTRTPS", "ABF_ROS_NETWORK"))}
    targets = [subprocess.Popen(["ip", "netns", "exec", a, sys.executable, "-c", TARGET, mode, "7"], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for mode in MODES]
    time.sleep(1.0)  # let them start, so B's first announcements find them
    peer_env = {**env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "ROS_STATIC_PEERS": A_ADDR}
    peer = subprocess.run(["ip", "netns", "exec", b, "sh", "-c", 'mount -t tmpfs tmpfs /dev/shm && exec "$@"', "sh",
                           sys.executable, "-c", PEER, "4.5"], env=peer_env, capture_output=True, text=True,
                          timeout=60)
    results = {}
    for p in targets:
        out, err = p.communicate(timeout=60)
        assert p.returncode == 0, err[-2000:]
        r = json.loads(out.strip().splitlines()[-1])
        results[r["mode"]] = r
    assert peer.returncode == 0, peer.stderr[-2000:]
    return results, set(json.loads(peer.stdout.strip().splitlines()[-1])["seen"])


def test_a_peer_elsewhere_cannot_discover_or_publish_to_our_node(attack):
    results, seen = attack
    assert "target_ours" not in seen
    assert results["ours"]["received"] == 0


def test_our_node_binds_loopback_only(attack):
    bound = attack[0]["ours"]["bound"]
    assert bound and all(b.startswith("udp 127.0.0.1:") for b in bound), bound


@pytest.mark.parametrize("mode", ["lab", "localhost", "default"])
def test_the_same_peer_reaches_an_opted_in_or_unprotected_node(attack, mode):
    results, seen = attack
    assert f"target_{mode}" in seen
    assert results[mode]["received"] > 0
