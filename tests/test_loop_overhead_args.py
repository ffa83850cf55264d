"""benchmarks/loop_overhead.py refuses bad arguments before it starts any server."""

from __future__ import annotations

import pytest
from support.scripts import load_script


def _module():
    return load_script("benchmarks/loop_overhead.py")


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
