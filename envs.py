"""Environment construction, wrappers and the study's per-task settings (docs/method.md).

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

import copy
import dataclasses
import io
import multiprocessing
import os
import pickle
import signal
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorWrapper

# --------------------------------------------------------------------------------------------------------------
# The study's settings (docs/method.md, "The study's settings"): RL-Zoo's tuned hyperparameters for
# Stable-Baselines3's PPO. Every key is a field of ppo_clip.Args (key `num_envs` is the flag `--num-envs`), whose
# defaults hold where a task says nothing, and for any gymnasium environment outside the study.
# --------------------------------------------------------------------------------------------------------------

# PyBullet tasks: time feature, normalisation, gSDE, 256×256 ReLU networks.
_PYBULLET = {
    "use_sde": True,
    "sde_sample_freq": 4,
    "time_feature": True,
    "normalize": True,
    "log_std_init": -2.0,
    "ortho_init": False,
    "activation": "relu",
    "net_arch": [256, 256],
    "clip_init": 0.4,
    "learning_rate": 3e-5,
    "num_steps": 512,
    "minibatch_size": 128,
    "update_epochs": 20,
    "num_envs": 16,
}

# MuJoCo tasks: what the Zoo's three entries share, and the policy_kwargs of Hopper's and HalfCheetah's,
# dict(log_std_init=-2, ortho_init=False, activation_fn=nn.ReLU, net_arch=dict(pi=[256, 256], vf=[256, 256])).
_MUJOCO = {"total_timesteps": 1_000_000, "normalize": True, "num_envs": 1, "num_steps": 512}
_ZOO_MUJOCO_NETWORK = {"net_arch": [256, 256], "activation": "relu", "log_std_init": -2.0, "ortho_init": False}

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
    # Pixels through the Nature-CNN, whose 512 features feed the heads directly (no hidden layers: net_arch []).
    "CarRacing-v3": {
        "total_timesteps": 1_000_000, "num_envs": 8, "num_steps": 512, "minibatch_size": 128, "update_epochs": 20,
        "gamma": 0.99, "gae_lambda": 0.9, "learning_rate": 3e-5, "pixels": True, "net_arch": [],
        "use_sde": True, "sde_sample_freq": 4, "log_std_init": -2.0, "ortho_init": False, "clip_init": 0.4,
    },
    # MuJoCo, beyond the study: the RL Zoo's tuned settings for the v4 tasks (the v5 tasks have none), every key as
    # written in DLR-RM/rl-baselines3-zoo, hyperparams/ppo.yml (commit 208b6fd), Hopper-v4, Walker2d-v4 and
    # HalfCheetah-v4. A key that an entry leaves out is SB3's PPO default, which is Args' (Walker2d: 64,64 tanh nets,
    # log-std init 0, orthogonal init). The Zoo's `normalize: true` is VecNormalize with the algorithm's γ, as here.
    "Hopper-v5": {
        **_MUJOCO, "minibatch_size": 32, "update_epochs": 5, "gamma": 0.999, "gae_lambda": 0.99,
        "learning_rate": 9.80828e-05, "clip_init": 0.2, "ent_coef": 0.00229519, "vf_coef": 0.835671,
        "max_grad_norm": 0.7, **_ZOO_MUJOCO_NETWORK,
    },
    "Walker2d-v5": {
        **_MUJOCO, "minibatch_size": 32, "update_epochs": 20, "gamma": 0.99, "gae_lambda": 0.95,
        "learning_rate": 5.05041e-05, "clip_init": 0.1, "ent_coef": 0.000585045, "vf_coef": 0.871923,
        "max_grad_norm": 1.0,
    },
    "HalfCheetah-v5": {
        **_MUJOCO, "minibatch_size": 64, "update_epochs": 20, "gamma": 0.98, "gae_lambda": 0.92,
        "learning_rate": 2.0633e-05, "clip_init": 0.1, "ent_coef": 0.000401762, "vf_coef": 0.58096,
        "max_grad_norm": 0.8, **_ZOO_MUJOCO_NETWORK,
    },
}

# Other named settings of some tasks (--settings NAME), each a variant of the runs: a run made with them is never
# pooled with, or skipped for, a run of the task's own settings. cleanrl: the PPO paper's MuJoCo settings, as
# CleanRL's ppo_continuous_action.py runs them (vwxyzjn/cleanrl; its 2,382.9 ± 271.7 on Hopper-v4 over 3 seeds),
# the same for the three robots. CleanRL also clips the value loss; this PPO does not.
_CLEANRL_MUJOCO = {
    "total_timesteps": 1_000_000, "num_envs": 1, "num_steps": 2048, "minibatch_size": 64, "update_epochs": 10,
    "learning_rate": 3e-4, "lr_schedule": "linear", "gamma": 0.99, "gae_lambda": 0.95, "clip_init": 0.2,
    "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5, "net_arch": [64, 64], "activation": "tanh",
    "ortho_init": True, "log_std_init": 0.0, "normalize": True,
}
NAMED_SETTINGS = {"cleanrl": {env_id: _CLEANRL_MUJOCO for env_id in ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")}}

# The tasks by family, in the order of the study's tables and figures (report.py's 3-panel figures, one per group).
TASK_GROUPS = {
    "classic": ("CartPole-v1", "Pendulum-v1", "Acrobot-v1"),
    "box2d": ("LunarLanderContinuous-v3", "BipedalWalker-v3", "CarRacing-v3"),
    "pybullet": ("HopperBulletEnv-v0", "Walker2DBulletEnv-v0", "HalfCheetahBulletEnv-v0"),
    "mujoco": ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"),
}
# The groups that extend the study rather than reproduce it: tasks it did not run (it trained the PyBullet ports of the
# three robots, as MuJoCo was not free in 2021), with settings from elsewhere. run_all.sh runs them when --envs names
# them; the article has no numbers for them.
EXTENSIONS = {"mujoco": "extends the study: the RL Zoo's settings for the v4 tasks, not the article's"}


def study_tasks(extensions: bool = False) -> list[str]:
    """The study's tasks in the order of TASK_GROUPS (run_all.sh's default grid, report.py and the tests read this
    list); with `extensions`, then those of the groups in EXTENSIONS (the tasks that run_all.sh --envs accepts)."""
    return [env_id for name, group in TASK_GROUPS.items() if extensions or name not in EXTENSIONS for env_id in group]


# The article's ids of tasks whose gymnasium version has moved on.
ENV_ALIASES = {
    "Pendulum-v0": "Pendulum-v1",
    "LunarLanderContinuous-v2": "LunarLanderContinuous-v3",
    "CarRacing-v0": "CarRacing-v3",
}


def gymnasium_id(env_id: str) -> str:
    """The id that `env_id` trains as: an article's id is mapped (ENV_ALIASES); any other id is itself."""
    return ENV_ALIASES.get(env_id, env_id)


class MissingPackage(ImportError):
    """A task's simulator is not installed (or not importable): reported as one line naming the package."""


def register(env_id: str) -> None:
    """Make sure `env_id` can be made: the PyBullet ids are registered once pybullet_envs_gymnasium is imported; the
    MuJoCo tasks need the mujoco package (MissingPackage if it does not import)."""
    if "Bullet" in env_id:
        import pybullet_envs_gymnasium  # noqa: F401
    elif env_id in gym.registry and str(gym.registry[env_id].entry_point).startswith("gymnasium.envs.mujoco"):
        import_mujoco(env_id)


def first_line(error: BaseException, limit: int = 120) -> str:
    """An exception's message cut to one line of at most `limit` characters (or its type's name), for an error
    that is one line."""
    return (str(error).strip().splitlines() or [type(error).__name__])[0][:limit]


def import_mujoco(env_id: str):
    """The mujoco module, set up for off-screen rendering and with its warnings kept out of the working directory.

    --capture-video renders with OpenGL. With no display and no MUJOCO_GL given, that is OSMesa (Debian's libosmesa6;
    EGL needs a GPU): MUJOCO_GL=osmesa, which must be set before mujoco or PyOpenGL is imported. MuJoCo appends each
    warning (HalfCheetah's model uses the deprecated `settotalmass`) to MUJOCO_LOG.TXT in the working directory as
    well as printing it; only the printing is kept.
    """
    if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
        os.environ["MUJOCO_GL"] = "osmesa"
    try:
        import mujoco
    except (ImportError, OSError) as error:
        raise MissingPackage(f"--env-id {env_id} needs the mujoco package, which does not import "
                             f"({first_line(error)}): pip install -r requirements.txt") from None
    log = mujoco.MjLogConfig.get()
    log.logto_file = False
    log.set()
    return mujoco


def resolve_env_id(env_id: str) -> str:
    """The gymnasium id for `env_id` (an article id is mapped); ValueError naming --env-id if it is unknown."""
    env_id = gymnasium_id(env_id)
    register(env_id)
    try:
        gym.spec(env_id)
    except gym.error.Error:
        raise ValueError(
            f"--env-id {env_id!r} is not a registered gymnasium environment; "
            f"the study's tasks are {', '.join(STUDY_SETTINGS)}"
        ) from None
    return env_id


def saved_env_id(env_id, source: str) -> str:
    """An env id read from a checkpoint (`source` names it), registered so that it can be made: only an id that
    gymnasium has registered, with the PyBullet and MuJoCo ids (register()). ValueError for any other, above all an
    id "module:Env", which gym.make would make by importing that module."""
    if isinstance(env_id, str) and ":" not in env_id:
        register(env_id)
        if env_id in gym.registry:
            return env_id
    raise ValueError(f"{source}: its config names the env id {env_id!r}, which is not a registered gymnasium id "
                     f"(the study's tasks are {', '.join(STUDY_SETTINGS)}); refused, nothing imported")


def task_settings(env_id: str, settings: str = "study") -> dict:
    """A task's settings, a copy that a run may change: the study's (none for a task outside it), or those that
    NAMED_SETTINGS names (ValueError naming --settings for a task they do not cover)."""
    if settings == "study":
        return copy.deepcopy(STUDY_SETTINGS.get(env_id, {}))
    if env_id not in NAMED_SETTINGS[settings]:
        raise ValueError(f"--settings {settings} has settings for {', '.join(NAMED_SETTINGS[settings])}, not "
                         f"{env_id}; use --settings study")
    return copy.deepcopy(NAMED_SETTINGS[settings][env_id])


# The settings that ppo_clip.py --help shows as the columns of its table of the tasks, and their headers.
TABLE_COLUMNS = {"total_timesteps": "T", "num_envs": "envs", "num_steps": "steps", "minibatch_size": "batch",
                 "update_epochs": "epochs", "gamma": "gamma", "gae_lambda": "lambda", "learning_rate": "lr",
                 "lr_schedule": "lr decay", "clip_init": "clip0"}


def settings_help(defaults: dict) -> str:
    """The settings of the tasks in TASK_GROUPS as text (ppo_clip.py --help): a table of TABLE_COLUMNS, group by
    group, then for each task the flags of its other settings that differ from `defaults` (Args' fields, which hold
    where a task says nothing)."""
    width = {key: 12 if key == "learning_rate" else 9 for key in TABLE_COLUMNS}  # the Zoo's rates: 9.80828e-05

    def row(name, values: dict) -> str:
        return f"    {name:<25}" + "".join(f"{values[key]:>{width[key]}{'' if isinstance(values[key], str) else 'g'}}"
                                          for key in TABLE_COLUMNS)

    lines = ["The tasks' settings, by group (T: total timesteps; steps: per env per rollout; batch: minibatch size; "
             "lr decay: --lr-schedule; clip0: --clip-init):", row("task", TABLE_COLUMNS)]
    for group, env_ids in TASK_GROUPS.items():
        lines.append(f"  {group}" + (f" ({EXTENSIONS[group]})" if group in EXTENSIONS else "") + ":")
        lines += [row(env_id, {**defaults, **task_settings(env_id)}) for env_id in env_ids]
    lines += ["", "Their other settings, as the flags that give them (the defaults hold for the rest):"]
    for env_id in study_tasks(extensions=True):
        flags = [flag(key, value) for key, value in task_settings(env_id).items()
                 if key not in TABLE_COLUMNS and value != defaults[key]]
        line = f"  {env_id}:"
        for text in flags:  # wrapped between flags, never inside one
            if len(line) + len(text) >= 118:
                lines.append(line)
                line = "    "
            line += " " + text
        lines += [line] if flags else []
    for name, tasks in NAMED_SETTINGS.items():
        lines += ["", f"--settings {name}, for {', '.join(tasks)}: the flags that give them (the defaults hold for "
                  "the rest):"]
        for env_id, settings in tasks.items():
            lines.append(f"  {env_id}: " + " ".join(flag(key, value) for key, value in settings.items()
                                                    if value != defaults[key]))
    return "\n".join(lines)


def flag(key: str, value=None) -> str:
    """The flag of a setting (--num-envs for the field num_envs) and, with a value, the flag that sets it to that:
    --normalize, --no-ortho-init, --net-arch 256,256, --ent-coef 0.01."""
    name = "--" + key.replace("_", "-")
    if isinstance(value, bool):
        return name if value else "--no-" + name[2:]
    return name if value is None else f"{name} {shown(value)}"


def shown(value) -> str:
    """A setting's value as its flag takes it: layer sizes 64,64 (none: no hidden layers)."""
    return (",".join(map(str, value)) or "none") if isinstance(value, list) else str(value)


def check_spaces(observation_space: gym.Space, action_space: gym.Space, env_id: str, pixels: bool) -> None:
    """Refuse spaces the networks cannot handle, naming the flag. `observation_space` is the raw env's."""
    shape = getattr(observation_space, "shape", None)
    if pixels:
        if not (isinstance(observation_space, gym.spaces.Box) and len(shape) == 3 and shape[-1] == 3
                and observation_space.dtype == np.uint8):
            raise ValueError(f"--pixels: --env-id {env_id} observations are {observation_space}, not RGB images "
                             "(height, width, 3) of uint8")
    elif not (isinstance(observation_space, gym.spaces.Box) and len(shape) == 1):
        hint = "; for images pass --pixels" if shape and len(shape) == 3 else ""
        raise ValueError(
            f"--env-id {env_id}: observations of shape {shape} are not supported; a flat Box is required{hint}"
        )
    if not isinstance(action_space, (gym.spaces.Discrete, gym.spaces.Box)):
        raise ValueError(f"--env-id {env_id}: action space {action_space} is not supported; Discrete or Box required")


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


# Environments whose whole state is plain Python and numpy, so that a pickle restores them mid-episode in another
# process. Box2D envs use EzPickle, which pickles only the constructor arguments; a PyBullet env pickles the integer id
# of a physics-server connection that a new process does not have. MuJoCo envs use EzPickle too, but their state is
# MuJoCo's integration state, which EnvPickler saves beside the constructor arguments.
PICKLABLE_ENV_MODULES = ("gymnasium.envs.classic_control.", "gymnasium.envs.toy_text.")


def is_mujoco_env(env: gym.Env) -> bool:
    """A gymnasium MuJoCo env (a MujocoEnv: the v4 and v5 tasks, not the mujoco-py ones of v2 and v3)."""
    if not type(env).__module__.startswith("gymnasium.envs.mujoco."):
        return False
    from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

    return isinstance(env, MujocoEnv)


class EnvPickler(pickle.Pickler):
    """A pickler that saves MuJoCo envs whole: their constructor arguments, their random generator (the reset noise),
    and MuJoCo's integration state (mjSTATE_INTEGRATION: time, positions, velocities, actuator activations, controls,
    applied forces and the constraint solver's warm start, all that mj_step reads), restored by restore_mujoco_env.
    Every other object pickles as pickle would pickle it."""

    def reducer_override(self, obj):
        if not is_mujoco_env(obj):
            return NotImplemented
        import mujoco

        physics = np.empty(mujoco.mj_stateSize(obj.model, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(obj.model, obj.data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        attributes = {name: getattr(obj, name) for name in ("spec", "_np_random", "_np_random_seed")}
        return restore_mujoco_env, (type(obj), obj._ezpickle_args, obj._ezpickle_kwargs, attributes, physics)


def restore_mujoco_env(env_class, args, kwargs, attributes: dict, physics: np.ndarray) -> gym.Env:
    """A MuJoCo env pickled by EnvPickler: built anew from its arguments, then put back in the state it was saved in."""
    mujoco = import_mujoco(attributes["spec"].id)
    env = env_class(*args, **kwargs)
    vars(env).update(attributes)
    mujoco.mj_setState(env.model, env.data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
    return env


def env_state(vec_env) -> bytes | None:
    """The sub-envs pickled mid-episode, or None when their state cannot be captured.

    That needs a SyncVectorEnv (async sub-envs live in other processes) and envs from PICKLABLE_ENV_MODULES or MuJoCo
    envs; a resumed run of any other task starts new episodes instead of continuing the interrupted ones.
    """
    vector = base_vector_env(vec_env)
    if not isinstance(vector, SyncVectorEnv) or not all(
        type(env.unwrapped).__module__.startswith(PICKLABLE_ENV_MODULES) or is_mujoco_env(env.unwrapped)
        for env in vector.envs
    ):
        return None
    buffer = io.BytesIO()
    EnvPickler(buffer).dump(vector.envs)
    return buffer.getvalue()


# --------------------------------------------------------------------------------------------------------------
# Loading a checkpoint's envs: nothing but what a run's saved envs are made of
# --------------------------------------------------------------------------------------------------------------


class EnvStateError(ValueError):
    """A checkpoint's env state that is not a run's saved envs, refused before anything in it is built."""


# What env_state() pickles besides the env itself, as exact (module, name) pairs: make_env's wrappers, the spaces
# and spec they hold, and numpy's arrays and random generators. Never whole modules: gymnasium.envs.registration
# alone has load_env_creator, which turns "os:system" into a callable that a pickle could then call.
ENV_STATE_CLASSES = {
    ("collections", "deque"),
    ("gymnasium.envs.registration", "EnvSpec"),
    ("gymnasium.envs.registration", "WrapperSpec"),
    ("gymnasium.wrappers.common", "TimeLimit"),
    ("gymnasium.wrappers.common", "OrderEnforcing"),
    ("gymnasium.wrappers.common", "PassiveEnvChecker"),
    ("gymnasium.wrappers.common", "RecordEpisodeStatistics"),
    ("envs", "TimeFeature"),
    ("gymnasium.spaces.box", "Box"),
    ("gymnasium.spaces.discrete", "Discrete"),
    ("gymnasium.spaces.tuple", "Tuple"),
    ("numpy", "dtype"),
    ("numpy", "ndarray"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.random._pcg64", "PCG64"),
    ("numpy.random.bit_generator", "SeedSequence"),
    ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
}
# Callables whose arguments are checked before they are called (EnvUnpickler's methods of the same role).
CHECKED_CALLABLES = {
    ("numpy.random._pickle", "__bit_generator_ctor"): "bit_generator",
    ("numpy.random._pickle", "__generator_ctor"): "generator",
    ("envs", "restore_mujoco_env"): "mujoco_env",
}


class MujocoClass:
    """The run's MuJoCo env class as the unpickler hands it out: usable only as restore_mujoco_env's first argument,
    so that a pickle cannot build the env itself (EzPickle's __setstate__ would call its constructor with whatever
    arguments the pickle gives)."""

    def __init__(self, env_class: type):
        self.env_class = env_class


def same_value(a, b) -> bool:
    """Equal and of the same types throughout (constructor arguments: tuples, dicts, numbers, strings, arrays)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_value(a[key], b[key]) for key in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(map(same_value, a, b))
    return a == b


class EnvUnpickler(pickle.Unpickler):
    """Unpickles env_state() of a run whose env is like `fresh` (a new one, unwrapped): ENV_STATE_CLASSES, the run's
    own env class (a classic-control or toy-text env, whose state is its attributes; a MuJoCo env only through
    restore_mujoco_env, with the constructor arguments `fresh` has) and CHECKED_CALLABLES. Anything else is
    EnvStateError, raised before it is imported or called."""

    def __init__(self, data: bytes, fresh: gym.Env):
        super().__init__(io.BytesIO(data))
        self.fresh, self.env_class = fresh, type(fresh)  # a new env of the run's: what it is, and how it is built

    def find_class(self, module: str, name: str):
        if (module, name) in ENV_STATE_CLASSES:
            return super().find_class(module, name)
        if (module, name) in CHECKED_CALLABLES:
            return getattr(self, CHECKED_CALLABLES[module, name])
        if (module, name) == (self.env_class.__module__, self.env_class.__qualname__):
            if is_mujoco_env(self.fresh):
                return MujocoClass(self.env_class)
            if module.startswith(PICKLABLE_ENV_MODULES):
                return self.env_class
        raise EnvStateError(f"refused: its env state names {module}.{name}, which saved {self.fresh.spec.id} envs "
                            "are not made of; nothing in it was built")

    @staticmethod
    def bit_generator(bit_generator):
        if bit_generator is not np.random.PCG64:
            raise EnvStateError(f"refused: its env state builds a random generator from {bit_generator!r}, not PCG64")
        return np.random.PCG64()

    @staticmethod
    def generator(bit_generator):
        if not isinstance(bit_generator, np.random.PCG64):
            raise EnvStateError("refused: its env state builds a random generator from "
                                f"{type(bit_generator).__name__}, not PCG64")
        return np.random.Generator(bit_generator)

    def mujoco_env(self, env_class, args, kwargs, attributes, physics):
        import mujoco

        if not isinstance(env_class, MujocoClass):
            raise EnvStateError(f"refused: its env state rebuilds a MuJoCo env from {env_class!r}")
        if not (same_value(args, self.fresh._ezpickle_args) and same_value(kwargs, self.fresh._ezpickle_kwargs)):
            raise EnvStateError(f"refused: its env state builds {self.env_class.__name__} with arguments other than "
                                f"{self.fresh.spec.id}'s")
        types = {"spec": gym.envs.registration.EnvSpec, "_np_random": np.random.Generator,
                 "_np_random_seed": (int, type(None))}
        if not (isinstance(attributes, dict) and attributes.keys() == types.keys()
                and all(isinstance(attributes[key], kind) for key, kind in types.items())):
            raise EnvStateError("refused: its env state gives a MuJoCo env attributes other than its spec and "
                                "random generator")
        size = mujoco.mj_stateSize(self.fresh.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        if not (isinstance(physics, np.ndarray) and physics.dtype == np.float64 and physics.shape == (size,)):
            raise EnvStateError(f"refused: its env state's MuJoCo state is not {size} float64 numbers")
        return restore_mujoco_env(env_class.env_class, args, kwargs, attributes, physics)


def load_env_state(data: bytes, args, num_envs: int) -> list[gym.Env]:
    """The sub-envs that env_state() saved for a run of `args` (env_id, time_feature, pixels, max_episode_steps),
    checked to be `num_envs` envs wrapped as make_env wraps them; EnvStateError for anything else, a damaged pickle
    included."""
    fresh = make_env(args.env_id, args.time_feature, args.pixels, args.max_episode_steps)()
    wrappers = [type(env) for env in wrapper_chain(fresh)]
    fresh.close()
    try:
        sub_envs = EnvUnpickler(data, fresh.unwrapped).load()
    except EnvStateError:
        raise
    except Exception as error:  # a truncated or garbled pickle: EOF, unpickling, type and value errors
        raise EnvStateError(f"not a readable checkpoint (its env state: {first_line(error)})") from None
    if not (isinstance(sub_envs, list) and len(sub_envs) == num_envs and all(
            isinstance(env, gym.Env) and [type(layer) for layer in wrapper_chain(env)] == wrappers
            for env in sub_envs)):
        raise EnvStateError(f"not a readable checkpoint (its env state is not {num_envs} {args.env_id} envs as "
                            "make_env wraps them)")
    return sub_envs


def wrapper_chain(env: gym.Env) -> list[gym.Env]:
    """An env and the envs it wraps, outermost first."""
    chain = [env]
    while isinstance(chain[-1], gym.Wrapper):
        chain.append(chain[-1].env)
    return chain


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
