"""Perturbed demonstrations: what the executed action is when it is not the expert's own.

DART-style: with a `Perturbation`, the *executed* action gets Gaussian noise and, now and then,
a short burst of a random push, while the recorded `actions` stay the expert's own. The expert
is reactive, so the episode then shows it recovering from states off its nominal path -- exactly
the states a learned policy drifts into, and the corrective instructions (e.g. "backward and
upward") that a clean expert never issues. The executed actions are kept in `actions_executed`,
so `states` still replay exactly.

Probes (`probe_prob`): at an instruction tick, now and then, the expert is overridden for one
whole tick (4 steps) by a clean move along one of the vocabulary's 18 directions, gripper held.
The steps are marked in `probes`; the policy's dataset turns each probe into a sample of its
own instruction (hindsight: the instruction is what the executed actions did). Scripted demos
hold almost no "move left with gripper open" from a state where the expert would go down; the
probes give every direction from the states the demos visit, so the codebook has to steer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from phoenix.annotation import DEFAULT_WINDOW
from phoenix.vocabulary import DIRECTION_PAIRS, DIRECTIONS, direction_vector, instruction_index


@dataclass(frozen=True)
class Perturbation:
    """Noise and pushes on the executed translation (never on the gripper, so grasps are the
    expert's), and probes (the gripper held at the expert's command of the probe's first step)."""

    noise: float = 0.0  # std of the Gaussian added to the xyz action every step
    burst_prob: float = 0.0  # chance per step of starting a random push
    burst_steps: tuple[int, int] = (3, 7)  # a push lasts this many steps (low, high exclusive)
    burst_scale: float = 0.5  # xyz action magnitude of a push
    probe_prob: float = 0.0  # chance per instruction tick of a one-tick probe (see module doc)
    probe_scale: tuple[float, float] = (0.3, 0.8)  # xyz action magnitude of a probe, uniform

    @property
    def active(self) -> bool:
        return self.noise > 0 or self.burst_prob > 0 or self.probe_prob > 0

    @classmethod
    def from_dict(cls, raw: dict) -> "Perturbation":
        """The inverse of `dataclasses.asdict` after a JSON round trip (lists back to tuples)."""
        return cls(**{
            **raw,
            "burst_steps": tuple(raw.get("burst_steps", cls.burst_steps)),
            "probe_scale": tuple(raw.get("probe_scale", cls.probe_scale)),
        })

    def validate(self) -> "Perturbation":
        for name in ("noise", "burst_prob", "probe_prob"):
            value = getattr(self, name)
            if not 0 <= value <= 1:
                raise ValueError(f"{name}: must be in [0, 1], got {value}")
        low, high = self.probe_scale
        if not 0 < low <= high <= 1:
            raise ValueError(f"probe_scale: must be 0 < low <= high <= 1, got {self.probe_scale}")
        return self


# The vocabulary's directions as unit vectors: the singles, then the pairs.
_PROBE_SINGLES = np.array([direction_vector(instruction_index((d,), "open")) for d in DIRECTIONS])
_PROBE_PAIRS = np.array([direction_vector(instruction_index(pair, "open")) for pair in DIRECTION_PAIRS]) / np.sqrt(2)


class Perturber:
    """Turns the expert's action into the executed one, reproducibly from the episode seed."""

    def __init__(self, spec: Perturbation, seed: int) -> None:
        self.spec, self.rng = spec, np.random.default_rng([seed, 0xDA27])
        self.push, self.left = np.zeros(3), 0
        # Probes draw from their own stream, so adding them leaves noise and pushes unchanged.
        self.probe_rng = np.random.default_rng([seed, 0x960BE])
        self.probe, self.probe_left, self.step = np.zeros(7), 0, 0
        self.probing = False  # whether the last executed action was a probe's

    def _maybe_start_probe(self, action: np.ndarray) -> None:
        if self.step % DEFAULT_WINDOW or self.probe_rng.random() >= self.spec.probe_prob:
            return
        # Half single directions (6), half pairs (12): the singles are what a person commands most.
        choices = _PROBE_SINGLES if self.probe_rng.random() < 0.5 else _PROBE_PAIRS
        direction = choices[self.probe_rng.integers(len(choices))]
        self.probe = np.array(action, dtype=np.float64)  # rotation and gripper: the expert's, held
        self.probe[:3] = self.probe_rng.uniform(*self.spec.probe_scale) * direction
        self.probe_left = DEFAULT_WINDOW

    def __call__(self, action: np.ndarray) -> np.ndarray:
        if self.spec.probe_prob > 0 and self.probe_left == 0:
            self._maybe_start_probe(action)
        self.step += 1
        self.probing = self.probe_left > 0
        if self.probing:
            self.probe_left -= 1
            return np.clip(self.probe, -1.0, 1.0)
        out = np.array(action, dtype=np.float64)
        if self.left == 0 and self.rng.random() < self.spec.burst_prob:
            direction = self.rng.normal(size=3)
            self.push = self.spec.burst_scale * direction / (np.linalg.norm(direction) + 1e-9)
            self.left = int(self.rng.integers(*self.spec.burst_steps))
        if self.left > 0:
            out[:3] = self.push
            self.left -= 1
        if self.spec.noise > 0:
            out[:3] += self.rng.normal(0.0, self.spec.noise, size=3)
        return np.clip(out, -1.0, 1.0)

