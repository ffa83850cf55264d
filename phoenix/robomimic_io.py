"""Reading and annotating robomimic-format HDF5 files (ours, robomimic's and MimicGen's).

Layout: `data` group with `env_args` (JSON attr) and `total`; `data/demo_i` groups with
`actions` (T, 7), `states`, `rewards`, `dones`, `obs/...`. We add per demo `motion_index` (T,)
and on `data` the attributes `motion_vocabulary` (JSON list in index order), `motion_threshold`,
`motion_window` and `motion_vocabulary_hash`, so each file says how to read its labels.

`env_args` (written by `phoenix demos collect`) is robomimic's environment metadata:

    env_name     the robosuite environment class: robosuite's own (Lift, PickPlaceCan,
                 NutAssemblySquare) or ours, named like the task (Stack_D0, Coffee_D1, ...)
    env_version  the robosuite version that collected it
    type         1 (robomimic's EnvType.ROBOSUITE_TYPE)
    env_kwargs   exactly what `robosuite.make(env_name, **env_kwargs)` takes: robots,
                 `controller_configs` (the full composite-controller dict, as robosuite's own
                 demo files store it), cameras, control_freq, horizon, and the variant's
                 arguments (e.g. `cube_a_color`, `machine_region`)
    phoenix      ours: `task`, `variant`, `description` (the MPM task text), `perturbation`
                 (perturbed demos only) and `env_module`: the module to import before
                 `robosuite.make` so that our environment classes are registered
                 ("services.simulator.envs"; robosuite registers every environment class when
                 it is defined)

So robomimic's and MimicGen's tools rebuild the environment of a file after
`importlib.import_module(env_args["phoenix"]["env_module"])`; then `states` replay with
`env.sim.set_state_from_flattened(state); env.sim.forward()` (after
`env.reset_from_xml_string(demo.attrs["model_file"])` for the episode's exact model).

Files collected before this layout had `"controller": "BASIC/OSC_POSE"` in env_kwargs (which
robosuite rejects) and a generic env_name (Stack, StackRecoloured, StackThree, Coffee, Threading,
ThreePieceAssembly). `read_env_args` (the one reader) upgrades them: env_name becomes the task's
class, the controller robosuite 1.5.2's dict, the arguments the collector passed implicitly are
filled in, and `phoenix.upgraded_from` records the old env_name and controller.
"""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import h5py
import numpy as np

from phoenix.annotation import DEFAULT_THRESHOLD, DEFAULT_WINDOW, annotate_actions
from phoenix.vocabulary import VOCABULARY, vocabulary_hash


class DatasetError(ValueError):
    """A file that is not a usable robomimic dataset; the message says why."""


def demo_keys(data: h5py.Group) -> list[str]:
    """demo_* keys in numeric order (demo_2 before demo_10)."""
    keys = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    return sorted(keys, key=lambda k: int(k.split("_")[1]))


def open_dataset(path: Path | str, mode: str = "r") -> h5py.File:
    """Open an HDF5 file, turning a missing or unreadable file into a DatasetError."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    try:
        return h5py.File(path, mode)
    except OSError as exc:
        raise DatasetError(f"{path}: not a readable HDF5 file ({exc})") from None


# The module that registers our robosuite environment classes (a name only: this library never
# imports a service).
PHOENIX_ENV_MODULE = "services.simulator.envs"

# Old files' controller names -> the composite-controller config they were collected with:
# robosuite 1.5.2's load_composite_controller_config(controller="BASIC", robot="Panda") (a test
# checks it against the installed robosuite).
_OSC_POSE_ARM = {
    "type": "OSC_POSE", "input_max": 1, "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150, "damping_ratio": 1, "impedance_mode": "fixed", "kp_limits": [0, 300], "damping_ratio_limits": [0, 10],
    "position_limits": None, "orientation_limits": None, "uncouple_pos_ori": True, "input_type": "delta",
    "input_ref_frame": "base", "interpolation": None, "ramp_ratio": 0.2, "gripper": {"type": "GRIP"},
}
_JOINT_POSITION = {
    "type": "JOINT_POSITION", "input_max": 1, "input_min": -1, "output_max": 0.5, "output_min": -0.5,
    "kd": 200, "kv": 200, "kp": 1000, "velocity_limits": [-1, 1], "kp_limits": [0, 1000],
    "interpolation": None, "ramp_ratio": 0.2,
}
LEGACY_CONTROLLERS: dict[str, dict] = {
    "BASIC/OSC_POSE": {
        "type": "BASIC",
        "body_parts": {
            "right": _OSC_POSE_ARM, "left": _OSC_POSE_ARM, "torso": _JOINT_POSITION, "head": _JOINT_POSITION,
            "base": {"type": "JOINT_VELOCITY", "interpolation": "null"}, "legs": _JOINT_POSITION,
        },
    },
}
# What the old collector passed to robosuite.make besides what it wrote down.
_LEGACY_IMPLICIT = {"has_renderer": False, "use_object_obs": False, "ignore_done": True, "hard_reset": False,
                    "reward_shaping": False}


def _upgrade_legacy_env_args(env_args: dict) -> None:
    """Old Phoenix env_args (a "controller" name, a generic env_name) -> the rebuildable form."""
    kwargs, phoenix = env_args.get("env_kwargs"), env_args["phoenix"]
    if not isinstance(kwargs, dict) or "controller_configs" in kwargs or not phoenix.get("task"):
        return
    legacy = kwargs.get("controller")
    if legacy not in LEGACY_CONTROLLERS:
        return
    kwargs = {k: v for k, v in kwargs.items() if k != "controller"}
    kwargs["controller_configs"] = copy.deepcopy(LEGACY_CONTROLLERS[legacy])
    cameras = list(kwargs.get("camera_names") or [])
    for key, value in {**_LEGACY_IMPLICIT, "has_offscreen_renderer": bool(cameras), "use_camera_obs": bool(cameras)}.items():
        kwargs.setdefault(key, value)
    kwargs["camera_names"] = cameras or ["agentview"]
    phoenix["upgraded_from"] = {"env_name": env_args.get("env_name"), "controller": legacy}
    phoenix.setdefault("env_module", PHOENIX_ENV_MODULE)
    env_args["env_name"] = str(phoenix["task"])  # each task has its own class, named like it
    env_args["env_kwargs"] = kwargs


def read_env_args(data: h5py.Group) -> dict:
    """The `data` group's `env_args` as a dict, with `phoenix` (our task metadata: task, variant,
    description, env_module) always a dict; {} pieces where the attribute is missing or not JSON
    objects. Old Phoenix files come back in the current, rebuildable form (module docstring)."""
    try:
        env_args = json.loads(data.attrs.get("env_args", "{}"))
    except (json.JSONDecodeError, TypeError):
        env_args = {}
    if not isinstance(env_args, dict):
        env_args = {}
    if not isinstance(env_args.get("phoenix"), dict):
        env_args["phoenix"] = {}
    _upgrade_legacy_env_args(env_args)
    return env_args


def check_vocabulary(data: h5py.Group, path: Path | str) -> None:
    """Refuse a file annotated with another motion vocabulary."""
    vocab = read_vocabulary(data)
    if vocab is not None and list(vocab) != list(VOCABULARY):
        raise DatasetError(f"{path}: annotated with a different motion vocabulary; re-annotate it with `phoenix annotate {path}`")


def open_data_group(f: h5py.File, path: Path | str) -> h5py.Group:
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise DatasetError(f"{path}: no 'data' group; not a robomimic-format file")
    return f["data"]


def write_motion_metadata(data: h5py.Group, threshold: float, window: int) -> None:
    data.attrs["motion_vocabulary"] = json.dumps(list(VOCABULARY))
    data.attrs["motion_vocabulary_hash"] = vocabulary_hash()
    data.attrs["motion_threshold"] = float(threshold)
    data.attrs["motion_window"] = int(window)


def write_motion_index(demo: h5py.Group, motion_index: np.ndarray) -> None:
    if "motion_index" in demo:
        del demo["motion_index"]
    demo.create_dataset("motion_index", data=np.asarray(motion_index, dtype=np.int64))


def annotate_file(
    path: Path | str, threshold: float = DEFAULT_THRESHOLD, window: int = DEFAULT_WINDOW
) -> dict[str, int]:
    """Write `motion_index` into every demo of a robomimic file; returns steps per demo.

    Every demo is checked before anything is written, so a bad file is left untouched.
    """
    with open_dataset(path, "r+") as f:
        data = open_data_group(f, path)
        keys = demo_keys(data)
        if not keys:
            raise DatasetError(f"{path}: 'data' has no demo_* groups")
        labels: dict[str, np.ndarray] = {}
        for key in keys:
            if "actions" not in data[key]:
                raise DatasetError(f"{path}: {key} has no 'actions' dataset")
            actions = data[key]["actions"][()]
            if actions.ndim != 2 or actions.shape[1] < 7:
                raise DatasetError(f"{path}: {key}/actions has shape {actions.shape}, expected (T, 7)")
            if not np.isfinite(actions).all():
                raise DatasetError(f"{path}: {key}/actions contains NaN or inf")
            labels[key] = annotate_actions(actions, threshold, window)
        for key, motion_index in labels.items():
            write_motion_index(data[key], motion_index)
        write_motion_metadata(data, threshold, window)
    return {k: len(v) for k, v in labels.items()}


def read_vocabulary(data: h5py.Group) -> list[str] | None:
    raw = data.attrs.get("motion_vocabulary")
    return None if raw is None else json.loads(raw)
