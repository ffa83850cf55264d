"""One scripted-expert episode: run it (`run_episode`) and hold what it recorded (`Episode`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.simulator.demos.perturbation import Perturbation, Perturber
from services.simulator.environment import TaskEnv

OBS_KEYS = {"eef_pos": "robot0_eef_pos", "eef_quat": "robot0_eef_quat", "gripper_qpos": "robot0_gripper_qpos"}


@dataclass
class Episode:
    seed: int
    success: bool
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    images: dict[str, np.ndarray]  # camera -> (T, H, W, 3)
    proprio: dict[str, np.ndarray]  # robomimic key -> (T, d)
    subgoals: list[str]
    executed: np.ndarray | None = None  # the executed actions, when they differ (perturbed runs)
    probes: np.ndarray | None = None  # (T,) bool: steps executed by a probe (runs with probes)

    @property
    def length(self) -> int:
        return len(self.actions)


def run_episode(
    env: TaskEnv, seed: int, perturbation: Perturbation = Perturbation(), max_steps: int | None = None
) -> Episode:
    """One expert episode from reset(seed) until success or the horizon (or `max_steps` steps:
    a short piece of an episode, for tests)."""
    from services.simulator.experts import make_expert

    expert = make_expert(env.spec.name)
    perturb = Perturber(perturbation, seed) if perturbation.active else None
    obs = env.reset(seed)
    limit = env.horizon if max_steps is None else min(env.horizon, max_steps)
    states, actions, executed, probes, rewards, subgoals = [], [], [], [], [], []
    images: dict[str, list] = {cam: [] for cam in env.cameras}
    proprio: dict[str, list] = {key: [] for key in OBS_KEYS.values()}
    success = False
    while env.step_count < limit:
        state = env.privileged()
        action = expert.act(state)
        states.append(env.sim_state())
        subgoals.append(expert.phase(state).subgoal)
        for cam in env.cameras:
            images[cam].append(obs.images[cam])
        for attr, key in OBS_KEYS.items():
            proprio[key].append(getattr(obs, attr))
        run = perturb(action) if perturb else action
        obs, reward, done, success = env.step(run)
        actions.append(action)
        executed.append(run)
        probes.append(bool(perturb and perturb.probing))
        rewards.append(reward)
        if done:
            break
    return Episode(
        seed=seed,
        success=success,
        states=np.asarray(states),
        actions=np.asarray(actions, dtype=np.float64),
        rewards=np.asarray(rewards, dtype=np.float64),
        images={cam: np.asarray(frames, dtype=np.uint8) for cam, frames in images.items()},
        proprio={key: np.asarray(values, dtype=np.float64) for key, values in proprio.items()},
        subgoals=subgoals,
        executed=np.asarray(executed, dtype=np.float64) if perturb else None,
        probes=np.asarray(probes, dtype=bool) if perturbation.probe_prob > 0 else None,
    )
