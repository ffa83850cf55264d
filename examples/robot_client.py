"""An external robot controller driving the orchestrator's control endpoint, with the simulator's
own HTTP API standing in for the robot (a real robot sends the same observation message).

    phoenix serve orchestrator ...        # or `phoenix up --policy-checkpoint ... --mpm-checkpoint ...`
    python examples/robot_client.py --task Lift --steps 200

Per chunk: send every frame observed since the last call, get the next chunk (already clipped to
the workspace and per-step limit the session was opened with), run its actions one control step
at a time, and hold -- run nothing more -- once the chunk's deadline has passed (the
orchestrator's clock: robot and orchestrator must share one, e.g. NTP; otherwise count
`budget_s` from the answer's arrival). An answer `hold` runs nothing; `hold` because the session
was stopped (`POST /v1/control/sessions/{id}/stop`, from anywhere) ends the run.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable

from orchestrator.client import OrchestratorClient
from phoenix.schemas.orchestrator import ControlStepResponse
from services.simulator.client import SimulatorClient

RETRY_HOLD_S = 0.1  # after a hold that is not a stop (the MPM briefly away), ask again after this


def drive(orchestrator_url: str, simulator_url: str, task: str = "Lift", *, steps: int = 200, method: str = "motion",
          seed: int = 0, workspace: dict | None = None, max_delta: float | None = None, api_key: str | None = None,
          on_chunk: Callable[[ControlStepResponse, str], None] | None = None) -> dict:
    """Run the robot for at most `steps` control steps; a summary of what happened. `on_chunk`
    (session id at hand) is called with each answer before its actions run."""
    with OrchestratorClient(orchestrator_url, api_key=api_key) as orch, SimulatorClient(simulator_url, api_key=api_key) as sim:
        expects = orch.info()["details"].get("policy_expects", {})
        camera = expects.get("camera", "agentview")
        # The policy's camera, the MPM's and, for phoenix, the MCM's (a wrist model needs the wrist frames too).
        wanted = [camera, expects.get("mpm_camera", camera)] + ([expects.get("mcm_camera", camera)] if method == "phoenix" else [])
        robot = sim.create_session(task, seed=seed, cameras=tuple(dict.fromkeys(wanted)),
                                   image_size=expects.get("image_size", 84))
        session = orch.create_control_session(robot.description, method, workspace=workspace, max_delta=max_delta,
                                              seed=seed)
        summary = {"session_id": session.session_id, "episode_id": session.episode_id, "chunks": 0, "actions_run": 0,
                   "late_actions": 0, "clipped_chunks": 0, "holds": 0, "stopped": False, "success": False}
        pending = list(robot.observations)  # every frame the orchestrator has not seen yet, oldest first
        try:
            while summary["actions_run"] < steps:
                if not pending:  # held the whole chunk: the camera still sees, send what it sees now
                    pending = [sim.observation(robot.session_id)]
                answer = orch.control_step(session.session_id, pending[-16:])
                if on_chunk is not None:
                    on_chunk(answer, session.session_id)
                if answer.hold:
                    summary["holds"] += 1
                    if answer.reason == "stopped":
                        summary["stopped"] = True
                        break
                    time.sleep(RETRY_HOLD_S)  # the frames were not used: send them again
                    continue
                pending = []
                summary["chunks"] += 1
                summary["clipped_chunks"] += int(answer.clipped)
                done = False
                for i, action in enumerate(answer.actions):
                    if time.time() > answer.deadline:  # stale: hold instead of running it
                        summary["late_actions"] += len(answer.actions) - i
                        break
                    result = sim.step(robot.session_id, [action], return_observations="all")
                    pending.extend(result.observations)
                    summary["actions_run"] += 1
                    if result.done or summary["actions_run"] >= steps:
                        summary["success"], done = result.success, True
                        break
                if done:
                    break
        finally:
            if not summary["stopped"]:
                orch.stop_control_session(session.session_id)
            sim.close_session(robot.session_id)
        return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--orchestrator", default="http://127.0.0.1:8000")
    parser.add_argument("--simulator", default="http://127.0.0.1:8004", help="the robot stand-in")
    parser.add_argument("--task", default="Lift")
    parser.add_argument("--method", default="motion", choices=("motion", "phoenix"))
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workspace", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                        help="end-effector box in metres, robot base frame")
    parser.add_argument("--max-delta", type=float, help="per-step limit on each arm action component (0..1]")
    args = parser.parse_args()
    workspace = {"min": args.workspace[:3], "max": args.workspace[3:]} if args.workspace else None
    print(json.dumps(drive(args.orchestrator, args.simulator, args.task, steps=args.steps, method=args.method,
                           seed=args.seed, workspace=workspace, max_delta=args.max_delta)))


if __name__ == "__main__":
    main()
