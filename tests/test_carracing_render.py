"""carracing.CullingCarRacing draws exactly what gymnasium's CarRacing draws: the same observations, bit for bit."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d import car_racing
from gymnasium.envs.box2d.car_racing import CarRacing

import carracing
import envs

pytestmark = pytest.mark.slow  # trains, starts processes or runs the grid


def driving_actions(seed: int, steps: int) -> np.ndarray:
    """Held steering, gas and braking in blocks of 15 steps: the car turns through many angles, leaves the road
    (so tiles change color on contact and grass fills the view) and sometimes stops."""
    rng = np.random.default_rng(seed)
    blocks = rng.uniform([-1, 0, 0], [1, 1, 0.3], (-(-steps // 15), 3))
    return np.repeat(blocks, 15, axis=0)[:steps]


def drive(env, seed: int, actions, reset_at: int | None = None, options: dict | None = None):
    """Observations, rewards and ends of one drive, and one full-size rgb_array frame every 25 steps."""
    observations, outcomes, frames = [env.reset(seed=seed)[0]], [], []
    for step, action in enumerate(actions):
        if step == reset_at:  # a new track: the culled renderer must not keep the old one's polygons
            observations.append(env.reset(seed=seed + 1, options=options)[0])
        obs, reward, terminated, truncated, _ = env.step(action)
        observations.append(obs)
        outcomes.append((reward, terminated, truncated))
        if step % 25 == 0:
            frames.append(env.render())
    return np.stack(observations), outcomes, np.stack(frames)


@pytest.mark.parametrize("seed, kwargs, reset_at", [
    (0, {}, None),
    (1, {}, 60),
    (7, {"domain_randomize": True}, 60),  # random colors, drawn from the env's generator at each reset
])
def test_culled_rendering_is_bit_identical(seed, kwargs, reset_at, monkeypatch):
    """The same frames, and underneath them the same polygons handed to pygame, in the same order."""
    drawn = []
    filled_polygon = car_racing.gfxdraw.filled_polygon

    def recording_filled_polygon(surface, points, color):
        drawn.append((tuple(points), tuple(color)))
        filled_polygon(surface, points, color)

    monkeypatch.setattr(car_racing.gfxdraw, "filled_polygon", recording_filled_polygon)
    actions = driving_actions(seed, 150)
    options = {"randomize": True} if kwargs else None
    expected = drive(CarRacing(render_mode="rgb_array", **kwargs), seed, actions, reset_at, options)
    expected_drawn, drawn[:] = drawn[:], []
    got = drive(carracing.CullingCarRacing(render_mode="rgb_array", **kwargs), seed, actions, reset_at, options)
    np.testing.assert_array_equal(got[0], expected[0])
    assert got[1] == expected[1]
    np.testing.assert_array_equal(got[2], expected[2])
    assert drawn == expected_drawn
    assert len(np.unique(expected[0].reshape(-1, 3), axis=0)) > 10  # road, grass, tiles, car: not a blank frame


def test_culling_skips_most_polygons():
    """The point of it: of the ~730 polygons, only those near the screen reach gymnasium's drawing code."""
    env = carracing.CullingCarRacing()
    env.reset(seed=3)
    calls = []
    draw = env._draw_colored_polygon
    env._draw_colored_polygon = lambda *args, **kwargs: calls.append(args) or draw(*args, **kwargs)
    for _ in range(60):  # past the first second's zoom-in
        env.step(np.array([0.0, 0.5, 0.0]))
    calls.clear()
    env.step(np.array([0.0, 0.5, 0.0]))
    polygons = 1 + len(env._polygon_vertices()[1])
    assert polygons > 500 and len(calls) < polygons / 5


def test_make_env_uses_the_culled_renderer():
    env = envs.make_env("CarRacing-v3")()
    assert isinstance(env.unwrapped, carracing.CullingCarRacing)
    assert env.spec.id == "CarRacing-v3" and env.spec.max_episode_steps == gym.spec("CarRacing-v3").max_episode_steps
