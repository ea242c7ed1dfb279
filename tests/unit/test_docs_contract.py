"""The README shows the topic contract exactly as msgs_schema declares it."""

from __future__ import annotations

from pathlib import Path

from msgs_schema.contract import TOPICS, VIEW_TOPICS, markdown_table


def test_readme_contract_table_is_the_declared_one():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert markdown_table() in readme, "regenerate the README table with: python -m msgs_schema.contract"


def test_every_topic_type_has_an_installed_definition():
    from abf_ros.recording.mcap_ros2 import ros2msg_schema

    for t in TOPICS + VIEW_TOPICS:
        assert ros2msg_schema(t.type).strip()
