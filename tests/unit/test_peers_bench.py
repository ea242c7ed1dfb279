"""bench/peers.py: its command line, and a run of a few hundred env steps per method writes the table."""

from __future__ import annotations

import json

import pytest

from bench.peers import main


def test_help_names_every_option(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--geometry", "--budget", "--methods", "--noise-D", "--dt", "--gamma", "--trials", "--levels",
                 "--out", "stable-baselines3"):
        assert flag in out


def test_a_tiny_run_writes_the_table_for_every_method(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "peers.json"
    assert main(["--budget", "256", "--trials", "4", "--levels", "1", "5", "--eval-t-max", "20",
                 "--out", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["budget_env_steps"] == 256 and d["world"] == "toy-bifurcation" and "cpu" in d["machine"]
    assert d["training"]["sde"]["noise_D"] == 0.1 and d["evaluation"]["sde"]["t_max"] == 20
    rows = {r["method"]: r for r in d["table"]}
    assert list(rows) == ["passive", "vracer", "sac", "ppo"]
    for name in ("vracer", "sac", "ppo"):
        row = rows[name]
        assert 256 <= row["env_steps"] < 256 + 64 and row["eval_seconds"] > 0
        assert row["train_seconds"] > 0 and row["train_cpu_seconds"] > 0
        assert set(row["success_rate"]) == {"1", "5"}
        assert all(0.0 <= s <= 1.0 for s in row["success_rate"].values())
        assert d["methods"][name]["evaluation"]["levels"][0]["trials"] == 4
    assert d["methods"]["sac"]["updates"] > 0 and d["methods"]["ppo"]["settings"]["n_steps"] == 256
    assert (tmp_path / "peers.png").is_file()
