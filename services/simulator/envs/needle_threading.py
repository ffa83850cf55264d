"""Threading: grasp the needle by its handle and push its tip through the ring of a tripod.

Written here from robosuite's composite-object API.

    needle   a handle (8 x 2.4 x 2.4 cm) and a thin rod (9 x 0.6 x 0.6 cm) along the handle's +x;
             lying on the table, the rod is held 1.2 cm up by the handle.
    tripod   three legs meeting under a ring whose axis is horizontal; the ring (12 boxes on a
             circle) has a 3.2 cm opening, its centre 10 cm above the table. It is a fixture
             (damped slide and yaw joints, see tabletop.py) placed at reset.

Success: the needle is threaded: its tip is past the ring's plane (by less than the rod's
length), and where the needle crosses that plane it is inside the opening.
"""

from __future__ import annotations

import math

import numpy as np
from robosuite.models.objects import CompositeObject, MujocoObject
from robosuite.utils.mjcf_utils import add_to_dict

from services.simulator.envs.tabletop import Region, TabletopEnv, fixture_joints, sample_apart

HANDLE_HALF = (0.04, 0.012, 0.012)
ROD_HALF = (0.045, 0.003, 0.003)
NEEDLE_HALF_X = HANDLE_HALF[0] + ROD_HALF[0]  # the needle's bounding half length
HANDLE_CENTRE = HANDLE_HALF[0] - NEEDLE_HALF_X  # along the needle's x, from its origin
TIP = NEEDLE_HALF_X  # the tip, along the needle's x from its origin
ROD_LENGTH = 2 * ROD_HALF[0]

RING_HEIGHT = 0.10  # ring centre above the table
RING_RADIUS, RING_TUBE = 0.02, 0.004  # centre line radius, tube half thickness
RING_OPENING = RING_RADIUS - RING_TUBE  # free radius of the hole
RING_SEGMENTS = 12
LEG_SPREAD = 0.06  # feet this far (xy) from the point under the ring
LEG_HALF_WIDTH = 0.005

_NEEDLE_RGBA, _ROD_RGBA = (0.1, 0.5, 0.2, 1), (0.75, 0.75, 0.8, 1)
_TRIPOD_RGBA, _RING_RGBA = (0.3, 0.3, 0.32, 1), (0.9, 0.6, 0.1, 1)


def _quat_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """wxyz quaternion of a rotation matrix (MuJoCo's order)."""
    w = math.sqrt(max(0.0, 1.0 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1.0 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return (w, x, y, z)


def _add_box(args: dict, name: str, pos, half, rgba, quat=(1, 0, 0, 0), density: float = 500.0) -> None:
    add_to_dict(
        dic=args, geom_types="box", geom_locations=tuple(pos), geom_quats=tuple(quat), geom_sizes=tuple(half),
        geom_names=name, geom_rgbas=rgba, geom_materials=None, geom_frictions=None, density=density,
    )


def make_needle(name: str = "needle") -> CompositeObject:
    args: dict = {}
    _add_box(args, "handle", (HANDLE_CENTRE, 0, 0), HANDLE_HALF, _NEEDLE_RGBA, density=300.0)
    _add_box(args, "rod", (TIP - ROD_HALF[0], 0, 0), ROD_HALF, _ROD_RGBA, density=300.0)
    args.update(name=name, total_size=[NEEDLE_HALF_X, HANDLE_HALF[1], HANDLE_HALF[2]],
                locations_relative_to_center=True, obj_types="all")
    return CompositeObject(**args)


def make_tripod(name: str = "tripod") -> CompositeObject:
    """Origin on the table under the ring; the ring's axis along the tripod's local x."""
    args: dict = {}
    centre = np.array([0.0, 0.0, RING_HEIGHT])
    seg_half = RING_RADIUS * math.tan(math.pi / RING_SEGMENTS) + RING_TUBE  # overlapping a little
    for k in range(RING_SEGMENTS):
        a = 2 * math.pi * k / RING_SEGMENTS
        pos = centre + RING_RADIUS * np.array([0.0, math.cos(a), math.sin(a)])
        # Each box: thin along the axis (x) and radially, long along the circle's tangent.
        quat = (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)  # about x by a
        _add_box(args, f"ring{k}", pos, (RING_TUBE, RING_TUBE, seg_half), _RING_RGBA, quat=quat)
    apex = centre - np.array([0.0, 0.0, RING_RADIUS + RING_TUBE])
    for k in range(3):
        a = 2 * math.pi * k / 3 + math.pi / 2  # one leg straight behind the needle's path side
        foot = np.array([LEG_SPREAD * math.cos(a), LEG_SPREAD * math.sin(a), 0.0])
        axis = apex - foot
        length = float(np.linalg.norm(axis))
        z = axis / length
        x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        r = np.stack([x, np.cross(z, x), z], axis=1)
        _add_box(args, f"leg{k}", (foot + apex) / 2, (LEG_HALF_WIDTH, LEG_HALF_WIDTH, length / 2), _TRIPOD_RGBA,
                 quat=_quat_from_matrix(r), density=1000.0)
    half_z = (RING_HEIGHT + RING_RADIUS + RING_TUBE) / 2
    # Locations are relative to the body origin, which we keep on the table under the ring.
    args.update(name=name, total_size=[LEG_SPREAD, LEG_SPREAD, half_z], locations_relative_to_center=True,
                obj_types="all", joints=fixture_joints(turnable=True))
    tripod = CompositeObject(**args)
    tripod._obj.set("pos", "0 0 0.8")
    return tripod


class Threading(TabletopEnv):
    """The needle (free) and the tripod (fixture); the ring's axis at yaw `ring_yaw`."""

    def __init__(
        self,
        robots,
        tripod_region: Region = (0.08, 0.08, 0.10, 0.10),
        ring_yaw_range: tuple[float, float] = (0.0, 0.0),
        needle_region: Region = (-0.14, -0.08, -0.12, -0.06),
        needle_yaw_range: tuple[float, float] = (-0.4, 0.4),
        **kwargs,
    ) -> None:
        self.tripod_region, self.ring_yaw_range = tuple(tripod_region), tuple(ring_yaw_range)
        self.needle_region, self.needle_yaw_range = tuple(needle_region), tuple(needle_yaw_range)
        super().__init__(robots, **kwargs)

    def _make_objects(self) -> list[MujocoObject]:
        self.needle, self.tripod = make_needle(), make_tripod()
        return [self.needle, self.tripod]

    def _place_objects(self) -> None:
        tripod_xy, needle_xy = sample_apart(self.rng, [self.tripod_region, self.needle_region], [0.07, 0.09])
        self.set_fixture_xy(self.tripod, tripod_xy, self.rng.uniform(*self.ring_yaw_range))
        z = self.table_offset[2] + HANDLE_HALF[2] + 0.001
        self.set_free_pose(self.needle, needle_xy, z, self.rng.uniform(*self.needle_yaw_range))

    # -- state ----------------------------------------------------------------------------------
    def _frame(self, obj: MujocoObject) -> tuple[np.ndarray, np.ndarray]:
        body = self.body_ids[obj.name]
        return np.array(self.sim.data.body_xpos[body]), np.array(self.sim.data.body_xmat[body]).reshape(3, 3)

    def task_targets(self) -> dict[str, np.ndarray]:
        origin, rot = self._frame(self.tripod)
        needle, nrot = self._frame(self.needle)
        return {
            "ring": origin + rot @ np.array([0.0, 0.0, RING_HEIGHT]),
            "ring_axis": rot[:, 0].copy(),
            "tip": needle + nrot[:, 0] * TIP,
            "handle": needle + nrot[:, 0] * HANDLE_CENTRE,
        }

    def threaded(self) -> bool:
        t = self.task_targets()
        axis, ring, tip, handle = t["ring_axis"], t["ring"], t["tip"], t["handle"]
        s_tip = float((tip - ring) @ axis)
        s_rod_start = s_tip - ROD_LENGTH
        if not (0.0 < s_tip and s_rod_start < 0.0):  # the rod must span the ring's plane
            return False
        direction = tip - handle
        along = float(direction @ axis)
        if along <= 1e-6:
            return False
        crossing = tip - direction * (s_tip / along)  # where the needle meets the ring's plane
        return bool(np.linalg.norm(crossing - ring) < RING_OPENING)

    def _check_success(self) -> bool:
        return self.threaded()


class Threading_D0(Threading):  # robosuite registers it by class name (MimicGen's task name)
    """Threading with its own (narrow) regions: the tripod at a fixed spot and yaw, the needle in
    a 6 cm square, turned by up to +-0.4 rad."""
