"""CarRacing from pixels: the frame pipeline on real steps, the Nature-CNN, and short runs."""


import cv2
import gymnasium as gym
import numpy as np
import pytest
import torch

import envs
import ppo_clip
from conftest import resolve
from ppo_clip import ActorCritic, NatureCNN


@pytest.fixture(scope="module")
def frames():
    """Raw RGB frames and pipeline observations of CarRacing, from two envs with the same seed and actions."""
    raw = gym.make("CarRacing-v3")
    piped = envs.pixel_pipeline(gym.make("CarRacing-v3"))
    actions = np.random.default_rng(0).uniform([-1, 0, 0], [1, 1, 0.2], (60, 3)).astype(np.float32)
    raw_frames, observations = [raw.reset(seed=4)[0]], [piped.reset(seed=4)[0]]
    for action in actions:
        raw_frames.append(raw.step(action)[0])
        observations.append(piped.step(action)[0])
    raw.close()
    piped.close()
    return raw_frames, observations, piped.observation_space


def test_shape_and_dtype(frames):
    raw_frames, observations, space = frames
    assert raw_frames[0].shape == (96, 96, 3)
    assert space == gym.spaces.Box(0, 255, (4, 64, 64), np.uint8)
    assert all(obs.shape == (4, 64, 64) and obs.dtype == np.uint8 for obs in observations)


def test_frames_are_the_studys_resize_then_opencv_gray(frames):
    # The study's wrappers: cv2.resize(frame, (64, 64), INTER_AREA) on the RGB frame, then cv2.cvtColor(RGB2GRAY).
    raw_frames, observations, _ = frames
    for raw, obs in zip(raw_frames, observations, strict=True):
        small = cv2.resize(raw, (64, 64), interpolation=cv2.INTER_AREA)
        assert np.array_equal(obs[-1], cv2.cvtColor(small, cv2.COLOR_RGB2GRAY))
    assert observations[-1][-1].std() > 10  # a real picture, not a blank frame


def test_grass_has_the_studys_gray_level(frames):
    # CarRacing's two grass colours, (100, 202, 100) and (100, 228, 100): BT.601 rounded gives 160 and 175.
    # BT.709 truncated, as gymnasium's GrayscaleObservation computes it, would give 172 and 191.
    raw_frames, observations, _ = frames
    raw, obs = raw_frames[-1], observations[-1][-1]
    small = cv2.resize(raw, (64, 64), interpolation=cv2.INTER_AREA)
    for color, level in (((100, 202, 100), 160), ((100, 228, 100), 175)):
        grass = np.all(small == color, axis=-1)
        assert grass.sum() > 100 and set(obs[grass].tolist()) == {level}
    grass = np.all(small == (100, 202, 100), axis=-1) | np.all(small == (100, 228, 100), axis=-1)
    bt601 = np.rint(small[grass].astype(np.float64) @ [0.299, 0.587, 0.114])
    assert np.array_equal(obs[grass], bt601.astype(np.uint8))


def test_stacking_order_and_padding_at_reset(frames):
    _, observations, _ = frames
    first = observations[0]
    assert np.all(first[:3] == 0) and first[3].any()  # black padding before the first frame
    second = observations[1]
    assert np.all(second[:2] == 0) and np.array_equal(second[2], first[3])
    for previous, current in zip(observations[:-1], observations[1:], strict=True):
        assert np.array_equal(current[:3], previous[1:])  # oldest first, newest last
    assert not np.array_equal(observations[-1][3], observations[-2][3])


def test_nature_cnn_shapes():
    space = gym.spaces.Box(0, 255, (4, 64, 64), np.uint8)
    cnn = NatureCNN(space, ortho_init=False)
    frames = torch.randint(0, 256, (5, 4, 64, 64), dtype=torch.uint8)
    shapes = []
    x = frames.float() / 255
    for layer in cnn.cnn:
        x = layer(x)
        if isinstance(layer, torch.nn.Conv2d):
            shapes.append(tuple(x.shape[1:]))
    assert shapes == [(32, 15, 15), (64, 6, 6), (64, 4, 4)]
    assert cnn(frames).shape == (5, 512)
    assert NatureCNN(gym.spaces.Box(0, 255, (4, 84, 84), np.uint8), True)(torch.zeros(2, 4, 84, 84)).shape == (2, 512)

    agent = ActorCritic(space, gym.spaces.Box(-1, 1, (3,), np.float32), [], "tanh", False, -2.0, use_sde=True)
    agent.reset_noise(5)
    dist, value = agent(frames)
    assert dist.sample().shape == (5, 3) and dist.log_prob(dist.mean).shape == (5,) and value.shape == (5,)
    assert agent.action_head.log_std.shape == (512, 3)  # gSDE reads the CNN's 512 features
    # One CNN, shared by both heads, which read its features directly (net_arch none).
    assert isinstance(agent.features, NatureCNN)
    assert not list(agent.policy_net.parameters()) and not list(agent.value_net.parameters())


def test_carracing_study_settings():
    config = resolve("--env-id", "CarRacing-v0")
    expected = dict(env_id="CarRacing-v3", total_timesteps=1_000_000, num_envs=8, num_steps=512, minibatch_size=128,
                    update_epochs=20, gamma=0.99, gae_lambda=0.9, learning_rate=3e-5, pixels=True, use_sde=True,
                    sde_sample_freq=4, log_std_init=-2.0, ortho_init=False, clip_init=0.4, net_arch=[])
    assert {key: config[key] for key in expected} == expected


def test_image_env_without_pixels_is_refused(cli):
    code, _, err = cli("--env-id", "CarRacing-v3", "--no-pixels")
    assert code != 0 and "--pixels" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def carracing_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("carracing") / "run"
    code = ppo_clip.main(["--env-id", "CarRacing-v3", "--num-envs", "2", "--num-steps", "40", "--minibatch-size",
                          "40", "--update-epochs", "2", "--total-timesteps", "160", "--max-episode-steps", "30",
                          "--eval-episodes", "0", "--run-dir", str(run_dir)])
    assert code == 0
    return run_dir


def test_short_carracing_run_writes_episodes_and_checkpoint(carracing_run):
    rows = (carracing_run / "episodes.csv").read_text().splitlines()[1:]
    assert len(rows) >= 4 and all(row.split(",")[2] == "30" for row in rows)
    state = torch.load(carracing_run / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["global_step"] == 160
    assert state["agent"]["features.cnn.0.weight"].shape == (32, 4, 8, 8)
    assert state["agent"]["action_head.log_std"].shape == (512, 3)


def test_eval_only_on_a_carracing_checkpoint(carracing_run, cli):
    code, out, err = cli("--eval-only", "--checkpoint", carracing_run / "checkpoint.pt", "--eval-episodes", "2")
    assert code == 0, err
    assert "2 episodes, return" in out
