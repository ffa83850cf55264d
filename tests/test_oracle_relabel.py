"""`phoenix demos relabel`: the oracle's look-ahead instruction for every stored state."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from phoenix.cli import app
from phoenix.robomimic_io import DatasetError
from services.simulator.demos import CollectConfig, collect
from services.simulator.oracle import ORACLE_KEY, LookaheadOracle, relabel_file

cli = CliRunner()


@pytest.fixture(scope="module")
def clean_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("relabel") / "lift.hdf5"
    collect(CollectConfig(task="Lift", n=1, out=out, image_size=32, cameras=("agentview",)))
    return out


def test_relabel_writes_the_oracle_at_every_state_and_keeps_motion_index(clean_demo):
    with h5py.File(clean_demo) as f:
        before = f["data/demo_0/motion_index"][()]
        states, xml = f["data/demo_0/states"][()], str(f["data/demo_0"].attrs["model_file"])
        actions = f["data/demo_0/actions"][()]
    summary = relabel_file(clean_demo, progress=False)
    assert (summary.demos, summary.relabelled, summary.steps) == (1, 1, len(states))
    with h5py.File(clean_demo) as f:
        labels = f[f"data/demo_0/{ORACLE_KEY}"][()]
        np.testing.assert_array_equal(f["data/demo_0/motion_index"][()], before)  # untouched
    oracle = LookaheadOracle("Lift", xml)
    try:
        commands = oracle.shadow.gripper_commands(actions)  # a demo stores no gripper command: replayed
        for t in (0, len(states) // 2, len(states) - 1):
            assert labels[t] == oracle.instruction(states[t], commands[t])
    finally:
        oracle.close()
    # On a clean demo the look-ahead is what the expert then did, almost everywhere.
    assert summary.agreement >= 0.85 and summary.agreement == pytest.approx(float(np.mean(labels == before)))
    # A second run has nothing left to do; --overwrite recomputes.
    assert relabel_file(clean_demo, progress=False).relabelled == 0
    result = cli.invoke(app, ["demos", "relabel", str(clean_demo), "--overwrite"])
    assert result.exit_code == 0 and "1/1 demos relabelled" in result.output


def test_first_relabels_only_the_demos_the_expert_source_reads(clean_demo, tmp_path):
    two = tmp_path / "two.hdf5"
    with h5py.File(clean_demo) as src, h5py.File(two, "w") as dst:
        src.copy(src["data"], dst, name="data")
        dst["data"].copy(dst["data/demo_0"], dst["data"], name="demo_1")
    result = cli.invoke(app, ["demos", "relabel", str(two), "--key", "motion_index_first", "--first", "1"])
    assert result.exit_code == 0 and "1/1 demos relabelled" in result.output
    with h5py.File(two) as f:
        assert "motion_index_first" in f["data/demo_0"] and "motion_index_first" not in f["data/demo_1"]
    assert cli.invoke(app, ["demos", "relabel", str(two), "--first", "0"]).exit_code == 2


def test_bad_keys_and_files_are_refused(clean_demo, tmp_path):
    with pytest.raises(DatasetError, match="must start with 'motion_index_'"):
        relabel_file(clean_demo, key="motion_index")
    with pytest.raises(DatasetError, match="no such file"):
        relabel_file(tmp_path / "missing.hdf5")
    foreign = tmp_path / "foreign.hdf5"
    with h5py.File(foreign, "w") as f:
        f.create_group("data/demo_0").create_dataset("states", data=np.zeros((2, 3)))
    result = cli.invoke(app, ["demos", "relabel", str(foreign)])
    assert result.exit_code == 2 and "name no Phoenix task" in result.output


def test_the_look_ahead_depends_on_the_state_and_gripper_command_only():
    """Session 10: a shadow's look-ahead used to carry its own past (robosuite's observable
    sampling clock and the gripper's ramped command), so an oracle that had served one episode
    answered a later one differently from a fresh oracle, and in-process evaluation (one oracle
    for every trial) differed from the simulator server (one per session)."""
    from services.simulator.environment import TaskEnv
    from services.simulator.experts import make_expert

    env = TaskEnv("Stack_D0", cameras=(), seed=100000)
    served = LookaheadOracle("Stack_D0", env.model_xml())
    fresh = None
    try:
        for seed, steps in ((100000, 240), (100001, 100)):
            env.reset(seed)
            fresh = LookaheadOracle("Stack_D0", env.model_xml())
            expert = make_expert("Stack_D0", noise=0.3, rng=np.random.default_rng(seed))
            actions = []
            for step in range(steps):
                if step % 4 == 0:
                    state, command = env.sim_state(), env.gripper_command()
                    answer = served.instruction(state, command)  # every tick: the served oracle's past grows
                    # the fresh one asked at every third tick of the first episode only: another past, the same answers
                    if seed != 100000 or step % 12 == 0:
                        assert answer == fresh.instruction(state, command), (seed, step)
                actions.append(expert.act(env.privileged()))
                env.step(actions[-1], render=False)
            # A stored episode's commands, replayed from its actions, end where the env's did.
            np.testing.assert_allclose(env.gripper_commands(np.asarray(actions + actions[-1:]))[-1], env.gripper_command())
            fresh.close()
            fresh = None
    finally:
        served.close()
        env.close()
        if fresh is not None:
            fresh.close()


def test_label_sensitivity_moves_only_the_objects_in_no_hand(clean_demo):
    """benchmarks/oracle_label_sensitivity.py's perturbation: each object not grasped moves the
    asked distance horizontally; a grasped one stays; 0 mm is the state itself."""
    from support.scripts import load_script

    module = load_script("benchmarks/oracle_label_sensitivity.py")
    with h5py.File(clean_demo) as f:
        states, xml = f["data/demo_0/states"][()], str(f["data/demo_0"].attrs["model_file"])
        actions = f["data/demo_0/actions"][()]
    oracle = LookaheadOracle("Lift", xml)
    try:
        commands = oracle.shadow.gripper_commands(actions)
        rng = np.random.default_rng(0)

        def cube(state, command):
            oracle.shadow.set_sim_state(state, command)
            pose = oracle.shadow.privileged().objects["cube"]
            return pose.pos.copy(), pose.grasped

        start, grasped = cube(states[0], commands[0])
        assert not grasped
        moved, _ = cube(module.moved_state(oracle, states[0], commands[0], 0.005, rng), commands[0])
        assert np.linalg.norm((moved - start)[:2]) == pytest.approx(0.005, abs=1e-6) and moved[2] == pytest.approx(start[2])
        same = module.moved_state(oracle, states[0], commands[0], 0.0, rng)
        assert oracle.instruction(same, commands[0]) == oracle.instruction(states[0], commands[0])
        held = next(t for t in range(len(states)) if cube(states[t], commands[t])[1])  # the expert lifts it
        before, _ = cube(states[held], commands[held])
        after, _ = cube(module.moved_state(oracle, states[held], commands[held], 0.01, rng), commands[held])
        np.testing.assert_allclose(after, before, atol=1e-9)
    finally:
        oracle.close()
