"""benchmarks/loop_overhead.py refuses bad arguments before it starts any server."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("loop_overhead", ROOT / "benchmarks" / "loop_overhead.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("loop_overhead", module)  # its dataclasses look themselves up there
    spec.loader.exec_module(sys.modules["loop_overhead"])
    return sys.modules["loop_overhead"]


@pytest.mark.parametrize("extra, message", [
    (["--seeds", "0"], "--seeds must be at least 1"),
    (["--max-steps", "0"], "--max-steps must be at least 1"),
    (["--control-steps", "-1"], "--control-steps must be 0 or more"),
    (["--mcm", "no/such/dir"], "--mcm: no/such/dir is not a directory"),
])
def test_bad_arguments_are_refused_by_name(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit):
        _module().parse_args(["--policy", str(tmp_path), "--mpm", str(tmp_path), *extra])
    assert message in capsys.readouterr().err


def test_defaults(tmp_path):
    args = _module().parse_args(["--policy", str(tmp_path), "--mpm", str(tmp_path)])
    assert (args.task, args.seeds, args.max_steps, args.control_steps, args.mcm) == ("Stack_D0", 2, 120, 60, None)
