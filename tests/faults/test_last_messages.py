"""A node's last messages reach a recorder that fell behind: writers wait for every reader's acknowledgement
before they go (``flush_publishers``), and a stopped recorder first takes what is still queued (``drain``).

Without it, a loaded machine now and then lost the end of a three-process run: the simulator exited while the
recorder was still behind, and its last 13 poses and final episode event were never delivered (issue 20).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import rclpy
from geometry_msgs.msg import Vector3Stamped

from abf_ros.ros.qos import profile
from abf_ros.ros.runtime import flush_publishers
from msgs_schema import contract
from tests.ros_helpers import RosHarness

ROOT = Path(__file__).resolve().parents[2]
N = 300


def test_last_messages_reach_a_stalled_recorder(tmp_path):
    out = tmp_path / "last.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "abf_ros.ros.recorder_node", "--output", str(out),
                            "--await-publishers-s", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    h = RosHarness()
    try:
        node = h.add(rclpy.create_node("last_words", context=h.context))
        pub = node.create_publisher(Vector3Stamped, contract.DIRECTION.name, profile(contract.DIRECTION.qos))
        assert h.spin_until(lambda: pub.get_subscription_count() >= 1, 60.0), rec.stderr
        time.sleep(1.0)  # the recorder's side of discovery
        os.kill(rec.pid, signal.SIGSTOP)  # a recorder that a loaded machine holds back
        try:
            for k in range(N):
                m = Vector3Stamped()
                m.header.frame_id = contract.WORLD_FRAME
                m.header.stamp.nanosec = 1000 * (k + 1)
                m.vector.x = 1.0
                pub.publish(m)
            assert not flush_publishers(node, 0.3)  # nothing can be acknowledged by a stopped reader
        finally:
            os.kill(rec.pid, signal.SIGCONT)
        assert flush_publishers(node, 20.0)
    finally:
        h.close()
    rec.send_signal(signal.SIGTERM)  # at once: what it has not taken yet is still in its queue
    stdout, stderr = rec.communicate(timeout=60)
    assert rec.returncode == 143, stderr[-2000:]
    counts = json.loads(stdout.strip().splitlines()[-1])["counts"]
    assert counts.get(contract.DIRECTION.name) == N, (counts, stderr[-2000:])
