"""One task environment: robosuite underneath, upright images, privileged state, our horizon.

`TaskEnv` is what the server's sessions, the experts and the demo collector all use, so they
see the same observations. Images come out upright (robosuite renders bottom-up: flipped here,
once). Quaternions are xyzw, as robosuite's observations give them.

`make_arguments` is the one place that says how a task's robosuite environment is built: TaskEnv
calls `robosuite.make(env_name, **env_kwargs, seed=...)` with it, and `env_args` writes the same
(JSON) into demo files, so `robosuite.make(env_name, **env_kwargs)` after
`import services.simulator.envs` (ENV_MODULE, named in env_args["phoenix"]["env_module"])
rebuilds the environment a file was collected in.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from services.simulator.robosuite_log import quiet_robosuite
from services.simulator.tasks import CONTROL_FREQ, TaskSpec, get_task

quiet_robosuite()

ACTION_DIM = 7
CAMERAS = ("agentview", "robot0_eye_in_hand")
MAX_IMAGE_SIZE = 512
ROBOT = "Panda"
CONTROLLER = "BASIC"  # robosuite's composite controller: OSC_POSE on the Panda's arm, the gripper
ENV_MODULE = "services.simulator.envs"  # importing it registers our environment classes
ROBOMIMIC_ROBOSUITE_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE

# MuJoCo keeps the last parsed model process-wide (mj_saveLastXML); environments parse and read
# it under this lock, so each keeps its own model's XML even with several in one process.
_MUJOCO_PARSE = threading.Lock()


def controller_configs() -> dict:
    """robosuite's BASIC composite controller for the Panda, as robosuite's own demo files store
    it (`load_composite_controller_config`; JSON)."""
    from robosuite.controllers import load_composite_controller_config

    return load_composite_controller_config(controller=CONTROLLER, robot=ROBOT)


def _json_value(value):
    if isinstance(value, (tuple, list)):
        return [_json_value(v) for v in value]
    return value


def make_arguments(
    task: str, variant: str | None, cameras: tuple[str, ...], image_size: int
) -> tuple[str, dict]:
    """(env_name, env_kwargs): what `robosuite.make` gets for a task (JSON-serialisable; the
    episode seed is not in it)."""
    spec = get_task(task, variant)
    env_name, task_kwargs = spec.environment(variant)
    render = bool(cameras)
    kwargs = {
        "robots": [ROBOT],
        "controller_configs": controller_configs(),
        "has_renderer": False,
        "has_offscreen_renderer": render,
        "use_camera_obs": render,
        "use_object_obs": False,
        "camera_names": list(cameras) or ["agentview"],
        "camera_heights": image_size,
        "camera_widths": image_size,
        "control_freq": CONTROL_FREQ,
        "horizon": spec.horizon,
        "ignore_done": True,  # we own the horizon
        "hard_reset": False,
        "reward_shaping": False,
        # The task's own arguments (a colour, regions): JSON lists where the registry has tuples.
        **{k: _json_value(v) for k, v in task_kwargs.items()},
    }
    return env_name, kwargs


@dataclass
class Observation:
    images: dict[str, np.ndarray]  # camera -> uint8 (H, W, 3), upright
    eef_pos: np.ndarray  # (3,)
    eef_quat: np.ndarray  # (4,) xyzw
    gripper_qpos: np.ndarray  # (2,)
    step: int

    @property
    def proprio(self) -> np.ndarray:
        """The 9-D proprio vector of the policy: eef pos, eef quat, gripper qpos."""
        return np.concatenate([self.eef_pos, self.eef_quat, self.gripper_qpos]).astype(np.float32)


@dataclass
class ObjectPose:
    pos: np.ndarray
    quat: np.ndarray  # xyzw
    grasped: bool


@dataclass
class PrivilegedState:
    """Simulator-side truth for scripted experts and correctors (never given to a policy)."""

    task: str
    step: int
    eef_pos: np.ndarray
    eef_quat: np.ndarray  # xyzw
    gripper_qpos: np.ndarray
    objects: dict[str, ObjectPose]
    table_height: float
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # e.g. the can's bin, the peg
    success: bool = False
    variant: str | None = None  # the task's disruption (experts word their subgoals by it)


def _quat_wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.array([q[1], q[2], q[3], q[0]], dtype=np.float64)


def _seed_samplers(sampler, rng: np.random.Generator) -> None:
    """Point a (possibly composite) placement sampler at one generator (None: the env places
    its objects itself from `env.rng`)."""
    if sampler is None:
        return
    sampler.rng = rng
    for child in getattr(sampler, "samplers", {}).values():
        _seed_samplers(child, rng)


class TaskEnv:
    """A robosuite environment for one of our tasks, with our observation format."""

    def __init__(
        self,
        task: str,
        *,
        variant: str | None = None,
        cameras: tuple[str, ...] = ("agentview",),
        image_size: int = 84,
        shadows: bool = False,
        reflections: bool = False,
        seed: int | None = None,
    ) -> None:
        self.spec: TaskSpec = get_task(task, variant)
        self.variant = variant
        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera(s) {unknown}; known: {list(CAMERAS)}")
        if not 8 <= image_size <= MAX_IMAGE_SIZE:
            raise ValueError(f"image_size must be in 8..{MAX_IMAGE_SIZE}, got {image_size}")
        self.cameras = tuple(cameras)
        self.image_size = image_size
        self.shadows = shadows
        self.reflections = reflections
        with _MUJOCO_PARSE:
            self.env = self._make(seed)
            self._xml = self.env.sim.model.get_xml()  # this model's, read while it is the last parsed
        self.horizon = self.spec.horizon
        self._step = 0
        self._objects = {o.name: o for o in self.env.model.mujoco_objects}
        self._last_obs: dict | None = None
        self._model_xml: str | None = None  # the model `use_model` loaded, until a reset rebuilds it

    # -- construction ---------------------------------------------------------------------------
    def _make(self, seed: int | None):
        import robosuite

        import services.simulator.envs  # noqa: F401  (registers our environment classes)

        env_name, kwargs = make_arguments(self.spec.name, self.variant, self.cameras, self.image_size)
        return robosuite.make(env_name, seed=seed, **kwargs)

    def _make_context_current(self) -> None:
        """Several envs in one thread each own a GL context; render into ours."""
        ctx = getattr(self.env.sim, "_render_context_offscreen", None)
        if ctx is not None:
            ctx.gl_ctx.make_current()

    def _apply_render_options(self) -> None:
        """Shadows and reflections off by default: on llvmpipe they triple the cost of a frame.

        The skybox is always off (no camera of ours sees it past the arena walls).
        """
        import mujoco

        if not self.shadows:
            self.env.sim.model.light_castshadow[:] = 0
        ctx = getattr(self.env.sim, "_render_context_offscreen", None)
        if ctx is not None:
            ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.reflections)
            ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0

    def use_model(self, model_xml: str) -> None:
        """Rebuild on this exact MJCF model (an episode's object sizes and placements), to set its
        stored states; nothing to do when it is the model this call loaded last."""
        if model_xml != self._model_xml:
            with _MUJOCO_PARSE:
                self.env.reset_from_xml_string(model_xml)
                self._xml = self.env.sim.model.get_xml()
            self._model_xml = model_xml

    # -- episode --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Observation:
        if seed is not None:
            self.env.rng = np.random.default_rng(seed)
            _seed_samplers(self.env.placement_initializer, self.env.rng)
        self._apply_render_options()
        self._make_context_current()
        self._last_obs = self.env.reset()
        self._model_xml = None  # a reset may rebuild the model from the task's own
        self._apply_render_options()
        self._step = 0
        return self.observation()

    def step(self, action: np.ndarray, render: bool = True) -> tuple[Observation, float, bool, bool]:
        """One 20 Hz control step; returns (observation, reward, done, success). `render=False`
        skips the cameras (a step whose frame no model reads): its images are the last ones
        rendered, stale by the steps skipped."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        self._make_context_current()
        if render:
            self._last_obs, reward, _, _ = self.env.step(action)
        else:
            previous = self._last_obs
            with self._cameras_off():
                self._last_obs, reward, _, _ = self.env.step(action)
            if previous is not None:  # the frames keep the last rendered images
                for cam in self.cameras:
                    self._last_obs[f"{cam}_image"] = previous[f"{cam}_image"]
        self._step += 1
        success = self.success()
        done = success or self._step >= self.horizon
        return self.observation(), float(reward), done, success

    @contextlib.contextmanager
    def _cameras_off(self) -> Iterator[None]:
        """The cameras skipped for the steps inside (a disabled robosuite observable is not
        sampled: its camera is not rendered). `set_enabled` also resets an observable's sampling
        clock, which would move its next sample from the last substep of a control step to the
        first (a frame one step stale); the clock is put back as it was, since the skipped steps
        are whole sampling periods."""
        observables = [self.env._observables[f"{cam}_image"] for cam in self.cameras]
        clocks = [(o._time_since_last_sample, o._sampled, o._current_delay) for o in observables]
        for o in observables:
            o.set_enabled(False)
        try:
            yield
        finally:
            for o, (elapsed, sampled, delay) in zip(observables, clocks):
                o.set_enabled(True)
                o._time_since_last_sample, o._sampled, o._current_delay = elapsed, sampled, delay

    def success(self) -> bool:
        return bool(self.env._check_success())

    @property
    def step_count(self) -> int:
        return self._step

    # -- observations ---------------------------------------------------------------------------
    def observation(self) -> Observation:
        obs = self._last_obs
        if obs is None:
            raise RuntimeError("reset() the environment before reading observations")
        images = {cam: np.ascontiguousarray(obs[f"{cam}_image"][::-1]) for cam in self.cameras}
        return Observation(
            images=images,
            eef_pos=np.array(obs["robot0_eef_pos"], dtype=np.float64),
            eef_quat=np.array(obs["robot0_eef_quat"], dtype=np.float64),
            gripper_qpos=np.array(obs["robot0_gripper_qpos"], dtype=np.float64),
            step=self._step,
        )

    def privileged(self) -> PrivilegedState:
        env, data = self.env, self.env.sim.data
        gripper = env.robots[0].gripper
        objects = {}
        for short, name in self.spec.objects.items():
            obj = self._objects[name]
            body = env.sim.model.body_name2id(obj.root_body)
            objects[short] = ObjectPose(
                pos=np.array(data.body_xpos[body]),
                quat=_quat_wxyz_to_xyzw(data.body_xquat[body]),
                grasped=bool(env._check_grasp(gripper=gripper, object_geoms=obj)),
            )
        eef_site = env.robots[0].eef_site_id["right"]
        return PrivilegedState(
            task=self.spec.name,
            step=self._step,
            eef_pos=np.array(data.site_xpos[eef_site]),
            eef_quat=np.array(self._last_obs["robot0_eef_quat"]) if self._last_obs else np.zeros(4),
            gripper_qpos=np.array(self._last_obs["robot0_gripper_qpos"]) if self._last_obs else np.zeros(2),
            objects=objects,
            table_height=float(env.table_offset[2]) if hasattr(env, "table_offset") else 0.8,
            targets=self._targets(),
            success=self.success(),
            variant=self.variant,
        )

    def _targets(self) -> dict[str, np.ndarray]:
        env = self.env
        if hasattr(env, "task_targets"):  # our own envs say what their experts need
            return env.task_targets()
        if self.spec.env_name == "PickPlaceCan":
            return {"bin": np.array(env.target_bin_placements[env.object_to_id["can"]])}
        if self.spec.env_name == "NutAssemblySquare":
            data, model = env.sim.data, env.sim.model
            return {
                "peg": np.array(data.body_xpos[env.peg1_body_id]),
                "handle": np.array(data.site_xpos[model.site_name2id("SquareNut_handle_site")]),
            }
        return {}

    # -- raw simulator state (robomimic's `states`) ---------------------------------------------
    def sim_state(self) -> np.ndarray:
        return np.array(self.env.sim.get_state().flatten())

    def _gripper(self):
        robot = self.env.robots[0]
        return robot.gripper[robot.arms[0]]

    def gripper_command(self) -> np.ndarray:
        """The gripper's ramped command: robosuite's gripper model moves it toward the action's sign
        by its `speed` a step (a Panda takes 5 steps to close), so it is controller state that
        MuJoCo's state does not hold. A look-ahead from a copied state continues as this
        environment would only when it starts from this command too."""
        return np.array(self._gripper().current_action, dtype=np.float64)

    def gripper_commands(self, actions: np.ndarray) -> np.ndarray:
        """The command before each of an episode's `actions` (T, 7), replayed from a reset's zero
        command with the gripper model's own ramp: what a stored demonstration does not record."""
        gripper = self._gripper()
        saved = gripper.current_action
        try:
            gripper.current_action = np.zeros(gripper.dof)
            commands = []
            for action in np.asarray(actions, dtype=np.float64):
                commands.append(np.array(gripper.current_action, dtype=np.float64))
                gripper.format_action(action[-gripper.dof:])
        finally:
            gripper.current_action = saved
        return np.stack([np.broadcast_to(c, commands[-1].shape) for c in commands]) if commands else np.zeros((0, 1))

    def set_sim_state(self, state: np.ndarray, gripper_command: np.ndarray | None = None) -> Observation:
        """Set MuJoCo's state and the gripper's ramped command (`gripper_command()`; None: zero, as
        a reset leaves it), so what follows depends on these two and not on this environment's past.

        robosuite's observables keep a sampling clock too: at 20 Hz a step's observation is the
        one sampled at the first substep of the sampling period, and where the period starts
        drifts with the steps taken. It is restarted here as a reset restarts it, so that the
        experts' readings of a state (eef_quat, gripper_qpos) do not depend on what this
        environment stepped through before: a shadow's look-ahead from another episode's state."""
        gripper = self._gripper()
        gripper.current_action = (np.zeros(gripper.dof) if gripper_command is None
                                  else np.array(gripper_command, dtype=np.float64))
        self.env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.env.sim.forward()
        for observable in self.env._observables.values():
            observable.reset()
        self._make_context_current()
        self._last_obs = self.env._get_observations(force_update=True)
        return self.observation()

    def model_xml(self) -> str:
        """The MJCF of this environment's model. Read when the model was parsed: robosuite's
        `sim.model.get_xml()` is MuJoCo's `mj_saveLastXML`, the XML the *process* parsed last,
        which with several environments (a simulator server's sessions) is another's. With
        `hard_reset=False` a model is parsed only at construction and by `use_model`."""
        return self._xml

    def env_args(self) -> dict:
        return env_args(self.spec.name, self.variant, self.cameras, self.image_size)

    def close(self) -> None:
        self.env.close()


def env_args(task: str, variant: str | None, cameras: tuple[str, ...], image_size: int) -> dict:
    """robomimic-style environment metadata (JSON-serialisable) for a dataset's `env_args`:
    `env_name`, `env_version` (robosuite's), `type` and `env_kwargs` as robomimic writes them,
    and ours under `phoenix` (task, variant, task text, and `env_module`: the module to import
    before `robosuite.make(env_name, **env_kwargs)`)."""
    from importlib.metadata import version

    spec = get_task(task, variant)
    env_name, env_kwargs = make_arguments(task, variant, cameras, image_size)
    return {
        "env_name": env_name,
        "env_version": version("robosuite"),
        "type": ROBOMIMIC_ROBOSUITE_TYPE,
        "env_kwargs": env_kwargs,
        "phoenix": {"task": spec.name, "variant": variant, "description": spec.text(variant), "env_module": ENV_MODULE},
    }
