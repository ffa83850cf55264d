"""ThreePieceAssembly: fit piece 1 into the base's socket, then piece 2 into piece 1's.

Written here from robosuite's composite-object API. All three parts are square, so each fits
only when turned right (modulo 90 degrees):

    base     a plate (9 x 9 x 2 cm) with a square socket on top: walls 1.2 cm tall, 5.4 cm inside.
    piece 1  a red block 4.4 x 4.4 x 3 cm, with a rim on top making its own socket, 3.4 cm inside:
             it enters the base's socket (5 mm to spare a side, ~10 degrees of yaw play).
    piece 2  a blue block 2.6 x 2.6 x 3 cm: it enters piece 1's socket (4 mm a side, ~18 degrees).

The base is a fixture (slides and turns on damped joints, see tabletop.py), placed and turned at
reset; the pieces are free. Each object's body origin is the centre of its bounding box.

Success: piece 1 within 2 cm (xy) of the base's centre at its seated height (+-8 mm), piece 2
within 2 cm of piece 1's centre at its seated height, and the gripper holds neither.

Placement: ThreePieceAssembly_D0 the base at a fixed spot and yaw, each piece in a 6 cm square;
ThreePieceAssembly_D1 the base anywhere in 16 x 24 cm at any yaw, the pieces anywhere in
28 x 44 cm.
"""

from __future__ import annotations

import math

import numpy as np
from robosuite.models.objects import CompositeObject, MujocoObject
from robosuite.utils.mjcf_utils import add_to_dict

from services.simulator.envs.tabletop import Region, TabletopEnv, fixture_joints, sample_apart

# Base: plate + socket walls; origin at the centre of the whole.
PLATE_HALF = (0.045, 0.045, 0.01)
SOCKET_INNER, SOCKET_WALL, SOCKET_HEIGHT = 0.027, 0.005, 0.012
BASE_HALF_Z = (2 * PLATE_HALF[2] + SOCKET_HEIGHT) / 2
BASE_FLOOR = 2 * PLATE_HALF[2] - BASE_HALF_Z  # socket floor above the base origin

# Piece 1: block + rim; origin at the centre of the whole.
P1_HALF, P1_BLOCK_HALF_Z = 0.022, 0.015
P1_RIM_INNER, P1_RIM_HEIGHT = 0.017, 0.01
P1_HALF_Z = P1_BLOCK_HALF_Z + P1_RIM_HEIGHT / 2
P1_FLOOR = 2 * P1_BLOCK_HALF_Z - P1_HALF_Z  # its socket floor above its origin

# Piece 2: a block.
P2_HALF, P2_HALF_Z = 0.013, 0.015

ALIGN_XY = 0.02  # success: centres this close in xy
HEIGHT_TOL = 0.008  # success: this close to the seated height

_BASE_RGBA, _P1_RGBA, _P2_RGBA = (0.35, 0.35, 0.38, 1), (0.85, 0.15, 0.1, 1), (0.1, 0.3, 0.9, 1)


def _square_ring(args: dict, inner: float, wall: float, z: float, half_z: float, rgba, density: float) -> None:
    """Four walls around a square hole of half size `inner`, centred at height `z`."""
    outer = inner + 2 * wall
    for i, (x, y, hx, hy) in enumerate(
        [(inner + wall, 0.0, wall, outer), (-inner - wall, 0.0, wall, outer),
         (0.0, inner + wall, inner, wall), (0.0, -inner - wall, inner, wall)]
    ):
        add_to_dict(
            dic=args, geom_types="box", geom_locations=(x, y, z), geom_quats=(1, 0, 0, 0),
            geom_sizes=(hx, hy, half_z), geom_names=f"wall{i}", geom_rgbas=rgba, geom_materials=None,
            geom_frictions=None, density=density,
        )


def _box(args: dict, name: str, half, z: float, rgba, density: float) -> None:
    add_to_dict(
        dic=args, geom_types="box", geom_locations=(0.0, 0.0, z), geom_quats=(1, 0, 0, 0),
        geom_sizes=tuple(half), geom_names=name, geom_rgbas=rgba, geom_materials=None,
        geom_frictions=None, density=density,
    )


def _composite(name: str, half, args: dict, joints="default") -> CompositeObject:
    args.update(name=name, total_size=list(half), locations_relative_to_center=True, obj_types="all", joints=joints)
    return CompositeObject(**args)


def make_base(name: str = "base") -> CompositeObject:
    args: dict = {}
    _box(args, "plate", PLATE_HALF, PLATE_HALF[2] - BASE_HALF_Z, _BASE_RGBA, 1000.0)
    ring_z = 2 * PLATE_HALF[2] - BASE_HALF_Z + SOCKET_HEIGHT / 2
    _square_ring(args, SOCKET_INNER, SOCKET_WALL, ring_z, SOCKET_HEIGHT / 2, _BASE_RGBA, 1000.0)
    base = _composite(name, (PLATE_HALF[0], PLATE_HALF[1], BASE_HALF_Z), args, joints=fixture_joints(turnable=True))
    base._obj.set("pos", f"0 0 {0.8 + BASE_HALF_Z}")  # built on the table top; slid and turned at reset
    return base


def make_piece1(name: str = "piece1") -> CompositeObject:
    args: dict = {}
    _box(args, "block", (P1_HALF, P1_HALF, P1_BLOCK_HALF_Z), P1_BLOCK_HALF_Z - P1_HALF_Z, _P1_RGBA, 400.0)
    wall = (P1_HALF - P1_RIM_INNER) / 2
    _square_ring(args, P1_RIM_INNER, wall, P1_FLOOR + P1_RIM_HEIGHT / 2, P1_RIM_HEIGHT / 2, _P1_RGBA, 400.0)
    return _composite(name, (P1_HALF, P1_HALF, P1_HALF_Z), args)


def make_piece2(name: str = "piece2") -> CompositeObject:
    args: dict = {}
    _box(args, "block", (P2_HALF, P2_HALF, P2_HALF_Z), 0.0, _P2_RGBA, 400.0)
    return _composite(name, (P2_HALF, P2_HALF, P2_HALF_Z), args)


_QUARTER = (-math.pi / 4, math.pi / 4)  # any yaw, for square parts
_D0 = {
    "base_region": (0.02, 0.02, 0.0, 0.0),
    "base_yaw_range": (0.0, 0.0),
    "piece1_region": (-0.12, -0.06, 0.10, 0.16),
    "piece2_region": (-0.12, -0.06, -0.16, -0.10),
    "piece_yaw_range": _QUARTER,
}
_D1 = {
    **_D0,
    "base_region": (-0.10, 0.06, -0.12, 0.12),
    "base_yaw_range": _QUARTER,
    "piece1_region": (-0.18, 0.10, -0.22, 0.22),
    "piece2_region": (-0.18, 0.10, -0.22, 0.22),
}


class ThreePieceAssembly(TabletopEnv):
    """Base (fixture) and two free pieces, each in its own region; yaws drawn in the yaw ranges.
    Unset arguments take the class's PLACEMENT (D0's)."""

    PLACEMENT = _D0

    def __init__(
        self,
        robots,
        base_region: Region | None = None,
        base_yaw_range: tuple[float, float] | None = None,
        piece1_region: Region | None = None,
        piece2_region: Region | None = None,
        piece_yaw_range: tuple[float, float] | None = None,
        **kwargs,
    ) -> None:
        given = {"base_region": base_region, "base_yaw_range": base_yaw_range, "piece1_region": piece1_region,
                 "piece2_region": piece2_region, "piece_yaw_range": piece_yaw_range}
        p = {k: tuple(self.PLACEMENT[k] if v is None else v) for k, v in given.items()}
        self.base_region, self.base_yaw_range = p["base_region"], p["base_yaw_range"]
        self.piece_regions = (p["piece1_region"], p["piece2_region"])
        self.piece_yaw_range = p["piece_yaw_range"]
        super().__init__(robots, **kwargs)

    def _make_objects(self) -> list[MujocoObject]:
        self.base, self.piece1, self.piece2 = make_base(), make_piece1(), make_piece2()
        return [self.base, self.piece1, self.piece2]

    def _place_objects(self) -> None:
        regions = [self.base_region, *self.piece_regions]
        base_xy, p1_xy, p2_xy = sample_apart(self.rng, regions, [0.07, 0.04, 0.03])
        self.set_fixture_xy(self.base, base_xy, self.rng.uniform(*self.base_yaw_range))
        top = self.table_offset[2]
        self.set_free_pose(self.piece1, p1_xy, top + P1_HALF_Z + 0.001, self.rng.uniform(*self.piece_yaw_range))
        self.set_free_pose(self.piece2, p2_xy, top + P2_HALF_Z + 0.001, self.rng.uniform(*self.piece_yaw_range))

    def task_targets(self) -> dict[str, np.ndarray]:
        base, p1 = self.body_pos(self.base), self.body_pos(self.piece1)
        return {
            "base_socket": base + np.array([0.0, 0.0, BASE_FLOOR]),  # the socket floor's centre
            "piece1_socket": p1 + np.array([0.0, 0.0, P1_FLOOR]),
        }

    @staticmethod
    def _seated(top: np.ndarray, floor: np.ndarray, half_z: float) -> bool:
        xy = float(np.linalg.norm(top[:2] - floor[:2]))
        return xy < ALIGN_XY and abs(top[2] - (floor[2] + half_z)) < HEIGHT_TOL

    def _check_success(self) -> bool:
        targets = self.task_targets()
        p1, p2 = self.body_pos(self.piece1), self.body_pos(self.piece2)
        first = self._seated(p1, targets["base_socket"], P1_HALF_Z)
        second = self._seated(p2, targets["piece1_socket"], P2_HALF_Z)
        return bool(first and second and not self.held(self.piece1) and not self.held(self.piece2))


class ThreePieceAssembly_D0(ThreePieceAssembly):  # robosuite registers it by class name
    """The base at a fixed spot and yaw, each piece in a 6 cm square at any yaw."""


class ThreePieceAssembly_D1(ThreePieceAssembly):
    """The base anywhere in 16 x 24 cm at any yaw, the pieces anywhere in 28 x 44 cm."""

    PLACEMENT = _D1
