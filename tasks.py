"""The tasks: the study's per-task settings (docs/method.md), the task groups, the article's ids, and what makes a
task's env available (PyBullet's registration, MuJoCo's import), with the table that ppo_clip.py --help prints.

config.py resolves a run's settings from these; envs.py builds the envs.
"""

from __future__ import annotations

import copy
import os

import gymnasium as gym
import numpy as np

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
