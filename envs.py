"""Environment construction and wrappers (the tasks and their settings: tasks.py; a checkpoint's envs: env_state.py).

Pipeline of one training vector env, innermost first:

    gym.make(env_id)                 the task, with its time limit (TimeLimit) as registered (CarRacing-v3 from
                                     carracing.CullingCarRacing: gymnasium's frames, drawn faster)
    RecordEpisodeStatistics          raw episode return and length, before anything rescales the reward
    TimeFeature (PyBullet)           appends 1 − k/K to the observation
    pixel pipeline (CarRacing)       resize to 64×64, grayscale, stack 4 frames: uint8 of shape (4, 64, 64)
    SyncVectorEnv / AsyncVectorEnv   n copies, SAME_STEP autoreset
    VecNormalize (if normalising)    running observation normalisation and reward scaling, shared by all copies

SAME_STEP autoreset: when a sub-env's episode ends, the vector env resets it within the same `step()` call,
returns the first observation of the new episode, and puts the last observation of the old one in
`infos["final_obs"]`. Every transition returned is therefore a real one (no dummy reset steps as with
gymnasium's default NEXT_STEP mode), and the final observation is there to bootstrap a truncated episode.
gymnasium's own vector observation wrappers refuse SAME_STEP, which is one reason normalisation lives here.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import signal
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorWrapper

from tasks import MissingPackage, first_line, register

# --------------------------------------------------------------------------------------------------------------
# Wrappers
# --------------------------------------------------------------------------------------------------------------


def time_feature_space(space: gym.spaces.Box) -> gym.spaces.Box:
    """An observation space with the time feature appended: its bounds and [0, 1], float32."""
    return gym.spaces.Box(np.append(space.low, 0.0).astype(np.float32), np.append(space.high, 1.0).astype(np.float32),
                          dtype=np.float32)


class TimeFeature(gym.Wrapper):
    """Append the remaining-time feature 1 − k/K to the observation (k steps taken this episode, K the time limit).

    Without it a time-limited task is not Markov: the same state is worth less near the limit.
    """

    def __init__(self, env: gym.Env, max_steps: int | None = None):
        super().__init__(env)
        self.max_steps = max_steps or (env.spec.max_episode_steps if env.spec else None)
        if not self.max_steps:
            raise ValueError("TimeFeature needs a time limit: the env has no max_episode_steps")
        self.observation_space = time_feature_space(env.observation_space)
        self.steps = 0

    def _with_feature(self, observation):
        return np.append(observation, 1.0 - self.steps / self.max_steps).astype(np.float32)

    def reset(self, **kwargs):
        self.steps = 0
        observation, info = self.env.reset(**kwargs)
        return self._with_feature(observation), info

    def step(self, action):
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        return self._with_feature(observation), reward, terminated, truncated, info


FRAME_SIZE = 64
FRAME_STACK = 4


def pixel_pipeline(env: gym.Env) -> gym.Env:
    """RGB frames → uint8 (FRAME_STACK, 64, 64): resize, grayscale, stack, channels first, as the study's wrappers did.

    The RGB frame is resized to 64×64 with OpenCV's area interpolation (gymnasium's ResizeObservation), then turned
    into grayscale by OpenCV's RGB→gray conversion (ITU-R BT.601 weights 0.299, 0.587, 0.114, rounded), and the
    last 4 frames are stacked, oldest first, padded with black frames after a reset (as Stable-Baselines3's
    VecFrameStack). The frames stay uint8; the network divides by 255.
    """
    import cv2

    env = gym.wrappers.ResizeObservation(env, (FRAME_SIZE, FRAME_SIZE))
    gray_space = gym.spaces.Box(0, 255, (FRAME_SIZE, FRAME_SIZE), np.uint8)
    env = gym.wrappers.TransformObservation(env, lambda frame: cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), gray_space)
    return gym.wrappers.FrameStackObservation(env, FRAME_STACK, padding_type="zero")


class RunningMeanStd:
    """Mean and variance of a stream of batches (Chan et al.'s parallel algorithm), in float64.

    `count` starts at 0, so after any number of updates `mean` and `var` are exactly numpy's mean and (population)
    variance of everything seen so far.
    """

    def __init__(self, shape: tuple = ()):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = 0.0

    def update(self, batch: np.ndarray) -> None:
        batch = np.asarray(batch, np.float64)
        batch_mean, batch_var, batch_count = batch.mean(axis=0), batch.var(axis=0), batch.shape[0]
        total = self.count + batch_count
        delta = batch_mean - self.mean
        m2 = self.var * self.count + batch_var * batch_count + delta**2 * self.count * batch_count / total
        self.mean = self.mean + delta * batch_count / total
        self.var = m2 / total
        self.count = total

    def state_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.mean = np.asarray(state["mean"], np.float64)
        self.var = np.asarray(state["var"], np.float64)
        self.count = float(state["count"])


class VecNormalize(VectorWrapper):
    """Observation normalisation and reward scaling for a SAME_STEP vector env, as Stable-Baselines3's VecNormalize.

    obs  → clip((obs − μ_obs) / sqrt(σ²_obs + 1e-8), ±10), μ and σ² running over all observations seen;
    r    → clip(r / sqrt(σ²_R + 1e-8), ±10), σ²_R the running variance of the discounted return R ← γ·R + r
           (R is reset at episode ends).
    The final observation of an ended episode is normalised too, so that V(final obs) sees what V was trained on.
    With `training = False` the statistics are frozen (evaluation); they go into checkpoints via `state_dict()`.
    """

    def __init__(self, env, gamma: float, clip: float = 10.0, epsilon: float = 1e-8):
        super().__init__(env)
        self.gamma, self.clip, self.epsilon = gamma, clip, epsilon
        self.obs_rms = RunningMeanStd(env.single_observation_space.shape)
        self.ret_rms = RunningMeanStd(())
        self.returns = np.zeros(env.num_envs, np.float64)
        self.training = True

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        scaled = (obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon)
        return np.clip(scaled, -self.clip, self.clip).astype(np.float32)

    def scale_reward(self, rewards: np.ndarray) -> np.ndarray:
        return np.clip(rewards / np.sqrt(self.ret_rms.var + self.epsilon), -self.clip, self.clip)

    def reset(self, **kwargs):
        obs, infos = self.env.reset(**kwargs)
        self.returns[:] = 0.0
        if self.training:
            self.obs_rms.update(obs)
        return self.normalize_obs(obs), infos

    def step(self, actions):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        if self.training:
            self.obs_rms.update(obs)
            self.returns = self.returns * self.gamma + rewards
            self.ret_rms.update(self.returns)
        scaled_rewards = self.scale_reward(rewards)
        self.returns[terminations | truncations] = 0.0
        if "final_obs" in infos:
            final_obs = infos["final_obs"].copy()
            for i in np.flatnonzero(infos["_final_obs"]):
                final_obs[i] = self.normalize_obs(final_obs[i])
            infos = {**infos, "final_obs": final_obs}
        return self.normalize_obs(obs), scaled_rewards, terminations, truncations, infos

    def state_dict(self) -> dict:
        return {
            "obs_rms": self.obs_rms.state_dict(),
            "ret_rms": self.ret_rms.state_dict(),
            "returns": self.returns.tolist(),
        }

    def load_statistics(self, state: dict) -> None:
        """The running statistics only (what evaluation needs, whatever its number of envs)."""
        self.obs_rms.load_state_dict(state["obs_rms"])
        self.ret_rms.load_state_dict(state["ret_rms"])

    def load_state_dict(self, state: dict) -> None:
        """Statistics and the per-env discounted returns, to resume training with the same envs."""
        self.load_statistics(state)
        self.returns = np.asarray(state["returns"], np.float64)


# gymnasium classes that make_env replaces with a faster equivalent (the same observations, rewards and frames), as
# entry points that gymnasium imports when such an env is made.
FASTER_ENTRY_POINTS = {"gymnasium.envs.box2d.car_racing:CarRacing": "carracing:CullingCarRacing"}


# --------------------------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------------------------


def env_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """gymnasium's registered spec of `env_id`, with its class swapped for the one in FASTER_ENTRY_POINTS if there is
    one (the same env, computed faster)."""
    spec = gym.spec(env_id)
    if spec.entry_point in FASTER_ENTRY_POINTS:
        spec = dataclasses.replace(spec, entry_point=FASTER_ENTRY_POINTS[spec.entry_point])
    return spec


def make_env(env_id: str, time_feature: bool = False, pixels: bool = False, max_episode_steps: int | None = None,
             video_dir: Path | None = None, video_episodes: int = 0):
    """A thunk building one sub-env (for the vector env constructors).

    With `video_dir`, the first `video_episodes` episodes are recorded as MP4 files there.
    """

    def thunk():
        if multiprocessing.parent_process() is not None:  # an AsyncVectorEnv worker: Ctrl-C and SIGTERM are for
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trainer, which stops cleanly and closes the workers
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        register(env_id)  # a resumed or evaluated run has not been through resolve_env_id in this process
        env = gym.make(env_spec(env_id), max_episode_steps=max_episode_steps,
                       render_mode="rgb_array" if video_dir else None)
        if video_dir:  # off-screen frames from env.render(), encoded by moviepy; no display needed
            env = gym.wrappers.RecordVideo(env, str(video_dir), name_prefix="eval", disable_logger=True,
                                           episode_trigger=lambda episode: episode < video_episodes)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        if time_feature:
            env = TimeFeature(env)
        if pixels:
            env = pixel_pipeline(env)
        return env

    return thunk


def make_vec_env(args, num_envs: int, vector_env: str = "sync", sub_envs: list[gym.Env] | None = None,
                 video_dir: Path | None = None, video_episodes: int = 0, backend: str | None = None):
    """The vector env of a run's settings (args.env_id, env_backend, time_feature, pixels, max_episode_steps,
    normalize, gamma); `backend` instead of args.env_backend where given (evaluation is gymnasium's).

    `sub_envs` (a checkpoint's envs, from `load_env_state()`) continue their episodes on resume.
    """
    if (backend or args.env_backend) == "envpool":
        vec_env = EnvPoolVectorEnv(args.env_id, num_envs, args.max_episode_steps, args.time_feature)
    elif sub_envs is not None:
        vec_env = SyncVectorEnv([lambda env=env: env for env in sub_envs], autoreset_mode=AutoresetMode.SAME_STEP)
    else:
        vector_cls = SyncVectorEnv if vector_env == "sync" else AsyncVectorEnv
        env_fns = [make_env(args.env_id, args.time_feature, args.pixels, args.max_episode_steps, video_dir,
                            video_episodes) for _ in range(num_envs)]
        vec_env = vector_cls(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)
    return VecNormalize(vec_env, args.gamma) if args.normalize else vec_env


# The tasks that --env-backend envpool runs: those whose EnvPool env steps as gymnasium's from the same state
# (tests/test_envpool.py). EnvPool's Pendulum-v1 does not at top speed: it moves the angle by the speed before
# clipping it to 8 (gymnasium's Pendulum-v0 did), where gymnasium's Pendulum-v1 clips first. LunarLanderContinuous,
# BipedalWalker and CarRacing have EnvPool envs too, but Box2D's state cannot be set, so they would need a learning
# check first.
ENVPOOL_TASKS = ("CartPole-v1", "Acrobot-v1", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")


def check_backend(args) -> None:
    """ValueError naming --env-backend for a task that EnvPool does not run here, or without the package."""
    if args.env_backend != "envpool":
        return
    if args.env_id not in ENVPOOL_TASKS or args.pixels:
        raise ValueError(f"--env-backend envpool runs {', '.join(ENVPOOL_TASKS)}, not {args.env_id}; use "
                         "--env-backend gymnasium")
    try:
        import envpool  # noqa: F401
    except ImportError as error:
        raise MissingPackage(f"--env-backend envpool needs the envpool package, which does not import "
                             f"({first_line(error)}): pip install -r requirements.txt") from None


class EnvPoolVectorEnv(gym.vector.VectorEnv):
    """EnvPool's C++ vector env with the contract of make_env's envs in a SAME_STEP SyncVectorEnv: an env whose
    episode ends is reset within the same step, its last observation in infos["final_obs"] (to bootstrap a
    truncation from) and its raw return and length in infos["final_info"]["episode"] (as RecordEpisodeStatistics
    puts them), terminations and truncations apart, and the time feature 1 − k/K appended where asked.

    EnvPool resets an ended env at the next step() by itself (a step whose action is ignored and whose reward is 0);
    resetting it at once, by its id, cancels that. EnvPool seeds env i with seed + i when the pool is made, as
    gymnasium's reset(seed=seed) seeds sub-env i, so a reset with a seed makes the pool anew. Its state cannot be
    saved: a resumed run starts new episodes.

    EnvPool's gymnasium API reads terminated as done and not truncated, so an episode that ends by its own rule (a fall,
    the goal) on the step its time limit falls reads as truncated only, where gymnasium's says both and the rollout
    must not bootstrap. Such a step's rule is read again from a gymnasium env put in its final state."""

    def __init__(self, env_id: str, num_envs: int, max_episode_steps: int | None = None, time_feature: bool = False):
        import envpool

        limit = {"max_episode_steps": max_episode_steps} if max_episode_steps else {}
        self.make = lambda seed: envpool.make_gymnasium(env_id, num_envs=num_envs, seed=seed, **limit)
        register(env_id)
        self.rules = gym.make(env_spec(env_id)).unwrapped
        self.pool, self.num_envs, self.time_feature = self.make(0), num_envs, time_feature
        self.max_steps = self.pool.spec.config.max_episode_steps
        space = time_feature_space(self.pool.observation_space) if time_feature else self.pool.observation_space
        self.single_observation_space, self.single_action_space = space, self.pool.action_space
        self.observation_space = gym.vector.utils.batch_space(space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}
        self.returns, self.lengths = np.zeros(num_envs), np.zeros(num_envs, np.int64)

    def observations(self, obs: np.ndarray, elapsed: np.ndarray) -> np.ndarray:
        if not self.time_feature:
            return obs
        return np.column_stack([obs, 1.0 - elapsed / self.max_steps]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        if seed is not None:
            self.pool.close()
            self.pool = self.make(seed)
        obs, info = self.pool.reset()
        self.returns[:], self.lengths[:] = 0.0, 0
        return self.observations(obs, info["elapsed_step"]), {}

    def step(self, actions):
        obs, rewards, terminations, truncations, info = self.pool.step(np.asarray(actions))
        rewards = rewards.astype(np.float64)  # as gymnasium's vector envs return them
        for i in np.flatnonzero(truncations):
            terminations[i] = ends_by_rule(self.rules, obs[i])
        self.returns += rewards
        self.lengths += 1
        obs, infos = self.observations(obs, info["elapsed_step"]), {}
        ended = terminations | truncations
        if ended.any():
            ids = np.flatnonzero(ended)
            final_obs = np.empty(self.num_envs, dtype=object)
            final_obs[ids] = list(obs[ids])
            episode = {"r": self.returns.copy(), "l": self.lengths.copy()}
            infos = {"final_obs": final_obs, "_final_obs": ended, "final_info": {"episode": episode,
                                                                                  "_episode": ended}}
            reset_obs, reset_info = self.pool.reset(ids)
            obs = obs.copy()
            obs[ids] = self.observations(reset_obs, reset_info["elapsed_step"])
            self.returns[ids], self.lengths[ids] = 0.0, 0
        return obs, rewards, terminations, truncations, infos

    def close_extras(self, **kwargs):
        self.pool.close()
        self.rules.close()


def set_state_from_observation(env: gym.Env, obs: np.ndarray) -> None:
    """Put the unwrapped gymnasium env of a task of ENVPOOL_TASKS, or Pendulum-v1, in the state `obs` shows."""
    env_id = env.spec.id
    if env_id == "CartPole-v1":
        env.state = obs.astype(np.float64)
    elif env_id == "Pendulum-v1":
        env.state = np.array([np.arctan2(obs[1], obs[0]), obs[2]], np.float64)
    elif env_id == "Acrobot-v1":
        env.state = np.array([np.arctan2(obs[1], obs[0]), np.arctan2(obs[3], obs[2]), obs[4], obs[5]], np.float64)
    else:  # MuJoCo: the observation leaves out the x position, which no reward or termination reads
        nq = env.model.nq
        env.set_state(np.concatenate([[0.0], obs[:nq - 1]]), obs[nq - 1:])


def ends_by_rule(env: gym.Env, obs: np.ndarray) -> bool:
    """Whether the unwrapped gymnasium env `env` ends its episode, time limits aside, in the state `obs` shows."""
    set_state_from_observation(env, obs)
    if env.spec.id == "CartPole-v1":  # CartPole-v1's step() tests these bounds
        x, _, theta, _ = env.state
        return bool(abs(x) > env.x_threshold or abs(theta) > env.theta_threshold_radians)
    if env.spec.id == "Acrobot-v1":
        return bool(env._terminal())
    # Hopper's and Walker2d's health (HalfCheetah never ends). Hopper's also bounds the velocities by 100, which its
    # observation clips to 10: a velocity that large is out of its reach here.
    return getattr(env, "_terminate_when_unhealthy", False) and not env.is_healthy


def base_vector_env(vec_env):
    """The SyncVectorEnv / AsyncVectorEnv under VecNormalize."""
    return vec_env.env if isinstance(vec_env, VecNormalize) else vec_env

def obs_dtype(dtype: np.dtype) -> torch.dtype:
    """How observations are held in torch: images stay uint8 (the CNN scales them); everything else is float32."""
    return torch.uint8 if dtype == np.uint8 else torch.float32


def obs_to_tensor(obs: np.ndarray, device) -> torch.Tensor:
    return torch.as_tensor(obs, dtype=obs_dtype(obs.dtype), device=device)


def env_actions(actions: torch.Tensor, action_space: gym.Space) -> np.ndarray:
    """What the env receives: Gaussian samples are clipped to the bounds here, and stored unclipped."""
    actions = actions.cpu().numpy()
    if isinstance(action_space, gym.spaces.Box):
        return np.clip(actions, action_space.low, action_space.high)
    return actions


def finished_episodes(infos: dict) -> list[tuple[int, float, int]]:
    """(sub-env index, raw return, length) of each episode that ended in this step of a SAME_STEP vector env."""
    final_info = infos.get("final_info")
    if not final_info or "episode" not in final_info:
        return []
    episode = final_info["episode"]
    return [(int(i), float(episode["r"][i]), int(episode["l"][i])) for i in np.flatnonzero(final_info["_episode"])]
