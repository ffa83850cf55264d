"""A person as the corrector, at the terminal (the paper's online human intervention; the web
console replaces the prompt later). It implements the loop's Corrector interface, so every
collector and evaluation that takes the scripted corrector takes a person instead.

Each tick it saves the frame as a PNG (a terminal cannot show it), prints its path and the
proposed instruction, and asks: is the proposal wrong? If so, the failure type (from the
taxonomy, which fills the reflection), the correction goal and the instruction to run (an index
or any text, snapped to the vocabulary). An empty answer takes the default shown in brackets.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from orchestrator.rollout import Correction, Frame
from phoenix.vocabulary import VOCABULARY, VOCABULARY_SIZE


class TerminalCorrector:
    def __init__(self, frames_dir: Path, camera: str = "agentview", *, ask: Callable[[str], str] = input,
                 say: Callable[[str], None] = print, goal_hint: Callable[[object], str] | None = None) -> None:
        self.frames_dir = Path(frames_dir)
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        self.camera, self.ask, self.say, self.goal_hint = camera, ask, say, goal_hint
        self.count = 0

    def _save(self, frame: Frame) -> Path:
        from PIL import Image

        path = self.frames_dir / f"tick_{self.count:05d}_step_{frame.step:04d}.png"
        Image.fromarray(frame.images[self.camera]).save(path)
        return path

    def _choose_type(self) -> str:
        from phoenix.failures import FAILURE_TYPES

        self.say("failure types: " + ", ".join(f"{i}={name}" for i, name in enumerate(FAILURE_TYPES)))
        while True:
            answer = self.ask("failure type [wrong_direction]: ").strip() or "wrong_direction"
            if answer.isdigit() and int(answer) < len(FAILURE_TYPES):
                return FAILURE_TYPES[int(answer)]
            if answer in FAILURE_TYPES:
                return answer
            self.say(f"not a failure type: {answer!r}")

    def _choose_instruction(self, default: int) -> int:
        from phoenix.instruction_snap import snap_instruction

        while True:
            answer = self.ask(f"instruction, index 0..{VOCABULARY_SIZE - 1} or text [{default}]: ").strip()
            if not answer:
                return default
            if answer.isdigit():
                if int(answer) < VOCABULARY_SIZE:
                    return int(answer)
                self.say(f"no instruction {answer}")
                continue
            snapped = snap_instruction(answer)
            self.say(f"  -> {snapped.index}: {snapped.instruction} ({snapped.method})")
            return snapped.index

    def check(self, env, frame: Frame, proposal: int) -> Correction:
        from phoenix.failures import reflection

        path = self._save(frame)
        self.count += 1
        self.say(f"step {frame.step}: frame {path}")
        self.say(f"  proposed [{proposal}] {VOCABULARY[proposal]}")
        verdict = self.ask("is it wrong? [y/N]: ").strip().lower()
        if verdict not in ("y", "yes"):
            return Correction(failure=False, instruction=proposal)
        kind = self._choose_type()
        default_goal = self.goal_hint(env) if self.goal_hint else ""
        goal = self.ask(f"correction goal [{default_goal}]: ").strip() or default_goal
        text = reflection(kind, goal or "finish the task")
        typed = self.ask(f"reflection [{text}]: ").strip()
        instruction = self._choose_instruction(proposal)
        return Correction(failure=True, instruction=instruction, failure_type=kind, reflection=typed or text,
                          goal=goal or None, disagreement=None, phase=None)

    def close(self) -> None:
        pass
