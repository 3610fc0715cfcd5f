"""A run's settings: the fields of ppo_clip.Args and their flags, and the one order in which a run's settings are
resolved (docs/method.md, "Changing a setting"):

    Args' defaults  <  the task's settings (the study's, or the named ones of --settings)  <  the command line

`resolve_args` gives a new run its settings, checked; `setting_sources` says where each one that differs from Args
came from, which a run prints first. grid.py and population.py resolve their runs here too.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import typing
from pathlib import Path

import gymnasium as gym

import envs
import schedules
import tasks

RUNNING_GROUP = "run directory, evaluation, hardware"  # the fields of Args that say how to run, not what


class UsageError(Exception):
    """A bad input: reported as one line naming the flag or file, before anything on disk is touched."""


def setting(group: str, default, help, **parse):
    """A field of ppo_clip.Args, typed by its annotation (its flag parses X | None as X, Literal[...] as one of its
    values, bool as --flag/--no-flag, list[int] as 64,64). `help`: the --help line, or a function that gives it when
    --help is built. `parse`: what the type cannot say: low, high, low_open (the range, which every instance checks:
    RunOptions.__post_init__), choices (a registry that grows at run time), parser (values that no type describes),
    action="store_true" (no --no- flag)."""
    metadata = {"group": group, "help": help, **parse}
    if isinstance(default, list):  # each instance gets its own list
        return dataclasses.field(default_factory=lambda: list(default), metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


@functools.cache
def field_types(args_class) -> dict:
    """Each field's type, from its annotation, with X | None as X."""
    kinds = typing.get_type_hints(args_class)
    for name, kind in kinds.items():
        if type(None) in typing.get_args(kind):
            (kinds[name],) = (arg for arg in typing.get_args(kind) if arg is not type(None))
    return kinds


@dataclasses.dataclass
class RunOptions:
    """The flags that say how to run, not what: ppo_clip.Args inherits them; they are not saved with the run."""

    run_dir: Path | None = setting(RUNNING_GROUP, None, "where the run is written (default: runs/ENV__SCHEDULE__SEED)")
    resume: bool = setting(RUNNING_GROUP, False, "continue the interrupted run in --run-dir", action="store_true")
    overwrite: bool = setting(RUNNING_GROUP, False, "replace a run already in --run-dir", action="store_true")
    checkpoint_interval: float = setting(RUNNING_GROUP, 300.0, "seconds between checkpoints; 0 writes one every "
                                         "iteration", low=0)
    eval_episodes: int = setting(RUNNING_GROUP, 10, "episodes of the deterministic policy after training; 0 skips "
                                 "it", low=0)
    capture_video: bool = setting(RUNNING_GROUP, False, "record the evaluation episodes as MP4 files in "
                                  "RUN_DIR/videos (works headless)", action="store_true")
    checkpoint: Path | None = setting(RUNNING_GROUP, None, "with --eval-only: the checkpoint to evaluate")
    eval_only: bool = setting(RUNNING_GROUP, False, "evaluate --checkpoint and exit, without training",
                              action="store_true")
    device: str = setting(RUNNING_GROUP, "cpu", "torch device: cpu, cuda, cuda:N or auto (cpu is the fastest for "
                          "these small networks)")
    torch_threads: int = setting(RUNNING_GROUP, 1, "torch CPU threads", low=1)
    vector_env: typing.Literal["sync", "async"] = setting(RUNNING_GROUP, "sync", "step the envs in this process or one "
                                                   "process each")
    compile: bool = setting(RUNNING_GROUP, False, "torch.compile the minibatch loss and its backward pass: faster "
                            "gradient steps for the 64x64 MLP tasks, after a compilation that pays off on long runs "
                            "(benchmarks/README.md)", action="store_true")
    progress: bool | None = setting(RUNNING_GROUP, None, "show a progress bar (default: when stderr is a terminal)")

    def __post_init__(self):
        """Each field in its declared range, and whole where it is an int, however the settings were made (flags, a
        resumed run's config, code): ValueError naming the flag."""
        for field in (field for field in dataclasses.fields(self) if getattr(self, field.name) is not None):
            value, meta, name = getattr(self, field.name), field.metadata, tasks.flag(field.name)
            if field_types(type(self))[field.name] is int and value != int(value):
                raise ValueError(f"{name} must be an integer, got {value}")
            low, high, low_open = meta.get("low"), meta.get("high"), meta.get("low_open", False)
            if low is not None and (value < low or (low_open and value == low)):
                raise ValueError(f"{name} must be {'>' if low_open else '>='} {low}, got {value}")
            if high is not None and value > high:
                raise ValueError(f"{name} must be <= {high}, got {value}")


# ==============================================================================================================
# Flags: argparse built from the fields of Args
# ==============================================================================================================


class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def number(kind):
    """An argparse type for an int or a float (ints accept 1e6 and 100_000); RunOptions checks the range."""

    def parse(text):
        try:
            value = float(text.replace("_", ""))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if kind is int and value != int(value):
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
        return kind(value)

    return parse


def layer_sizes(text):
    """'64,64' → [64, 64]; 'none' → [] (the heads read the features directly, as for the CNN)."""
    if text.strip().lower() in ("", "none"):
        return []
    try:
        sizes = [int(size) for size in text.split(",")]
    except ValueError:
        sizes = [0]
    if min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected comma-separated positive layer sizes such as 64,64, or none; "
                                         f"got {text!r}")
    return sizes


def sde_sample_freq(text):
    value = number(int)(text)
    if value == 0 or value < -1:
        raise argparse.ArgumentTypeError(f"must be -1 (once per rollout) or >= 1, got {text!r}")
    return value


PARSERS = {int: number(int), float: number(float), list: layer_sizes, Path: Path, str: str}


def run_fields(args_class) -> list[str]:
    """The fields that define a run: they go into config.json, and a resumed run keeps them."""
    return [f.name for f in dataclasses.fields(args_class) if f.metadata["group"] != RUNNING_GROUP]


def build_parser(args_class) -> Parser:
    """One flag per field of `args_class` (--num-envs for num_envs), of its annotation's type, with its help line.

    The flags of the run's settings default to None, which `resolve_args` reads as "the task's study setting, else
    the field's default"; the flags of how to run it default to the field's default.
    """
    task_keys = {key for settings in tasks.STUDY_SETTINGS.values() for key in settings}
    defaults = dataclasses.asdict(args_class())
    parser = Parser(
        prog="ppo_clip.py",
        description="PPO-Clip with a time-dependent clipping range. Flags marked 'the study's value' default to the "
        "task's settings in the study (envs.py, docs/method.md), listed below.",
        epilog=tasks.settings_help(defaults), formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    groups = {}
    # The run's settings in the order Args declares them, then how to run it (the inherited RunOptions).
    for field in sorted(dataclasses.fields(args_class), key=lambda field: field.metadata["group"] == RUNNING_GROUP):
        meta, kind, default = field.metadata, field_types(args_class)[field.name], defaults[field.name]
        group = groups.get(meta["group"]) or groups.setdefault(meta["group"], parser.add_argument_group(meta["group"]))
        shown = tasks.shown(default)
        note = (f"(default: the study's value for --env-id; otherwise {shown})" if field.name in task_keys
                else "" if default is None or meta.get("action") == "store_true" else f"(default: {shown})")
        help_line = meta["help"]() if callable(meta["help"]) else meta["help"]
        kwargs = {"help": f"{help_line} {note}".strip().replace("%", "%%")}
        if kind is bool:
            kwargs["action"] = meta.get("action", argparse.BooleanOptionalAction)
        else:
            literal = typing.get_args(kind) if typing.get_origin(kind) is typing.Literal else None
            kwargs.update(type=str if literal else meta.get("parser") or PARSERS[typing.get_origin(kind) or kind],
                          choices=literal or meta.get("choices"))
        if meta["group"] == RUNNING_GROUP:
            kwargs["default"] = default
        group.add_argument(tasks.flag(field.name), dest=field.name, **kwargs)
    return parser


# ==============================================================================================================
# Validation
# ==============================================================================================================


def running_options(args_class, options: argparse.Namespace) -> dict:
    """The flags of how to run (RunOptions), as parsed."""
    settings = set(run_fields(args_class))
    return {key: value for key, value in vars(options).items() if key not in settings}


def given_settings(args_class, options: argparse.Namespace) -> dict:
    """The run settings given on the command line, with an article's task id mapped."""
    given = {key: getattr(options, key) for key in run_fields(args_class) if getattr(options, key) is not None}
    if "env_id" in given:
        given["env_id"] = tasks.gymnasium_id(given["env_id"])
    return given


def run_settings(args_class, env_id: str, given: dict):
    """The settings of a run of `env_id` (a registered gymnasium id): `given` (fields) over the task's study settings
    over the field defaults, with the values that its strategy resolved from them (for config.json). ValueError naming
    the flags: a setting out of range, or settings that make_clip_schedule refuses. grid.py checks its runs here."""
    args = args_class(**{**tasks.task_settings(env_id, given.get("settings", "study")), **given, "env_id": env_id})
    envs.check_backend(args)
    schedule = schedules.make_clip_schedule(args)
    args.clip_end = getattr(schedule, "clip_end", args.clip_end)
    args.clip_lower = getattr(schedule, "lower", args.clip_lower)
    args.clip_upper = getattr(schedule, "upper", args.clip_upper)
    return args


def resolve_args(args_class, options: argparse.Namespace):
    """The run's settings: given flags over the task's study settings over the field defaults, validated."""
    given = given_settings(args_class, options)
    try:
        env_id = tasks.resolve_env_id(given.get("env_id", args_class.env_id))
        args = run_settings(args_class, env_id, {**given, **running_options(args_class, options)})
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.pixels and args.normalize:
        raise UsageError("--pixels with --normalize: the frames stay uint8 for the CNN, which scales them by 1/255; "
                         "normalised observations would not fit; pass --no-normalize")
    batch_size = args.num_envs * args.num_steps
    if args.minibatch_size > batch_size:
        raise UsageError(f"--minibatch-size {args.minibatch_size} is larger than the batch --num-envs × "
                         f"--num-steps = {batch_size}; it must be at most {batch_size}")
    if batch_size % args.minibatch_size:
        raise UsageError(f"--minibatch-size {args.minibatch_size} does not divide the batch --num-envs × "
                         f"--num-steps = {batch_size}; divisors near it: "
                         f"{', '.join(map(str, nearby_divisors(batch_size, args.minibatch_size)))}")
    probe = gym.make(env_id)
    try:
        tasks.check_spaces(probe.observation_space, probe.action_space, env_id, args.pixels)
    except ValueError as error:
        raise UsageError(str(error)) from None
    finally:
        probe.close()
    if args.use_sde and not isinstance(probe.action_space, gym.spaces.Box):
        raise UsageError(f"--use-sde needs continuous (Box) actions; --env-id {env_id} has {probe.action_space}; "
                         "pass --no-use-sde")
    return args


def resolve_flags(args_class, argv: list[str]):
    """resolve_args of a command line given as its words, as `python ppo_clip.py ARGV` would resolve it."""
    return resolve_args(args_class, build_parser(args_class).parse_args(argv))


def setting_sources(args, options: argparse.Namespace | None = None) -> dict[str, tuple[object, str]]:
    """Each setting of `args` whose value differs from its Args default, with where it came from: its flag on the
    command line (`options`), the task's settings (the study's, or those --settings names), or the strategy, which
    resolves the defaults it leaves open (clip_end, clip_lower, clip_upper). Without `options`: a resumed run's,
    saved in its checkpoint."""
    defaults = dataclasses.asdict(type(args)())
    given = given_settings(type(args), options) if options is not None else {}
    task = tasks.task_settings(args.env_id, args.settings)
    named = f"{args.env_id}'s study setting" if args.settings == "study" else f"--settings {args.settings}"
    sources = {}
    for key in run_fields(type(args)):
        value = getattr(args, key)
        if value == defaults[key]:
            continue
        if options is None:
            sources[key] = (value, "saved with the run")
        elif key in given:
            sources[key] = (value, f"{tasks.flag(key)}")
        elif key in task:
            sources[key] = (value, f"{named}; {tasks.flag(key)} overrides")
        else:
            sources[key] = (value, f"{args.clip_schedule}'s default; {tasks.flag(key)} overrides")
    return sources


def settings_lines(args, options: argparse.Namespace | None = None) -> list[str]:
    """What a run prints first: each setting that differs from Args, with its source (setting_sources)."""
    sources = setting_sources(args, options)
    return [f"  {key} {tasks.shown(value)} ({source})" for key, (value, source) in sources.items()]


def nearby_divisors(n: int, near: int) -> list[int]:
    divisors = [d for d in range(1, n + 1) if n % d == 0]
    return sorted(sorted(divisors, key=lambda d: abs(d - near))[:3])


def saved_settings(args) -> dict:
    """What config.json and checkpoints hold: the fields that define the run."""
    return {key: getattr(args, key) for key in run_fields(type(args))}
