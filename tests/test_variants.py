"""The paper's disruption variants: Stack_D0 --variant color, Coffee_D0 --variant position.

Each test checks that the variant changes what it says it changes, and only that.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.simulator.environment import TaskEnv
from services.simulator.experts import make_expert
from services.simulator.tasks import UnknownTaskError, get_task


def test_variants_are_registered_with_their_text_and_unknown_ones_are_named():
    assert get_task("Stack_D0", "color").text("color") == "stack the blue cube on the green cube"
    assert get_task("Stack_D0").text() == "stack the red cube on the green cube"
    assert get_task("Coffee_D0", "position").text("position") == get_task("Coffee_D0").text()
    with pytest.raises(UnknownTaskError, match="no variant 'purple'.*its variants: color"):
        get_task("Stack_D0", "purple")
    with pytest.raises(UnknownTaskError, match="no variant 'color'.*its variants: position"):
        TaskEnv("Coffee_D0", variant="color", cameras=())


def _cube_a_colour(env: TaskEnv) -> np.ndarray:
    """Mean RGB (0..1) of cube A's texture (its geom rgba is robosuite's neutral grey)."""
    model = env.env.sim.model._model
    gid = env.env.sim.model.geom_name2id(env.env.cubeA.visual_geoms[0])
    tex = int(np.max(model.mat_texid[model.geom_matid[gid]]))  # the one texture role in use
    start, (h, w, c) = model.tex_adr[tex], (model.tex_height[tex], model.tex_width[tex], model.tex_nchannel[tex])
    pixels = model.tex_data[start : start + h * w * c].reshape(-1, c)[:, :3]
    return pixels.mean(axis=0) / 255.0


def test_color_variant_makes_cube_a_blue_and_keeps_the_rest():
    plain, blue = TaskEnv("Stack_D0", cameras=()), TaskEnv("Stack_D0", variant="color", cameras=())
    try:
        plain.reset(seed=5)
        blue.reset(seed=5)
        red, blue_ = _cube_a_colour(plain), _cube_a_colour(blue)
        assert red[0] > 2 * red[2] and blue_[2] > 2 * blue_[0], (red, blue_)
        # Same placement and sizes: only the colour differs.
        for name in ("cubeA", "cubeB"):
            np.testing.assert_allclose(plain.privileged().objects[name].pos, blue.privileged().objects[name].pos)
        state = blue.privileged()
        assert state.variant == "color"
        assert make_expert("Stack_D0").phase(state).subgoal == "grasp the blue cube"
        args = blue.env_args()
        assert args["phoenix"]["description"] == "stack the blue cube on the green cube"
        assert args["env_name"] == "Stack_D0" and args["env_kwargs"]["cube_a_color"] == "blue"
    finally:
        plain.close()
        blue.close()


def test_color_variant_renders_blue_where_the_red_cube_was():
    """The picture itself: cube A's pixels are blue, not red (textures tint with the rgba)."""
    looks = {}
    for variant in (None, "color"):
        env = TaskEnv("Stack_D0", variant=variant, cameras=("agentview",), image_size=96)
        try:
            image = env.reset(seed=5).images["agentview"].astype(int)
        finally:
            env.close()
        r, g, b = image[..., 0], image[..., 1], image[..., 2]
        looks[variant] = (int(((r > g + 40) & (r > b + 40)).sum()), int(((b > r + 40) & (b > g + 40)).sum()))
    assert looks[None][0] > 15 and looks[None][1] == 0  # (reddish pixels, bluish pixels)
    assert looks["color"][1] > 15 and looks["color"][0] == 0


def test_position_variant_moves_the_coffee_machine_within_its_rectangle():
    spots = {}
    for variant in (None, "position"):
        env = TaskEnv("Coffee_D0", variant=variant, cameras=())
        xy = []
        for seed in range(5):
            env.reset(seed)
            xy.append(env.privileged().objects["machine"].pos[:2])
        env.close()
        spots[variant] = np.array(xy)
    assert np.ptp(spots[None], axis=0).max() < 1e-6  # D0: the machine's fixed spot
    moved = spots["position"]
    assert np.ptp(moved, axis=0).min() > 0.01
    assert np.all((moved[:, 0] >= -0.10 - 1e-6) & (moved[:, 0] <= 0.04 + 1e-6))
    assert np.all((moved[:, 1] >= 0.06 - 1e-6) & (moved[:, 1] <= 0.20 + 1e-6))


def test_position_variant_uses_coffee_d1s_machine_region():
    from services.simulator.envs.coffee import MACHINE_WIDE, Coffee_D1

    region = get_task("Coffee_D0", "position").environment("position")[1]["machine_region"]
    assert tuple(region) == MACHINE_WIDE == Coffee_D1.MACHINE_REGION


def test_variant_is_chosen_when_a_simulator_session_is_created():
    from fastapi.testclient import TestClient

    from services.simulator.server import SimulatorConfig, create_app

    with TestClient(create_app(SimulatorConfig(privileged=True))) as client:
        r = client.post("/v1/sessions", json={"task": "Stack_D0", "seed": 1, "variant": "color", "cameras": []})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["variant"] == "color" and body["description"] == "stack the blue cube on the green cube"
        state = client.get(f"/v1/sessions/{body['session_id']}/privileged").json()
        assert "blue" in state["subgoal"]
        r = client.post("/v1/sessions", json={"task": "Stack_D0", "variant": "purple", "cameras": []})
        assert r.status_code == 400 and "purple" in r.json()["detail"]
        tasks = {t["name"]: t for t in client.get("/v1/tasks").json()}
        assert tasks["Coffee_D0"]["variants"] == {"position": tasks["Coffee_D0"]["description"]}
