"""configure_network: the profile it hands Fast DDS, where it writes it, and what it refuses."""

from __future__ import annotations

import os
import socket
import xml.etree.ElementTree as ET

import pytest

from abf_ros.errors import ConfigError
from abf_ros.ros import network

NS = {"d": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}
ENV = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_STATIC_PEERS", "ROS_LOCALHOST_ONLY", "ROS_DOMAIN_ID",
       "ROS_SECURITY_ENABLE", "RMW_IMPLEMENTATION", network.PROFILE_ENV, network.INTERFACE_ENV, "SKIP_DEFAULT_XML_FILE")


@pytest.fixture
def env(monkeypatch, tmp_path):
    """A clean network environment and a private cache; monkeypatch restores the test run's own afterwards."""
    for k in ENV:
        monkeypatch.setenv(k, "")  # so that monkeypatch restores it (or its absence) after configure_network
        monkeypatch.delenv(k)
    monkeypatch.setenv("ABF_ROS_CACHE", str(tmp_path / "cache"))
    return monkeypatch


def _other_interface() -> str:
    names = [n for _, n in socket.if_nameindex() if n != "lo"]
    if not names:
        pytest.skip("this host has no interface besides lo")
    return names[0]


def test_default_profile_is_loopback_only_without_multicast(env):
    assert network.configure_network() == network.DEFAULT_DOMAIN_ID
    path = os.environ[network.PROFILE_ENV]
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"  # LOCALHOST would add an open UDP
    assert os.environ["SKIP_DEFAULT_XML_FILE"] == "1"
    root = ET.parse(path).getroot()
    assert [e.get("name") for e in root.iterfind(".//d:allowlist/d:interface", NS)] == ["127.0.0.1"]
    assert root.findtext(".//d:useBuiltinTransports", namespaces=NS) == "false"
    builtin = root.find(".//d:participant/d:rtps/d:builtin", NS)
    addresses = [a.text for a in builtin.iterfind(".//d:address", NS)]
    assert addresses == ["127.0.0.1", "127.0.0.1"]  # discovery unicast list and initial peer
    assert builtin.find("d:metatrafficMulticastLocatorList", NS) is None
    assert os.stat(path).st_mode & 0o777 == 0o600 and os.stat(os.path.dirname(path)).st_mode & 0o777 == 0o700


def test_static_peers_are_dropped_unless_a_lab_interface_is_named(env):
    env.setenv("ROS_STATIC_PEERS", "192.0.2.7")
    network.configure_network()
    assert "ROS_STATIC_PEERS" not in os.environ


def test_a_named_lab_interface_is_allowed_besides_loopback(env):
    name = _other_interface()
    env.setenv(network.INTERFACE_ENV, name)
    env.setenv("ROS_STATIC_PEERS", "192.0.2.7")
    network.configure_network()
    root = ET.parse(os.environ[network.PROFILE_ENV]).getroot()
    assert [e.get("name") for e in root.iterfind(".//d:allowlist/d:interface", NS)] == ["127.0.0.1", name]
    assert os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SUBNET"
    assert os.environ["ROS_STATIC_PEERS"] == "192.0.2.7"


@pytest.mark.parametrize("name", ["no-such-if0", "lo"])
def test_an_interface_that_is_not_a_lab_interface_is_refused(env, name):
    env.setenv(network.INTERFACE_ENV, name)
    with pytest.raises(ConfigError, match=f"{network.INTERFACE_ENV}='{name}'"):
        network.configure_network()


@pytest.mark.parametrize(("var", "value"), [("ROS_SECURITY_ENABLE", "true"),
                                            ("RMW_IMPLEMENTATION", "rmw_cyclonedds_cpp")])
def test_settings_these_wheels_cannot_honour_are_refused(env, var, value):
    env.setenv(var, value)
    with pytest.raises(ConfigError, match=f"{var}='{value}'"):
        network.configure_network()


def test_the_profile_directory_must_be_private(env, tmp_path):
    (tmp_path / "cache").mkdir()
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "cache" / "fastdds").symlink_to(tmp_path / "elsewhere")
    with pytest.raises(ConfigError, match="ABF_ROS_CACHE"):
        network.configure_network()
    assert list((tmp_path / "elsewhere").iterdir()) == []


def test_a_group_writable_profile_directory_is_made_private(env, tmp_path):
    (tmp_path / "cache" / "fastdds").mkdir(parents=True, mode=0o777)
    os.chmod(tmp_path / "cache" / "fastdds", 0o777)
    network.configure_network()
    assert os.stat(tmp_path / "cache" / "fastdds").st_mode & 0o777 == 0o700
