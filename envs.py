"""Environment construction, wrappers and the study's per-task settings (SPEC §4 and §5).

Pipeline of one training vector env, innermost first:

    gym.make(env_id)                 the task, with its time limit (TimeLimit) as registered
    RecordEpisodeStatistics          raw episode return and length, before anything rescales the reward
    TimeFeature (PyBullet)           appends 1 − k/K to the observation
    SyncVectorEnv / AsyncVectorEnv   n copies, SAME_STEP autoreset
    VecNormalize (if normalising)    running observation normalisation and reward scaling, shared by all copies

SAME_STEP autoreset: when a sub-env's episode ends, the vector env resets it within the same `step()` call,
returns the first observation of the new episode, and puts the last observation of the old one in
`infos["final_obs"]`. Every transition returned is therefore a real one (no dummy reset steps as with
gymnasium's default NEXT_STEP mode), and the final observation is there to bootstrap a truncated episode.
gymnasium's own vector observation wrappers refuse SAME_STEP, which is one reason normalisation lives here.
"""

from __future__ import annotations

import multiprocessing
import pickle
import signal

import gymnasium as gym
import numpy as np
from gymnasium.utils import EzPickle
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorWrapper

# --------------------------------------------------------------------------------------------------------------
# The study's settings (SPEC §5): RL-Zoo's tuned hyperparameters for Stable-Baselines3's PPO.
# --------------------------------------------------------------------------------------------------------------

# Every key is a flag of ppo_clip.py (key `num_envs` is `--num-envs`). These values hold where the table is silent,
# and for gymnasium environments outside the study (Stable-Baselines3's PPO defaults, with 8 envs).
DEFAULT_SETTINGS = {
    "total_timesteps": 1_000_000,
    "num_envs": 8,
    "num_steps": 2048,
    "minibatch_size": 64,
    "update_epochs": 10,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "learning_rate": 3e-4,
    "lr_schedule": "constant",
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "clip_init": 0.2,
    "normalize": False,
    "time_feature": False,
    "net_arch": (64, 64),
    "activation": "tanh",
    "ortho_init": True,
    "log_std_init": 0.0,
}

# PyBullet tasks (SPEC §5 †). gSDE, which the study also used here, arrives with the pixels/gSDE work.
_PYBULLET = {
    "time_feature": True,
    "normalize": True,
    "log_std_init": -2.0,
    "ortho_init": False,
    "activation": "relu",
    "net_arch": (256, 256),
    "clip_init": 0.4,
    "learning_rate": 3e-5,
    "num_steps": 512,
    "minibatch_size": 128,
    "update_epochs": 20,
    "num_envs": 16,
}

STUDY_SETTINGS = {
    "CartPole-v1": {
        "total_timesteps": 100_000, "num_envs": 8, "num_steps": 32, "minibatch_size": 256, "update_epochs": 20,
        "gamma": 0.98, "gae_lambda": 0.8, "learning_rate": 1e-3, "lr_schedule": "linear",
    },
    "Pendulum-v1": {
        "total_timesteps": 2_000_000, "num_envs": 8, "num_steps": 2048, "minibatch_size": 64, "update_epochs": 10,
        "gamma": 0.99, "gae_lambda": 0.95,
    },
    "Acrobot-v1": {
        "total_timesteps": 200_000, "num_envs": 16, "num_steps": 256, "minibatch_size": 64, "update_epochs": 4,
        "gamma": 0.99, "gae_lambda": 0.94, "normalize": True,
    },
    "LunarLanderContinuous-v3": {
        "total_timesteps": 2_000_000, "num_envs": 16, "num_steps": 1024, "minibatch_size": 64, "update_epochs": 4,
        "gamma": 0.999, "gae_lambda": 0.98, "ent_coef": 0.01,
    },
    "BipedalWalker-v3": {
        "total_timesteps": 2_000_000, "num_envs": 16, "num_steps": 2048, "minibatch_size": 64, "update_epochs": 10,
        "gamma": 0.99, "gae_lambda": 0.95, "learning_rate": 2.5e-4, "normalize": True, "ent_coef": 0.001,
    },
    "HopperBulletEnv-v0": {**_PYBULLET, "total_timesteps": 1_000_000, "gamma": 0.99, "gae_lambda": 0.92},
    "Walker2DBulletEnv-v0": {**_PYBULLET, "total_timesteps": 2_000_000, "gamma": 0.99, "gae_lambda": 0.92},
    "HalfCheetahBulletEnv-v0": {**_PYBULLET, "total_timesteps": 2_000_000, "gamma": 0.99, "gae_lambda": 0.9},
}

# The article's ids of tasks whose gymnasium version has moved on.
ENV_ALIASES = {"Pendulum-v0": "Pendulum-v1", "LunarLanderContinuous-v2": "LunarLanderContinuous-v3"}


def resolve_env_id(env_id: str) -> str:
    """The gymnasium id for `env_id` (an article id is mapped); ValueError naming --env-id if it is unknown."""
    env_id = ENV_ALIASES.get(env_id, env_id)
    if "Bullet" in env_id:
        import pybullet_envs_gymnasium  # noqa: F401  (registers the *BulletEnv-v0 ids)
    try:
        gym.spec(env_id)
    except gym.error.Error:
        raise ValueError(
            f"--env-id {env_id!r} is not a registered gymnasium environment; "
            f"the study's tasks are {', '.join(STUDY_SETTINGS)}"
        ) from None
    return env_id


def task_settings(env_id: str) -> dict:
    """The study's settings for a task, over the defaults for keys the study leaves unset."""
    return {**DEFAULT_SETTINGS, **STUDY_SETTINGS.get(env_id, {})}


def check_spaces(observation_space: gym.Space, action_space: gym.Space, env_id: str) -> None:
    """Refuse spaces the networks cannot handle, naming --env-id."""
    if not (isinstance(observation_space, gym.spaces.Box) and len(observation_space.shape) == 1):
        raise ValueError(
            f"--env-id {env_id}: observations of shape {observation_space.shape} are not supported; "
            "a flat Box observation is required"
        )
    if not isinstance(action_space, (gym.spaces.Discrete, gym.spaces.Box)):
        raise ValueError(f"--env-id {env_id}: action space {action_space} is not supported; Discrete or Box required")


# --------------------------------------------------------------------------------------------------------------
# Wrappers
# --------------------------------------------------------------------------------------------------------------


class TimeFeature(gym.Wrapper):
    """Append the remaining-time feature 1 − k/K to the observation (k steps taken this episode, K the time limit).

    Without it a time-limited task is not Markov: the same state is worth less near the limit. SPEC §4.
    """

    def __init__(self, env: gym.Env, max_steps: int | None = None):
        super().__init__(env)
        self.max_steps = max_steps or (env.spec.max_episode_steps if env.spec else None)
        if not self.max_steps:
            raise ValueError("TimeFeature needs a time limit: the env has no max_episode_steps")
        low, high = env.observation_space.low, env.observation_space.high
        self.observation_space = gym.spaces.Box(
            np.append(low, 0.0).astype(np.float32), np.append(high, 1.0).astype(np.float32), dtype=np.float32
        )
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


# --------------------------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------------------------


def make_env(env_id: str, time_feature: bool, render_mode: str | None = None):
    """A thunk building one sub-env (for the vector env constructors)."""

    def thunk():
        if multiprocessing.parent_process() is not None:  # an AsyncVectorEnv worker: Ctrl-C is for the trainer,
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # which stops cleanly and closes the workers itself
        env = gym.make(env_id, render_mode=render_mode)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        if time_feature:
            env = TimeFeature(env)
        return env

    return thunk


def make_vec_env(
    env_id: str,
    num_envs: int,
    time_feature: bool,
    normalize: bool,
    gamma: float,
    vector_env: str = "sync",
    env_state: bytes | None = None,
):
    """The training vector env. `env_state` (from `env_state()`) restores sub-envs mid-episode on resume."""
    if env_state is not None:
        sub_envs = pickle.loads(env_state)
        envs = SyncVectorEnv([lambda env=env: env for env in sub_envs], autoreset_mode=AutoresetMode.SAME_STEP)
    else:
        vector_cls = SyncVectorEnv if vector_env == "sync" else AsyncVectorEnv
        env_fns = [make_env(env_id, time_feature) for _ in range(num_envs)]
        envs = vector_cls(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)
    return VecNormalize(envs, gamma) if normalize else envs


def base_vector_env(envs):
    """The SyncVectorEnv / AsyncVectorEnv under VecNormalize."""
    return envs.env if isinstance(envs, VecNormalize) else envs


def env_state(envs) -> bytes | None:
    """The sub-envs pickled mid-episode, or None when their state cannot be captured.

    That needs a SyncVectorEnv (async sub-envs live in other processes) and envs that pickle their full state.
    Box2D and PyBullet envs use EzPickle, which pickles only the constructor arguments: a resumed run of those
    tasks starts new episodes instead of continuing the interrupted ones.
    """
    vector = base_vector_env(envs)
    if not isinstance(vector, SyncVectorEnv) or any(isinstance(env.unwrapped, EzPickle) for env in vector.envs):
        return None
    return pickle.dumps(vector.envs)


def finished_episodes(infos: dict) -> list[tuple[int, float, int]]:
    """(sub-env index, raw return, length) of each episode that ended in this step of a SAME_STEP vector env."""
    final_info = infos.get("final_info")
    if not final_info or "episode" not in final_info:
        return []
    episode = final_info["episode"]
    return [(int(i), float(episode["r"][i]), int(episode["l"][i])) for i in np.flatnonzero(final_info["_episode"])]
