"""A run's envs in its checkpoint: pickled mid-episode where their state can be saved, and loaded back through an
allow-list that builds nothing but what a run's saved envs are made of (docs/runs.md, "What a checkpoint holds").
"""

from __future__ import annotations

import io
import pickle

import gymnasium as gym
import numpy as np
from gymnasium.vector import SyncVectorEnv

from envs import base_vector_env, make_env
from tasks import first_line, import_mujoco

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
    ("env_state", "restore_mujoco_env"): "mujoco_env",
    ("envs", "restore_mujoco_env"): "mujoco_env",  # its module in checkpoints written before env_state.py (aa15264)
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
