"""Coffee: put the pod into the machine's holder and close the lid.

Written here from robosuite's object APIs (MimicGen's task of the same name does not run on
robosuite 1.5). The machine is one composite body built at the table centre and slid into place
(see tabletop.FIXTURE_JOINTS):

    side view (robot on the left, -x)         lid open (~85 deg, held by hinge friction)
                                                       |
          lid (closed) ___________ o hinge             |  o
          pod         |  [pod]   | |post               [pod]|post
          base  ======|==========|=|====           ====|====|=|====

Frame: the machine's root sits on the table top under the holder centre. Holder: a square cup
of four walls (inner half size 0.026 m, 0.02 m tall) on a base plate; the pod, a cylinder of
radius 0.02 m and height 0.04 m, sits in it with 6 mm to spare each side and sticks 2 cm out.
The lid (0.10 m long) hinges about y on a post 6 cm behind the holder centre; closed, its
underside clears a seated pod by 3 mm, so it closes only on a pod that is all the way in.

Success: lid hinge under 15 degrees, the pod centred in the holder within the clearance (+2 mm),
and seated (its centre within 5 mm of resting on the holder floor), i.e. under the closed lid.

Placement (regions x_min, x_max, y_min, y_max in metres from the table centre; the robot is at
-x): Coffee_D0 the machine at a fixed spot, the pod in a 6 cm square; Coffee_D1 the machine
anywhere in 14 x 14 cm, the pod in 22 x 14 cm. Both are `machine_region` / `pod_region`
arguments, so the position disruption (`Coffee_D0 --variant position`) is Coffee_D0 with
Coffee_D1's machine region.
"""

from __future__ import annotations

import math

import numpy as np
from robosuite.models.objects import BoxObject, CompositeBodyObject, CylinderObject, MujocoObject
from robosuite.utils.mjcf_utils import array_to_string

from services.simulator.envs.tabletop import Region, TabletopEnv, fixture_joints, sample_apart

# Machine geometry, in the machine frame (origin: table top under the holder centre).
BASE_TOP = 0.011
HOLDER_INNER = 0.026  # inner half size of the square cup
WALL = 0.004  # wall half thickness
WALL_HEIGHT = 0.02
POD_RADIUS, POD_HALF = 0.02, 0.02
HINGE = np.array([0.06, 0.0, BASE_TOP + 2 * POD_HALF + 0.003 + 0.005])  # lid centre line at the hinge
LID_HALF = np.array([0.05, 0.042, 0.005])
LID_OPEN = math.radians(85)
LID_CLOSED_MAX = math.radians(15)
CLEARANCE = HOLDER_INNER - POD_RADIUS + 0.002
SEATED_DZ = 0.005
MACHINE_RADIUS = 0.10  # footprint radius, for keeping the pod's spawn clear of it
POD_SPAWN_RADIUS = 0.03

MACHINE_FIXED: Region = (-0.02, -0.02, 0.12, 0.12)
MACHINE_WIDE: Region = (-0.10, 0.04, 0.06, 0.20)
POD_D0: Region = (-0.08, -0.02, -0.16, -0.10)
# The pod stays >= 14 cm to the machine's right: the hand, ~20 cm wide along its fingers, then
# never comes down on the open lid while grasping the pod.
POD_D1: Region = (-0.16, 0.06, -0.22, -0.08)

_GREY, _DARK, _LID = (0.55, 0.55, 0.58, 1), (0.2, 0.2, 0.22, 1), (0.6, 0.1, 0.1, 1)


def _box(name: str, half, rgba, density: float = 1000.0) -> BoxObject:
    return BoxObject(name=name, size=list(half), rgba=list(rgba), joints=None, density=density)


class CoffeeMachineObject(CompositeBodyObject):
    """Base plate, square pod holder, a post, and a lid hinged on the post."""

    def __init__(self, name: str = "coffee_machine") -> None:
        cup = HOLDER_INNER + WALL
        wall_z = BASE_TOP + WALL_HEIGHT / 2
        post_half = np.array([0.012, 0.05, (HINGE[2] - LID_HALF[2] - BASE_TOP) / 2])
        parts = [
            (_box("base", (0.065, 0.06, BASE_TOP / 2), _DARK), (0.02, 0.0, BASE_TOP / 2)),
            (_box("wall_front", (WALL, cup + WALL, WALL_HEIGHT / 2), _GREY), (-cup, 0.0, wall_z)),
            (_box("wall_back", (WALL, cup + WALL, WALL_HEIGHT / 2), _GREY), (cup, 0.0, wall_z)),
            (_box("wall_left", (HOLDER_INNER, WALL, WALL_HEIGHT / 2), _GREY), (0.0, cup, wall_z)),
            (_box("wall_right", (HOLDER_INNER, WALL, WALL_HEIGHT / 2), _GREY), (0.0, -cup, wall_z)),
            (_box("post", post_half, _DARK), (HINGE[0] + post_half[0], 0.0, BASE_TOP + post_half[2])),
            (_box("lid", LID_HALF, _LID, density=300.0), (HINGE[0] - LID_HALF[0], 0.0, HINGE[2])),
        ]
        objects = [p[0] for p in parts]
        self.lid = objects[-1]
        hinge = {
            "name": "lid_hinge",
            "type": "hinge",
            "axis": "0 1 0",  # + raises the lid's free end (which points to -x when closed)
            "pos": array_to_string([LID_HALF[0], 0.0, 0.0]),  # the lid's back edge
            "limited": "true",
            "range": f"0 {math.radians(100):.4f}",
            "damping": "0.005",
            "solreflimit": "0.005 1",  # a stiff stop: a pushing hand must not drive it past closed
            "solimplimit": "0.95 0.99 0.001",
            "frictionloss": "0.03",  # holds the open lid against gravity (~0.002 N m)
        }
        super().__init__(
            name=name,
            objects=objects,
            object_locations=[p[1] for p in parts],
            joints=fixture_joints(),
            body_joints={self.lid.root_body: [hinge]},
        )
        # The root is built at the table top (z 0.8); its slide joints move it in x and y.
        self._obj.set("pos", "0 0 0.8")


class Coffee(TabletopEnv):
    """The pod (free) and the machine (slid to its spot); the lid starts open. D0's regions."""

    MACHINE_REGION, POD_REGION = MACHINE_FIXED, POD_D0

    def __init__(
        self,
        robots,
        machine_region: Region | None = None,
        pod_region: Region | None = None,
        lid_open: float = LID_OPEN,
        **kwargs,
    ) -> None:
        self.machine_region = tuple(self.MACHINE_REGION if machine_region is None else machine_region)
        self.pod_region = tuple(self.POD_REGION if pod_region is None else pod_region)
        self.lid_open = float(lid_open)
        super().__init__(robots, **kwargs)

    def _make_objects(self) -> list[MujocoObject]:
        self.machine = CoffeeMachineObject()
        self.pod = CylinderObject(
            name="pod", size=[POD_RADIUS, POD_HALF], rgba=[0.45, 0.3, 0.15, 1], density=300.0
        )
        return [self.machine, self.pod]

    def _setup_references(self) -> None:
        super()._setup_references()
        self.hinge_joint = self.machine.naming_prefix + "lid_hinge"

    def _place_objects(self) -> None:
        machine_xy, pod_xy = sample_apart(
            self.rng, [self.machine_region, self.pod_region], [MACHINE_RADIUS, POD_SPAWN_RADIUS]
        )
        self.set_fixture_xy(self.machine, machine_xy)
        self.set_free_pose(self.pod, pod_xy, self.table_offset[2] + POD_HALF + 0.001)
        self.sim.data.set_joint_qpos(self.hinge_joint, self.lid_open)

    # -- state ----------------------------------------------------------------------------------
    def lid_angle(self) -> float:
        return float(self.sim.data.get_joint_qpos(self.hinge_joint))

    def machine_origin(self) -> np.ndarray:
        return self.body_pos(self.machine)

    def task_targets(self) -> dict[str, np.ndarray]:
        origin = self.machine_origin()
        return {
            "holder": origin + np.array([0.0, 0.0, BASE_TOP]),  # the holder floor's centre
            "hinge": origin + HINGE,
            "lid_angle": np.array([self.lid_angle()]),
        }

    def pod_seated(self) -> bool:
        pod, floor = self.body_pos(self.pod), self.machine_origin() + np.array([0.0, 0.0, BASE_TOP])
        centred = float(np.linalg.norm(pod[:2] - floor[:2])) < CLEARANCE
        return bool(centred and pod[2] - (floor[2] + POD_HALF) < SEATED_DZ)

    def _check_success(self) -> bool:
        return self.lid_angle() < LID_CLOSED_MAX and self.pod_seated()


class Coffee_D0(Coffee):  # robosuite registers it by class name (MimicGen's task name)
    """The machine at its fixed spot, the pod in a 6 cm square."""


class Coffee_D1(Coffee):
    """The machine anywhere in 14 x 14 cm, the pod in 22 x 14 cm."""

    MACHINE_REGION, POD_REGION = MACHINE_WIDE, POD_D1
