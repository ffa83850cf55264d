"""The one observation model of the whole system.

What the simulator returns is what the policy, the MPM/MCM callers and the orchestrator's
control endpoint accept, so a real robot sends the same message the simulator does: camera
frames by name (upright base64 PNG; JPEG is accepted where a model reads it) and proprio by name
in the robot base frame. Each consumer picks the camera it was trained on by name.
"""

from __future__ import annotations

from typing import Annotated

import numpy as np
from pydantic import Field

from phoenix.schemas.common import StrictModel, vector

MAX_IMAGE_CHARS = 2_000_000  # base64 of one frame; an 84x84 PNG is ~20 kB
MAX_CAMERAS = 4
PROPRIO_KEYS = ("eef_pos", "eef_quat", "gripper_qpos")  # the order of the flat 9-vector
PROPRIO_DIM = 9

CameraName = Annotated[str, Field(min_length=1, max_length=64)]
EncodedImage = Annotated[str, Field(min_length=1, max_length=MAX_IMAGE_CHARS)]


class Proprio(StrictModel):
    eef_pos: vector(3) = Field(description="end-effector position (m), robot base frame")  # type: ignore[valid-type]
    eef_quat: vector(4) = Field(description="end-effector orientation quaternion, xyzw")  # type: ignore[valid-type]
    gripper_qpos: vector(2) = Field(description="the two finger joint positions (m)")  # type: ignore[valid-type]

    def flat(self) -> np.ndarray:
        """(9,) float32: eef pos, eef quat xyzw, gripper qpos -- robomimic's robot0_* order."""
        return np.array([*self.eef_pos, *self.eef_quat, *self.gripper_qpos], dtype=np.float32)

    @classmethod
    def from_flat(cls, values) -> "Proprio":
        v = [float(x) for x in values]
        if len(v) != PROPRIO_DIM:
            raise ValueError(f"proprio must have {PROPRIO_DIM} numbers, got {len(v)}")
        return cls(eef_pos=v[0:3], eef_quat=v[3:7], gripper_qpos=v[7:9])


class Observation(StrictModel):
    images: dict[CameraName, EncodedImage] = Field(
        ..., max_length=MAX_CAMERAS, description="camera name -> upright base64 PNG (or JPEG); empty for a camera-less session"
    )
    proprio: Proprio
    step: int | None = Field(None, ge=0, description="control step of this observation in its episode (simulator: always set)")
