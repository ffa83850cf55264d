"""The scripted corrector: the paper's human corrector, in simulation.

From the privileged simulator state and a proposed instruction it gives a verdict: whether the
proposal is a failure, what kind (a failure type from the taxonomy below, with a one-sentence
reflection that names the objects and reads back to its type), the correction goal (the scripted
expert's current subgoal) and the corrected instruction (the oracle look-ahead's).

Two layers, kept apart on purpose:
- the *disagreement* between proposal and oracle, mechanical and task-free (`disagreement`):
  gripper state, opposite sign on an axis, slight adjustment vs a move, a missing or an extra
  axis. The failure rule (`FailureRule`) says which of these kinds count as failures; it is set
  from closed-loop measurements (docs/benchmarks.md, "MCM ceiling"), not from taste.
- the *failure type*, semantic, from the expert's phase and the disagreement (`failure_type`):
  what a person would say went wrong ("the gripper is not above the red cube"); the types and
  their reflection templates are shared in `phoenix/failures.py`.

The corrector runs where the privileged state is (in process, or in the simulator service's
`GET /v1/sessions/{id}/oracle`), never inside the MCM, which sees only what a robot gives it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from phoenix.failures import DISAGREEMENTS, disagreement, reflection
from phoenix.vocabulary import DIRECTION_AXES, SLIGHT_ADJUSTMENT_INDEX, decompose


# The frozen failure rule of a task and its MPM's camera, from their ceiling rows (docs/benchmarks.md,
# "MCM ceiling" and session 22): a kind whose correction does not change closed-loop success is
# not a failure. A rule describes one MPM's mistakes, and an MPM that looks through another camera
# makes other mistakes, so the camera is part of the key.
# - Stack_D0, agentview MPM (seeds 100000-100019): correcting only the gripper disagreements took
#   the MPM from 11/20 to 20/20, as correcting everything did; each direction kind alone left
#   success within its interval (11-12/20).
# - Stack_D0, wrist MPM (60 demos, seeds 100000-100049): the MPM alone 34/50, everything
#   corrected 49/50; slight-vs-move alone 44/50 (won 10, lost 0) and an extra axis alone 42/50
#   (won 11, lost 3), the two together 47/50 (won 13, lost 0); gripper 35/50, opposite 35/50 and a
#   missing axis 31/50 alone no change. The agentview MPM's gripper mistakes are gone through the
#   wrist; what is wrong now is how far it asks to move (a slight step for a move, an axis too many).
# - StackThree_D0 (seeds 100000-100049 / 100000-100019): gripper alone left the MPM where it was
#   (15/50 against 17/50); a missing axis alone (the MPM leaving out one of the two directions
#   the expert moves in, so the arm never lines up over a cube) is the kind that costs episodes.
# - Coffee_D0 (seeds 100000-100019, the 100-demo policy and MPM): the MPM alone 10/20, every
#   kind corrected 20/20; opposite signs alone 15/20, a missing axis alone 11/20, the two together
#   20/20; gripper, extra axis and slight-vs-move alone 10/20 each. The direction mistakes of the
#   approach to the pod cost its episodes.
FROZEN_RULES: dict[tuple[str, str], str] = {
    ("Stack_D0", "agentview"): "gripper",
    ("Stack_D0", "robot0_eye_in_hand"): "slight_vs_move,extra_axis",
    ("StackThree_D0", "agentview"): "missing_axis",
    ("Coffee_D0", "agentview"): "opposite,missing_axis",
}
FROZEN_RULE = "gripper"  # a task without ceiling rows of its own


def frozen_rule(task: str, mpm_camera: str = "agentview") -> str:
    """The failure rule measured for `task` with an MPM looking through `mpm_camera` (its ceiling
    rows); a camera without rows of its own gets the task's agentview rule, a task without rows
    `FROZEN_RULE`."""
    return FROZEN_RULES.get((task, mpm_camera)) or FROZEN_RULES.get((task, "agentview"), FROZEN_RULE)


@dataclass(frozen=True)
class FailureRule:
    """Which disagreement kinds are failures. `ALL` flags every disagreement."""

    kinds: frozenset[str] = frozenset(DISAGREEMENTS)

    def __post_init__(self) -> None:
        unknown = set(self.kinds) - set(DISAGREEMENTS)
        if unknown:
            raise ValueError(f"unknown disagreement kind(s) {sorted(unknown)}; known: {', '.join(DISAGREEMENTS)}")

    @classmethod
    def parse(cls, text: str) -> "FailureRule":
        """'all' or a comma-separated list of kinds."""
        text = text.strip()
        if text == "all":
            return cls()
        return cls(frozenset(k.strip() for k in text.split(",") if k.strip()))

    def is_failure(self, kind: str | None) -> bool:
        return kind is not None and kind in self.kinds


# -- the taxonomy -------------------------------------------------------------------------------
# Phases of the scripted experts (services/simulator/experts), grouped by what the gripper is doing.
REACHING = {"approach", "descend", "approach_lid"}
GRASPING = {"grasp"}
REGRASPING = {"regrasp"}
RELEASING = {"release"}
CARRYING = {"lift", "carry", "align", "lower", "place", "insert", "back_off", "close_lid"}

def failure_type(phase: str, kind: str, proposal: int, oracle: int) -> str:
    """The semantic failure type of a disagreement in an expert phase."""
    mine, wanted = decompose(proposal), decompose(oracle)
    if kind == "slight_vs_move":
        return "idle" if proposal == SLIGHT_ADJUSTMENT_INDEX else "overshooting"
    if phase in REGRASPING:
        return "grasp_missed"
    if kind == "gripper":
        if phase in REACHING:
            return "closing_too_early" if mine[1] == "closed" else "wrong_direction"
        if phase in GRASPING:
            return "not_closing" if mine[1] == "open" else "wrong_direction"
        if phase in CARRYING:
            return "released_too_early" if mine[1] == "open" else "wrong_direction"
        if phase in RELEASING:
            return "not_releasing" if mine[1] == "closed" else "wrong_direction"
        return "wrong_direction"
    if phase in REACHING:
        wants_down, goes_down = "downward" in wanted[0], "downward" in mine[0]
        horizontal = [d for d in wanted[0] if DIRECTION_AXES[d][0] != 2]
        if goes_down and horizontal:
            return "descending_before_aligned"
        if wants_down and not horizontal:
            return "not_descending"
        return "not_above_object"
    if phase in CARRYING:
        return "carrying_wrong_way"
    return "wrong_direction"


# -- the verdict --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Verdict:
    proposal: int
    oracle: int  # the corrected instruction: the oracle look-ahead's
    phase: str
    goal: str  # the expert's current subgoal
    disagreement: str | None
    failure: bool
    failure_type: str | None = None
    reflection: str | None = None
    decided: int = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "decided", self.oracle if self.failure else self.proposal)


def judge(proposal: int, oracle: int, phase: str, goal: str, rule: FailureRule) -> Verdict:
    kind = disagreement(proposal, oracle)
    if not rule.is_failure(kind):
        return Verdict(proposal, oracle, phase, goal, kind, False)
    assert kind is not None
    failure = failure_type(phase, kind, proposal, oracle)
    return Verdict(proposal, oracle, phase, goal, kind, True, failure, reflection(failure, goal))


class ScriptedCorrector:
    """Judges proposals at simulator states: the oracle's look-ahead plus the expert's phase."""

    def __init__(self, task: str, model_xml: str | None = None, *, threshold: float = 0.3,
                 variant: str | None = None, rule: FailureRule = FailureRule()) -> None:
        from services.simulator.experts import make_expert
        from services.simulator.oracle import LookaheadOracle

        self.oracle = LookaheadOracle(task, model_xml, threshold, variant=variant)
        self.expert = make_expert(task)
        self.rule = rule

    def set_model(self, model_xml: str) -> None:
        self.oracle.set_model(model_xml)

    def look(self, sim_state: np.ndarray, gripper_command: np.ndarray | None = None) -> tuple[int, str, str]:
        """(oracle instruction, expert phase, its subgoal) at a state and gripper command
        (`TaskEnv.gripper_command`, which the look-ahead needs: `LookaheadOracle.instruction`)."""
        oracle, start = self.oracle.look(sim_state, gripper_command)
        phase = self.expert.phase(start)
        return oracle, phase.name, phase.subgoal

    def verdict(self, sim_state: np.ndarray, proposal: int, rule: FailureRule | None = None,
                gripper_command: np.ndarray | None = None) -> Verdict:
        oracle, phase, goal = self.look(sim_state, gripper_command)
        return judge(proposal, oracle, phase, goal, rule or self.rule)

    def close(self) -> None:
        self.oracle.close()
