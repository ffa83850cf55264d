"""The MPM question, exactly as the paper's released code asks it."""

from __future__ import annotations

from phoenix.mllm.prompting import user_prompt

MPM_QUESTION = "Suppose you are the robot to {task}, what would you do next?"


def mpm_question(task: str) -> str:
    task = " ".join(task.split()).rstrip(".")
    if not task:
        raise ValueError("task is empty")
    return MPM_QUESTION.format(task=task)


def mpm_human_turn(task: str) -> str:
    """`<image>\\nSuppose you are the robot to {task}, what would you do next?`"""
    return user_prompt(mpm_question(task))
