"""A run's correction log as training data: the MCM's correction dataset, or the MPM's
co-training records (the decided instructions of successful episodes). A tick a person decided
at the console (override, accept, reject) becomes a record with corrector `human` and the
operator's name, beside the corrector's own, like the paper's online human-intervention data."""

from __future__ import annotations

import shutil
from pathlib import Path

from orchestrator.correction_log import CorrectionLog
from orchestrator.human_console import tick_decisions
from phoenix.correction_data import CorrectionDataset, CorrectionRecord


def export_log(log: CorrectionLog, out: Path, to: str) -> int:
    """Records written. `corrections`: every tick of finished episodes, verdict as logged (the
    corrector's, or a person's); `mpm`: only successful episodes, each tick's decided
    instruction as the label, as "no failure" records."""
    runs = {r["id"]: r for r in log.runs()}
    episodes = [e for e in log.episodes() if e["success"] is not None and (to == "corrections" or e["success"])]
    if not episodes:
        raise ValueError(f"{log.path}: no finished{' successful' if to == 'mpm' else ''} episodes to export")
    count = 0
    for e in episodes:
        task_text = runs[e["run_id"]]["config"].get("task_text") or e["task"]
        dataset = CorrectionDataset.create(out, e["task"], "online")
        name = f"log-{log.root.name}-{e['id']}"
        servers = runs[e["run_id"]]["servers"]
        people = tick_decisions(log, e["id"])
        with dataset.writer(name) as writer:
            for t in log.ticks(e["id"]):
                if not t["frame"]:
                    raise ValueError(f"{log.path}: episode {e['id']} has no frames (run with --log-frames)")
                target = dataset.frame_path(name, t["tick"])
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(log.root / t["frame"], target)
                image = str(target.relative_to(dataset.root))
                failure = bool(t["failure"]) and to == "corrections"
                person = people.get(t["tick"])
                human = person is not None or t["decided_by"] == "human"
                writer.add(CorrectionRecord(
                    task=e["task"], task_text=task_text, episode=name, tick=t["tick"], step=t["step"], source="online",
                    image=image, proposal=t["proposal"] if to == "corrections" else t["decided"], failure=failure,
                    corrected=t["decided"], goal=t["goal"] or "", corrector="human" if human else "script",
                    operator=person["operator"] if person else None,
                    failure_type=t["failure_type"] if failure else None, reflection=t["reflection"] if failure else None,
                    disagreement=t["disagreement"], phase=t["phase"],
                    mpm=(servers.get("mpm") or {}).get("checkpoint_id"), policy=(servers.get("policy") or {}).get("checkpoint_id"),
                    seed=e["seed"],
                ))
                count += 1
            writer.finish_episode(name, success=bool(e["success"]), steps=e["steps"], seed=e["seed"])
    return count
