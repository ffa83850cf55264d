"""Optimizer and RNG state in safetensors + JSON (torch.save would pickle).

Tensors go to a .safetensors file under flat keys (`state.<param>.<name>`); everything else
(param groups, scalar state, counters) goes to JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file


def save_optimizer(optimizer: torch.optim.Optimizer, directory: Path) -> None:
    state = optimizer.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, entries in state["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state.{pid}.{name}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[name] = value
    save_file(tensors, str(Path(directory) / "optimizer.safetensors"))
    (Path(directory) / "optimizer.json").write_text(
        json.dumps({"param_groups": state["param_groups"], "scalars": scalars})
    )


def load_optimizer(optimizer: torch.optim.Optimizer, directory: Path) -> None:
    meta = json.loads((Path(directory) / "optimizer.json").read_text())
    tensors = load_file(str(Path(directory) / "optimizer.safetensors"))
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, entries in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(entries)
    groups = [
        {k: (tuple(v) if isinstance(v, list) and k != "params" else v) for k, v in g.items()}  # JSON made betas a list
        for g in meta["param_groups"]
    ]
    optimizer.load_state_dict({"state": state, "param_groups": groups})


def save_rng(directory: Path) -> None:
    save_file({"torch_cpu": torch.get_rng_state()}, str(Path(directory) / "rng.safetensors"))


def load_rng(directory: Path) -> None:
    path = Path(directory) / "rng.safetensors"
    if path.is_file():
        torch.set_rng_state(load_file(str(path))["torch_cpu"])
