"""The scripted corrector: disagreement kinds, the failure rule, the failure-type taxonomy and
its reflections (which read back to their type), pinned on hand-made cases and real states."""

from __future__ import annotations

import pytest

from phoenix.failures import FAILURE_TYPES, read_failure_type, reflection, subgoal_objects
from phoenix.vocabulary import SLIGHT_ADJUSTMENT_INDEX, instruction_index
from phoenix.failures import DISAGREEMENTS, disagreement
from services.simulator.correction import FailureRule, judge


def ix(*directions: str, gripper: str = "open") -> int:
    return instruction_index(tuple(sorted(directions)), gripper)


@pytest.mark.parametrize(
    "proposal, oracle, kind",
    [
        (ix("left"), ix("left"), None),
        (SLIGHT_ADJUSTMENT_INDEX, ix("left"), "slight_vs_move"),
        (ix("downward"), SLIGHT_ADJUSTMENT_INDEX, "slight_vs_move"),
        (ix("left", gripper="closed"), ix("left"), "gripper"),
        (ix("right", gripper="closed"), ix("left"), "gripper"),  # gripper outranks direction
        (ix("right"), ix("left"), "opposite"),
        (ix("right", "upward"), ix("left", "upward"), "opposite"),
        (ix("upward"), ix("left", "upward"), "missing_axis"),
        (ix("forward"), ix("left"), "missing_axis"),  # a swap misses the wanted axis
        (ix("left", "upward"), ix("left"), "extra_axis"),
    ],
)
def test_disagreement_kinds(proposal, oracle, kind):
    assert disagreement(proposal, oracle) == kind


def test_the_failure_rule_flags_only_its_kinds():
    rule = FailureRule.parse("gripper,opposite")
    assert rule.is_failure("gripper") and rule.is_failure("opposite")
    assert not rule.is_failure("extra_axis") and not rule.is_failure(None)
    assert FailureRule.parse("all").kinds == frozenset(DISAGREEMENTS)
    with pytest.raises(ValueError, match="unknown disagreement kind"):
        FailureRule.parse("gripper,sideways")


def test_each_task_has_the_frozen_rule_its_ceiling_rows_measured():
    from services.simulator.environment import CAMERAS
    from services.simulator.correction import FROZEN_RULE, FROZEN_RULES, frozen_rule
    from services.simulator.tasks import TASKS

    assert frozen_rule("Stack_D0") == "gripper" and frozen_rule("StackThree_D0") == "missing_axis"
    assert FailureRule.parse(frozen_rule("Coffee_D0")).kinds == {"opposite", "missing_axis"}
    assert frozen_rule("Lift") == FROZEN_RULE  # no rows of its own
    # A wrist MPM makes other mistakes than an agentview one: its rule is its own (session 22).
    assert frozen_rule("Stack_D0", "robot0_eye_in_hand") != frozen_rule("Stack_D0", "agentview")
    # A camera without rows of its own falls back to the task's agentview rule.
    assert frozen_rule("Coffee_D0", "robot0_eye_in_hand") == frozen_rule("Coffee_D0")
    for (task, camera), rule in FROZEN_RULES.items():
        assert task in TASKS and camera in CAMERAS and FailureRule.parse(rule).kinds


@pytest.mark.parametrize(
    "phase, proposal, oracle, expected",
    [
        ("approach", ix("upward"), ix("left"), "not_above_object"),
        ("descend", ix("downward"), ix("left"), "descending_before_aligned"),
        ("descend", ix("left"), ix("downward"), "not_descending"),
        ("descend", ix("downward", gripper="closed"), ix("downward"), "closing_too_early"),
        ("grasp", ix("downward"), ix("downward", gripper="closed"), "not_closing"),
        ("regrasp", ix("left", gripper="closed"), ix("upward"), "grasp_missed"),
        ("carry", ix("forward"), ix("forward", gripper="closed"), "released_too_early"),
        ("carry", ix("backward", gripper="closed"), ix("forward", gripper="closed"), "carrying_wrong_way"),
        ("release", ix("upward", gripper="closed"), ix("upward"), "not_releasing"),
        ("carry", SLIGHT_ADJUSTMENT_INDEX, ix("forward", gripper="closed"), "idle"),
        ("place", ix("downward", gripper="closed"), SLIGHT_ADJUSTMENT_INDEX, "overshooting"),
        ("retreat", ix("downward"), ix("upward"), "wrong_direction"),
    ],
)
def test_failure_types_from_phase_and_disagreement(phase, proposal, oracle, expected):
    verdict = judge(proposal, oracle, phase, "place the red cube on the green cube", FailureRule())
    assert verdict.failure and verdict.failure_type == expected and verdict.decided == oracle
    assert read_failure_type(verdict.reflection) == expected  # the sentence reads back to its type


def test_no_failure_keeps_the_proposal_and_an_unflagged_kind_is_not_a_failure():
    same = judge(ix("left"), ix("left"), "approach", "grasp the red cube", FailureRule())
    assert not same.failure and same.decided == same.proposal and same.reflection is None
    unflagged = judge(ix("left", "upward"), ix("left"), "approach", "grasp the red cube", FailureRule.parse("gripper"))
    assert unflagged.disagreement == "extra_axis" and not unflagged.failure and unflagged.decided == ix("left", "upward")
    assert unflagged.goal == "grasp the red cube" and unflagged.oracle == ix("left")


def test_reflections_name_the_objects_and_every_type_reads_back():
    assert subgoal_objects("place the red cube on the green cube") == ("the red cube", "the green cube")
    assert subgoal_objects("insert the pod into the holder") == ("the pod", "the holder")
    assert subgoal_objects("move away from the pod")[0] == "the pod"
    assert reflection("not_above_object", "grasp the red cube") == "The gripper is not above the red cube."
    assert reflection("carrying_wrong_way", "place the red cube on the green cube") == (
        "The red cube is being moved away from the green cube.")
    for kind in FAILURE_TYPES:
        for goal in ("grasp the red cube", "insert the pod into the holder", "close the lid of the coffee machine"):
            assert read_failure_type(reflection(kind, goal)) == kind
    assert read_failure_type("Everything is fine.") is None


def test_the_scripted_corrector_at_a_real_state():
    """Stack_D0 at reset: the expert approaches the red cube; going up instead is a failure."""
    from services.simulator.correction import ScriptedCorrector
    from services.simulator.environment import TaskEnv

    env = TaskEnv("Stack_D0", cameras=(), seed=3)
    corrector = ScriptedCorrector("Stack_D0", env.model_xml())
    try:
        env.reset(3)
        state = env.sim_state()
        agree = corrector.verdict(state, corrector.oracle.instruction(state))
        assert not agree.failure and agree.phase == "approach" and "red cube" in agree.goal
        wrong = corrector.verdict(state, ix("upward", gripper="closed"))
        assert wrong.failure and wrong.decided == agree.oracle and wrong.failure_type == "closing_too_early"
        assert "red cube" in wrong.reflection
    finally:
        corrector.close()
        env.close()


def test_the_cli_default_rule_follows_the_mpms_camera(tmp_path):
    # `corrections collect` and `eval policy --judge` default to the rule of the MPM they are given.
    from orchestrator.cli import _frozen_rule
    from phoenix.mllm.checkpoint import MLLMMeta
    from services.simulator.correction import frozen_rule

    wrist = tmp_path / "wrist_mpm"
    wrist.mkdir()
    (wrist / "config.json").write_text("{}")
    MLLMMeta(purpose="mpm", preset="cpu", vocabulary_hash="x", extra={"camera": "robot0_eye_in_hand"}).save(wrist)
    assert _frozen_rule("Stack_D0", wrist) == frozen_rule("Stack_D0", "robot0_eye_in_hand")
    assert _frozen_rule("Stack_D0", None) == frozen_rule("Stack_D0") == "gripper"
    assert _frozen_rule("Stack_D0", tmp_path / "missing") == "gripper"  # the caller's own check names it
