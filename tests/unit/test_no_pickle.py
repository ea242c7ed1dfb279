"""No file this project loads can run code: the source has no unsafe load, and files that would need pickle are
refused with one line that names the file and what is allowed, before any of their code runs.

The scan covers everything the project runs (its packages, bench/ and scripts/), not tests/: the tests below must
load a malicious file unsafely once, to show that it really runs code, or they could not fail.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from abf_app.train import Trainer, _from_tensors, _to_tensors
from abf_ros.coils import load_coil_model
from abf_ros.errors import ConfigError
from policy_node.rl.policy import read_policy_file
from tests.unit.test_rl_train import straight_tube, tiny_config

ROOT = Path(__file__).resolve().parents[2]
SCANNED = ("abf_ros", "abf_app", "sim_node", "policy_node", "field_node", "msgs_schema", "bench", "scripts")
PICKLERS = {"pickle", "_pickle", "cPickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}
PICKLE_SAFE_NAMES = {"UnpicklingError", "PicklingError"}  # exception classes: naming them loads nothing
YAML_UNSAFE = {"load", "load_all", "full_load", "full_load_all", "unsafe_load", "unsafe_load_all", "Loader",
               "FullLoader", "UnsafeLoader"}
SHELL_UNSAFE = re.compile(r"pickle|weights_only\s*=\s*False|allow_pickle\s*=\s*True|yaml\.(unsafe_|full_)?load\(")


def _keyword_is(call: ast.Call, name: str, value: bool) -> bool:
    return any(k.arg == name and isinstance(k.value, ast.Constant) and k.value.value is value for k in call.keywords)


def unsafe_loads(source: str, filename: str = "<source>") -> list[str]:
    """Each unsafe load in Python ``source``, as 'file:line: what'."""
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        where = f"{filename}:{getattr(node, 'lineno', 0)}"
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and isinstance(node.func.value,
                                                                                              ast.Name):
            mod, fn = node.func.value.id, node.func.attr
            if mod == "torch" and fn == "load" and not _keyword_is(node, "weights_only", True):
                found.append(f"{where}: torch.load without weights_only=True")
            if mod in ("np", "numpy") and fn == "load" and not _keyword_is(node, "allow_pickle", False):
                found.append(f"{where}: np.load without allow_pickle=False")
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            if node.value.id in PICKLERS and node.attr not in PICKLE_SAFE_NAMES:
                found.append(f"{where}: {node.value.id}.{node.attr}")
            if node.value.id == "yaml" and node.attr in YAML_UNSAFE:
                found.append(f"{where}: yaml.{node.attr}")
        if isinstance(node, ast.ImportFrom):
            names = {a.name for a in node.names}
            if node.module in PICKLERS and names - PICKLE_SAFE_NAMES:
                found.append(f"{where}: from {node.module} import {', '.join(sorted(names))}")
            if (node.module == "yaml" and names & YAML_UNSAFE) or (node.module == "torch" and "load" in names):
                found.append(f"{where}: from {node.module} import {', '.join(sorted(names))}")
    return found


def test_the_scanner_finds_each_kind_of_unsafe_load():
    bad = ("import pickle, yaml, torch, numpy as np\nfrom yaml import unsafe_load\npickle.loads(b'')\n"
           "yaml.load('')\ntorch.load('f')\ntorch.load('f', weights_only=False)\nnp.load('f')\n"
           "np.load('f', allow_pickle=True)\n")
    assert len(unsafe_loads(bad)) == 7, unsafe_loads(bad)
    good = ("import pickle, yaml, torch, numpy as np\nyaml.safe_load('')\ntorch.load('f', weights_only=True)\n"
            "np.load('f', allow_pickle=False)\nexcept_ = pickle.UnpicklingError\n")
    assert unsafe_loads(good) == []


def test_no_source_file_loads_unsafely():
    files = [p for d in SCANNED for p in (ROOT / d).rglob("*") if p.suffix in (".py", ".sh")]
    assert len(files) > 50 and ROOT / "abf_app" / "train.py" in files
    found = []
    for p in files:
        text = p.read_text()
        if p.suffix == ".py":
            found += unsafe_loads(text, str(p.relative_to(ROOT)))
        else:
            found += [f"{p.relative_to(ROOT)}:{i}: {m.group(0)}" for i, line in enumerate(text.splitlines(), 1)
                      if (m := SHELL_UNSAFE.search(line))]
    assert found == [], "\n".join(found)


class _RunsCode:
    """Pickles to a call of exec: loading it with pickle creates ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return exec, (f"open({str(self.marker)!r}, 'w').close()",)


def _malicious(path: Path, marker: Path) -> Path:
    torch.save({"format": "abf-ros/vracer-policy", "config": _RunsCode(marker)}, path)
    torch.load(path, weights_only=False)  # the control: it does run code
    assert marker.exists()
    marker.unlink()
    return path


def _assert_refused(excinfo, path: Path) -> None:
    message = str(excinfo.value)
    assert str(path) in message and "only tensors, numbers, strings" in message and "asks pickle for exec" in message
    assert "\n" not in message and "weights_only" not in message


def test_a_checkpoint_that_would_run_code_is_refused_and_does_not_run(tmp_path):
    trainer = Trainer(tiny_config(), tmp_path / "run", flow=straight_tube())
    marker = tmp_path / "ran"
    (tmp_path / "run").mkdir()
    path = _malicious(tmp_path / "run" / "checkpoint.pt", marker)
    with pytest.raises(ConfigError, match="resume=") as excinfo:
        trainer.resume()
    _assert_refused(excinfo, path)
    assert not marker.exists()


def test_a_policy_file_that_would_run_code_is_refused_and_does_not_run(tmp_path):
    marker = tmp_path / "ran"
    path = _malicious(tmp_path / "policy.pt", marker)
    with pytest.raises(ConfigError, match="policy=") as excinfo:
        read_policy_file(path)
    _assert_refused(excinfo, path)
    assert not marker.exists()


def test_a_checkpoint_keeps_numpy_dtypes_and_scalars_without_pickle(tmp_path):
    state = {"a": np.arange(6, dtype=np.int8).reshape(2, 3).T, "b": [np.float32(0.1), np.bool_(True)],
             "rng": np.random.default_rng(3).bit_generator.state, "t": torch.arange(3), "n": None}
    torch.save(_to_tensors(state), tmp_path / "c.pt")
    back = _from_tensors(torch.load(tmp_path / "c.pt", weights_only=True))
    np.testing.assert_array_equal(back["a"], state["a"])
    assert back["a"].dtype == np.int8 and type(back["b"][0]) is np.float32 and type(back["b"][1]) is np.bool_
    assert back["b"][0] == state["b"][0] and back["rng"] == state["rng"] and torch.equal(back["t"], state["t"])
    with pytest.raises(TypeError, match=r"checkpoint\.o: a numpy object"):
        _to_tensors({"o": np.array([{}], dtype=object)})


def test_a_yaml_calibration_with_a_python_tag_is_refused_in_one_line(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "coils.yaml"
    path.write_text(f"coils: !!python/object/apply:os.system ['touch {marker}']\n")
    with pytest.raises(ConfigError, match="coil_model=") as excinfo:
        load_coil_model(path)
    assert "\n" not in str(excinfo.value) and not marker.exists()
