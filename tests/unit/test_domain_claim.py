"""One ROS domain per run: a claim held is refused to another process and skipped by the free-domain search."""

from __future__ import annotations

import subprocess
import sys

import pytest

from abf_ros.errors import ConfigError
from abf_ros.ros.domain import claim_domain


@pytest.fixture(autouse=True)
def private_lock_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))


def _claim_in_another_process(domain: object) -> subprocess.CompletedProcess:
    code = f"from abf_ros.ros.domain import claim_domain; print(claim_domain({domain!r}).domain_id)"
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)


def test_a_claimed_domain_is_refused_elsewhere_and_free_again_once_released():
    claim = claim_domain(57)
    try:
        other = _claim_in_another_process(57)
        assert other.returncode != 0 and "ROS domain=57" in other.stderr and "no other abf-run uses" in other.stderr
        free = _claim_in_another_process(None)
        assert free.returncode == 0 and int(free.stdout) != 57
    finally:
        claim.release()
    assert _claim_in_another_process(57).stdout.strip() == "57"


def test_the_free_search_skips_held_domains_and_never_takes_0():
    first = claim_domain(None)
    second = claim_domain(None)
    try:
        assert first.domain_id != second.domain_id and 0 not in (first.domain_id, second.domain_id)
    finally:
        first.release()
        second.release()


def test_an_invalid_domain_is_named():
    with pytest.raises(ConfigError, match="ROS_DOMAIN_ID='abc'"):
        claim_domain("abc")
