"""The run machinery of ppo_clip.py: flags, validation, the run directory, checkpoints, resume, Ctrl-C, logs,
evaluation.

ppo_clip.py is the algorithm; this module is what turns it into a program that a cluster can stop and restart.
The imports go one way: ppo_clip.py imports this module, and this module imports nothing from it. It is handed
what it needs: the settings class (`Args`), the `train` function and the `make_agent` function.

    main(Args, train, make_agent)      python ppo_clip.py: parse, validate, prepare or resume the run, train, evaluate
    Run                                what train() calls: start (fresh or restored), log, checkpoint, finish
    run_status(run_dir)                finished / interrupted / started / absent (grid.py and report.py read it)
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections import deque
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

import configuration
import env_state
import envs
import schedules
import tasks
from configuration import UsageError, saved_settings

CHECKPOINT_FORMAT = "ppo_clip/1"
NO_BOOTSTRAP_SUFFIX = "__no-truncation-bootstrap"  # run directories of --no-truncation-bootstrap runs
ENVPOOL_SUFFIX = "__envpool"  # run directories of --env-backend envpool runs
# The ways of making a run that its key keeps apart, so that runs made differently never share a directory name or a
# table cell: each setting's value for the runs made the default way, and the suffix of the others' directories.
VARIANT_SETTINGS = {"truncation_bootstrap": (True, NO_BOOTSTRAP_SUFFIX), "env_backend": ("gymnasium", ENVPOOL_SUFFIX),
                    "settings": ("study", "__{}")}  # __cleanrl for --settings cleanrl
# Settings added after the first checkpoints were written, with the behaviour those runs had: a resumed old run
# keeps computing what it computed.
LEGACY_SETTINGS = {"clip_feed": "last-epoch", "truncation_bootstrap": True, "env_backend": "gymnasium",
                   "settings": "study"}
RUN_FILES = ("checkpoint.pt", "config.json", "episodes.csv", "updates.csv", "summary.json", "eval.json", "videos")
EPISODE_COLUMNS = ("global_step", "return", "length")
# One row per update, after its global step: each column's TensorBoard scalar, its ε and learning rate, then the
# means of ppo_update's statistics (empty where the update logs none: action_std for discrete actions).
UPDATE_TAGS = {"clip_range": "charts/clip_range", "learning_rate": "charts/learning_rate",
               **{name: "losses/" + name for name in ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac",
                                                      "ratio_deviation", "ratio_deviation_last_minibatch",
                                                      "explained_variance")}, "action_std": "policy/action_std"}
UPDATE_COLUMNS = ("global_step", *UPDATE_TAGS)



def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UsageError(f"--device {name!r} is not a torch device; use cpu, cuda, cuda:N or auto") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UsageError(f"--device {name}: CUDA is not available here; use cpu or auto")
    return device




# ==============================================================================================================
# Run directory and checkpoints
# ==============================================================================================================


def config_json(args) -> str:
    """config.json: every setting of the run, and the versions of the packages it ran with."""
    return json.dumps({**saved_settings(args), "versions": package_versions()}, indent=2)


def package_versions() -> dict:
    versions = {"python": platform.python_version()}
    for package in ("torch", "gymnasium", "numpy", "box2d", "pybullet", "pybullet-envs-gymnasium", "mujoco",
                    "tensorboard"):
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return versions


HERE = Path(__file__).resolve().parent
# What runs and benchmarks write into the tree (not code): a tree that differs from its commit only there is clean.
OUTPUTS = ("results", "benchmarks/measurements", "benchmarks/carracing_frames.png")


def git(*args: str) -> str:
    """git's output in this file's repository (or worktree), or "" where there is no git or no repository."""
    try:
        return subprocess.run(["git", *args], capture_output=True, text=True, cwd=HERE, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def source_revision() -> dict:
    """The commit of the code that runs, and whether tracked files other than OUTPUTS differ from it (None for both
    outside a git checkout)."""
    commit = git("rev-parse", "HEAD") or None
    changed = git("status", "--porcelain", "--untracked-files=no", "--", ".",
                  *(f":(exclude){path}" for path in OUTPUTS))
    return {"commit": commit, "dirty": None if commit is None else bool(changed)}


def cpu_model() -> str:
    """The processor's name from /proc/cpuinfo (Linux), else platform's."""
    cpuinfo = Path("/proc/cpuinfo")
    names = [line.split(":", 1)[1].strip() for line in (cpuinfo.read_text().splitlines() if cpuinfo.exists() else [])
             if line.startswith("model name")]
    return names[0] if names else platform.processor() or platform.machine() or "unknown"


def processor() -> dict:
    """The CPU, the instruction set torch dispatches its kernels for (machines of one model name can differ in it),
    and the core count: what session records and benchmark measurements say of the machine."""
    return {"cpu": cpu_model(), "cpu_capability": torch.backends.cpu.get_cpu_capability(), "cpu_count": os.cpu_count()}


def session_record(args, device: torch.device, global_step: int) -> dict:
    """How one session of a run (its start, or a resume) trained: the code (commit, and whether the tree was dirty),
    the machine (the CPU and the instruction set torch dispatches its kernels for: another CPU can take another kernel
    path, whose float32 results differ in the last digits) and the flags that change speed or numerics but not the
    run's settings. summary.json lists them, one per session, so a reader can check them (docs/runs.md)."""
    return {"from_step": global_step, "to_step": global_step, "train_seconds": 0.0, **source_revision(),
            **processor(), "torch_threads": torch.get_num_threads(), "compile": args.compile,
            "vector_env": args.vector_env, "device": str(device)}


def pack_bytes(data: bytes | None) -> torch.Tensor | None:
    """Bytes as a uint8 tensor, so that checkpoints load with torch.load(weights_only=True)."""
    return None if data is None else torch.frombuffer(bytearray(data), dtype=torch.uint8)


def save_checkpoint(state: dict, path: Path) -> None:
    """Write to a temporary file, then rename: a crash at any moment leaves the previous checkpoint or the new one."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, flag: str) -> dict:
    """A checkpoint written by ppo_clip.py, or UsageError naming the flag and the file."""
    if not path.is_file():
        raise UsageError(f"{flag} {path}: no checkpoint there")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types for a damaged file: zip, pickle, EOF, runtime errors
        raise UsageError(f"{flag} {path}: not a readable checkpoint ({tasks.first_line(error)})") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise UsageError(f"{flag} {path}: not a checkpoint written by ppo_clip.py (format {CHECKPOINT_FORMAT})")
    return state


def saved_config(state: dict, source: str) -> dict:
    """A checkpoint's settings, to make its run's envs from: a dict whose env id is one gymnasium has registered
    (tasks.saved_env_id), else UsageError naming `source`."""
    config = state.get("config")
    if not isinstance(config, dict):
        raise UsageError(f"{source}: not a readable checkpoint (it has no settings)")
    tasks.saved_env_id(config.get("env_id"), source)
    return config


def variant_suffix(settings: dict) -> str:
    """'' for a run made the default way, else the suffixes of the ways it was made otherwise (VARIANT_SETTINGS), from
    its settings (a config.json, or flags: a setting that is missing or None is the default)."""
    return "".join(suffix.format(settings[key]) for key, (default, suffix) in VARIANT_SETTINGS.items()
                   if settings.get(key) not in (None, default))


def default_run_dir(env_id: str, schedule: str, seed: int, variant: str = "") -> Path:
    """runs/ENV__SCHEDULE__SEED, then the run's variant_suffix."""
    return Path("runs") / f"{tasks.gymnasium_id(env_id)}__{schedule}__{seed}{variant}"


def run_files(run_dir: Path) -> list[str]:
    return [name for name in RUN_FILES if (run_dir / name).exists()] + [
        path.name for path in run_dir.glob("events.out.tfevents.*")]


def run_status(run_dir: Path) -> str:
    """'finished', 'interrupted' (a checkpoint to --resume from), 'started' (files but no readable checkpoint:
    stopped before its first checkpoint, or damaged) or 'absent'. Used by grid.py and report.py. A finished run
    copied without its checkpoint (results/) is known by its summary.json."""
    if (run_dir / "summary.json").exists() and not (run_dir / "checkpoint.pt").exists():
        return "finished"
    if (run_dir / "checkpoint.pt").exists():
        try:
            return "finished" if load_checkpoint(run_dir / "checkpoint.pt", "--run-dir")["finished"] else "interrupted"
        except UsageError:
            return "started"
    return "started" if run_files(run_dir) else "absent"


def prepare_run_dir(run_dir: Path, overwrite: bool) -> None:
    """Refuse a directory that holds a run, unless --overwrite, which removes that run's files (and only those)."""
    existing = run_files(run_dir)
    if existing and not overwrite:
        status = {"finished": "a finished run", "interrupted": "an interrupted run"}.get(run_status(run_dir), "a run")
        raise UsageError(f"--run-dir {run_dir} already holds {status}; pass --resume to continue it or --overwrite "
                         "to replace it")
    for name in existing:
        path = run_dir / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)


def open_csv(path: Path, columns: tuple[str, ...], global_step: int):
    """A CSV file whose first column is a global step, opened for appending, and the rows already in it.

    On resume the rows up to the checkpoint's step are kept and those written after it (by an iteration that the
    checkpoint does not contain) are dropped, so the file ends up as if the run had never stopped.
    """
    kept = []
    if global_step > 0 and path.exists():
        with open(path, newline="") as file:
            kept = [row for row in list(csv.reader(file))[1:] if int(row[0]) <= global_step]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as file:  # replaced in one step: a crash here cannot lose the history
        csv.writer(file).writerows([columns, *kept])
    os.replace(tmp, path)
    file = open(path, "a", newline="")
    return file, csv.writer(file), kept


class StopRequest:
    """Ctrl-C (or SIGTERM, as sent by Slurm) asks the loop to stop after this iteration and save a checkpoint.
    A second Ctrl-C stops at once, leaving the last checkpoint written, which is always complete."""

    def __init__(self):
        self.requested = False
        self.previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\nStopping after this iteration to save a checkpoint (Ctrl-C again to quit at once).", file=sys.stderr)

    def restore(self):
        for sig, handler in self.previous.items():
            signal.signal(sig, handler)


# ==============================================================================================================
# Run: what train() calls
# ==============================================================================================================


class Run:
    """One run directory while train() runs: its start (fresh or from a checkpoint), logs, checkpoints and end.

        with run.start(vec_env, agent, optimizer, schedule, device, total_steps) as (global_step, iteration, next_obs):
            ... run.log(...) ... run.checkpoint_if_due(...) ...
            return run.finish(...)
    """

    def __init__(self, args, run_dir: Path, checkpoint: dict | None = None, generator: torch.Generator | None = None):
        self.args, self.run_dir, self.checkpoint = args, run_dir, checkpoint
        self.generator = generator or torch.default_generator  # the run's torch random stream (a population's own)
        self.sub_envs = None  # the checkpoint's envs, saved mid-episode, to continue them (env_state.env_state)
        saved = checkpoint.get("env_state") if checkpoint is not None else None
        try:
            if saved is not None and not (isinstance(saved, torch.Tensor) and saved.dtype == torch.uint8):
                raise env_state.EnvStateError("not a readable checkpoint (its env state is not bytes)")
            if saved is not None:
                self.sub_envs = env_state.load_env_state(saved.numpy().tobytes(), args, args.num_envs)
        except env_state.EnvStateError as error:
            raise UsageError(f"--resume: checkpoint {run_dir / 'checkpoint.pt'}: {error}") from None

    def start(self, vec_env, agent, optimizer, schedule, device, total_steps: int) -> Run:
        """A new run resets the envs; a resumed one restores the weights, the optimizer, movavg's window, the RNG,
        the normalisation statistics and, where they could be saved, the envs mid-episode."""
        self.vec_env, self.agent, self.optimizer, self.schedule = vec_env, agent, optimizer, schedule
        self.device = device
        args, checkpoint = self.args, self.checkpoint
        self.global_step, self.iteration = 0, 0
        if checkpoint is None:
            obs, _ = vec_env.reset(seed=args.seed)
            self.next_obs = envs.obs_to_tensor(obs, device)
        else:
            agent.load_state_dict(checkpoint["agent"])
            optimizer.load_state_dict(checkpoint["optimizer"])
            schedule.load_state_dict(checkpoint["schedule"])
            self.generator.set_state(checkpoint["torch_rng"])
            if checkpoint["cuda_rng"] is not None and device.type == "cuda":
                torch.cuda.set_rng_state_all(checkpoint["cuda_rng"])
            self.global_step, self.iteration = checkpoint["global_step"], checkpoint["iteration"]
            if args.normalize:  # before any reset, so that the first observations see the saved statistics
                vec_env.load_state_dict(checkpoint["normalization"])
            if self.sub_envs is not None:  # the envs continue their episodes exactly where they were
                self.next_obs = checkpoint["next_obs"].to(device)
            else:  # the envs could not be saved: new episodes, seeded from the run's seed and the step
                obs, _ = vec_env.reset(seed=args.seed + self.global_step)  # (this also zeroes the discounted returns)
                self.next_obs = envs.obs_to_tensor(obs, device)

        self.writer = SummaryWriter(str(self.run_dir), purge_step=self.global_step + 1 if checkpoint else None)
        if checkpoint is None:
            self.writer.add_text("hyperparameters", "|setting|value|\n|-|-|\n" + "\n".join(
                f"|{key}|{value}|" for key, value in saved_settings(args).items()))
        self.episodes_file, self.episodes_csv, earlier = open_csv(self.run_dir / "episodes.csv", EPISODE_COLUMNS,
                                                                  self.global_step)
        self.updates_file, self.updates_csv, _ = open_csv(self.run_dir / "updates.csv", UPDATE_COLUMNS,
                                                          self.global_step)
        self.recent_returns = deque((float(row[1]) for row in earlier[-100:]), maxlen=100)
        self.train_seconds = checkpoint.get("train_seconds", 0.0) if checkpoint else 0.0
        self.progress = tqdm(total=total_steps, initial=self.global_step, unit="step", unit_scale=True,
                             dynamic_ncols=True, disable=not args.progress, desc=args.env_id)
        # The session record (git, /proc/cpuinfo) before the clock starts: train_seconds times training only.
        earlier_sessions = [] if checkpoint is None else checkpoint.get(  # older checkpoints: one, not recorded
            "sessions", [{"from_step": 0, "to_step": self.global_step, "recorded": False}])
        self.sessions = [*earlier_sessions, session_record(args, device, self.global_step)]
        if checkpoint is not None and self.sub_envs is None:  # Box2D, PyBullet, EnvPool: the episodes began anew
            self.sessions[-1]["new_episodes"] = True
        self.stop = StopRequest()
        self.start_time, self.start_step, self.last_save = time.time(), self.global_step, time.time()
        return self

    def __enter__(self):
        return self.global_step, self.iteration, self.next_obs

    def __exit__(self, *exc_info):
        self.stop.restore()
        self.progress.close()
        self.writer.close()
        self.episodes_file.close()
        self.updates_file.close()
        self.vec_env.close()

    @property
    def stop_requested(self) -> bool:
        return self.stop.requested

    def log(self, global_step: int, episodes: list, clip_range: float, learning_rate: float, stats: dict) -> None:
        """The iteration's finished episodes (episodes.csv, TensorBoard) and its update (updates.csv, TensorBoard)."""
        for step, ret, length in episodes:
            self.episodes_csv.writerow([step, ret, length])
            self.writer.add_scalar("charts/episodic_return", ret, step)
            self.writer.add_scalar("charts/episodic_length", length, step)
            self.recent_returns.append(ret)
        sps = int((global_step - self.start_step) / (time.time() - self.start_time))
        scalars = {"charts/clip_range": clip_range, "charts/learning_rate": learning_rate, "charts/SPS": sps, **stats}
        for tag, value in scalars.items():
            self.writer.add_scalar(tag, value, global_step)
        self.updates_csv.writerow([global_step, *(scalars.get(tag, "") for tag in UPDATE_TAGS.values())])
        self.episodes_file.flush()
        self.updates_file.flush()
        self.progress.update(global_step - self.progress.n)
        self.progress.set_postfix(clip_range=f"{clip_range:.3f}", refresh=False, mean_return=(
            f"{np.mean(self.recent_returns):.1f}" if self.recent_returns else "-"))

    def checkpoint_if_due(self, global_step: int, iteration: int, next_obs: torch.Tensor) -> None:
        """A checkpoint every --checkpoint-interval seconds (so that a crash loses at most that much)."""
        if time.time() - self.last_save >= self.args.checkpoint_interval:
            self.save(global_step, iteration, next_obs, finished=False)
            self.last_save = time.time()

    def save(self, global_step: int, iteration: int, next_obs: torch.Tensor, finished: bool) -> dict:
        self.sessions[-1].update(to_step=global_step, train_seconds=round(time.time() - self.start_time, 3))
        state = {
            "format": CHECKPOINT_FORMAT, "config": saved_settings(self.args), "finished": finished,
            "global_step": global_step, "iteration": iteration,
            "agent": self.agent.state_dict(), "optimizer": self.optimizer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "normalization": self.vec_env.state_dict() if self.args.normalize else None,
            "torch_rng": self.generator.get_state(), "next_obs": next_obs.cpu(),
            "cuda_rng": torch.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
            "env_state": pack_bytes(env_state.env_state(self.vec_env)),
            "train_seconds": self.train_seconds + time.time() - self.start_time,
            "sessions": self.sessions,
        }
        self.writer.flush()  # every event up to the checkpoint's step is on disk before the checkpoint says so
        save_checkpoint(state, self.run_dir / "checkpoint.pt")
        return state

    def finish(self, global_step: int, iteration: int, next_obs: torch.Tensor, finished: bool) -> dict:
        """The last checkpoint, and summary.json if training is done. Returns the checkpoint."""
        state = self.save(global_step, iteration, next_obs, finished)
        elapsed = time.time() - self.start_time
        args, rate = self.args, (global_step - self.start_step) / max(elapsed, 1e-9)
        print(f"{args.env_id} {args.clip_schedule} seed {args.seed}: step {global_step:,} of "
              f"{args.total_timesteps:,} in {elapsed:.0f} s ({rate:,.0f} steps/s); "
              f"mean return of the last {len(self.recent_returns)} episodes: "
              + (f"{np.mean(self.recent_returns):.1f}" if self.recent_returns else "none finished"))
        if finished:  # small, so that a copy of the run without its checkpoint still says that it finished
            summary = {"finished": True, "global_step": global_step, "iterations": iteration,
                       "train_seconds": round(state["train_seconds"], 3), "resumes": len(self.sessions) - 1,
                       "sessions": self.sessions}
            (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        else:
            print(f"Interrupted: checkpoint saved; continue with --resume --run-dir {self.run_dir}")
        return state


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 − Var(target − predicted) / Var(target): 1 is a perfect critic, 0 no better than a constant."""
    target_var = target.var().item()
    return float("nan") if target_var == 0 else 1.0 - (target - predicted).var().item() / target_var


def compiled(loss_function):
    """`loss_function` through torch.compile, for fixed minibatch shapes, with ε passed in as a 0-dim tensor: a new
    ε each update is then a new input to the same compiled code, not a recompilation (as a Python float would be)."""
    compiled_loss = torch.compile(loss_function, dynamic=False)

    def loss_with_tensor_clip_range(*args, clip_range, **kwargs):
        return compiled_loss(*args, clip_range=torch.tensor(clip_range, device=args[1].device), **kwargs)

    return loss_with_tensor_clip_range


# ==============================================================================================================
# Evaluation and the program
# ==============================================================================================================


def evaluate(state: dict, args_class, make_agent, episodes: int, device: torch.device,
             video_dir: Path | None = None) -> dict:
    """Raw returns of `episodes` episodes of a checkpoint's deterministic policy (the mode of π), on a fresh env.

    The observation statistics are the training run's, frozen: evaluation must not adapt them. The env is seeded
    apart from the training envs (seed + 1,000,000). With `video_dir`, each episode is recorded there as an MP4.
    `make_agent(args, observation_space, action_space, device)` builds the network that the weights go into.
    """
    args = args_class(**{**LEGACY_SETTINGS, **state["config"]})
    # gymnasium's env whatever the run trained on: the same task, policy and normalisation (and videos render)
    vec_env = envs.make_vec_env(args, 1, video_dir=video_dir, video_episodes=episodes, backend="gymnasium")
    if args.normalize:
        vec_env.load_statistics(state["normalization"])
        vec_env.training = False
    agent = make_agent(args, vec_env.single_observation_space, vec_env.single_action_space, device)
    agent.load_state_dict(state["agent"])
    obs, _ = vec_env.reset(seed=args.seed + 1_000_000)
    returns = []
    while len(returns) < episodes:
        with torch.no_grad():
            actions = agent(envs.obs_to_tensor(obs, device))[0].mode
        obs, _, _, _, infos = vec_env.step(envs.env_actions(actions, vec_env.single_action_space))
        returns += [ret for _, ret, _ in envs.finished_episodes(infos)]
    vec_env.close()
    result = {"global_step": state["global_step"], "episodes": len(returns), "mean_return": float(np.mean(returns)),
              "std_return": float(np.std(returns)), "returns": returns}
    print(f"evaluation of {args.env_id} at step {state['global_step']:,}: {len(returns)} episodes, "
          f"return {result['mean_return']:.1f} ± {result['std_return']:.1f}"
          + (f"; videos in {video_dir}" if video_dir else ""))
    return result


def write_evaluation(state: dict, run_dir: Path, options, args_class, make_agent, device: torch.device) -> int:
    """Evaluate a finished run's final checkpoint into eval.json and TensorBoard's eval/mean_return."""
    try:
        result = evaluate(state, args_class, make_agent, options.eval_episodes, device,
                          run_dir / "videos" if options.capture_video else None)
    except KeyboardInterrupt:
        print(f"\nEvaluation stopped; --resume --run-dir {run_dir} evaluates the finished run", file=sys.stderr)
        return 130
    (run_dir / "eval.json").write_text(json.dumps(result, indent=2))
    with SummaryWriter(str(run_dir)) as writer:
        writer.add_scalar("eval/mean_return", result["mean_return"], state["global_step"])
    return 0


def evaluate_checkpoint(options: argparse.Namespace, args_class, make_agent, device: torch.device) -> int:
    """--eval-only --checkpoint PATH: evaluate a checkpoint, writing nothing but its videos if asked."""
    if options.checkpoint is None:
        raise UsageError("--eval-only needs --checkpoint PATH")
    state = load_checkpoint(options.checkpoint, "--checkpoint")
    saved_config(state, f"--checkpoint {options.checkpoint}")
    video_dir = options.checkpoint.parent / "videos" if options.capture_video else None
    evaluate(state, args_class, make_agent, max(options.eval_episodes, 1), device, video_dir)
    return 0


def resumed_args(args_class, options: argparse.Namespace, run_dir: Path, checkpoint: dict):
    """The settings a run resumes with: those saved in its checkpoint, which flags may repeat but not change (a
    UsageError names each that differs), with the given flags of how to run."""
    saved = saved_config(checkpoint, f"--resume: checkpoint {run_dir / 'checkpoint.pt'}")
    config = checkpoint["config"] = {**LEGACY_SETTINGS, **saved}
    given = configuration.given_settings(args_class, options)
    if changed := [key for key, value in given.items() if value != config[key]]:
        flags = ", ".join(f"{tasks.flag(key)} (saved: {config[key]})" for key in changed)
        raise UsageError(f"--resume continues a run with its saved settings; these differ: {flags}")
    if checkpoint["finished"]:
        return None
    try:
        args = args_class(**config, **configuration.running_options(args_class, options))
        # A run whose saved settings hold ε constant (zshape's or movavg's 0.1 at ε0 = 0.1, their default before it
        # became FLOOR) is refused here, in one line, not by train()'s traceback.
        schedules.make_clip_schedule(args)
    except ValueError as error:
        raise UsageError(f"--resume {run_dir}: the checkpoint's saved settings are invalid: {error}") from None
    return args


def main(args_class, train, make_agent, argv: list[str] | None = None) -> int:
    """python ppo_clip.py: parse and validate the flags, prepare (or resume) the run directory, train, evaluate.

    `train(args, run)` trains with the settings `args` (an `args_class`) and the Run `run`; it returns the final
    checkpoint. Exit codes: 0 done, 2 a bad input (one line on stderr, nothing written), 130 interrupted.
    """
    try:
        options = configuration.build_parser(args_class).parse_args(argv)
        configuration.RunOptions(**configuration.running_options(args_class, options))  # how to run, in range
        if options.progress is None:
            options.progress = sys.stderr.isatty()
        if options.checkpoint is not None and not options.eval_only:
            raise UsageError("--checkpoint is read by --eval-only; to continue a run use --resume --run-dir DIR")
        device = resolve_device(options.device)
        if options.eval_only:
            return evaluate_checkpoint(options, args_class, make_agent, device)
        checkpoint = None
        if options.resume:
            if options.overwrite:
                raise UsageError("--resume and --overwrite exclude each other")
            run_dir = options.run_dir or default_run_dir(options.env_id or args_class.env_id,
                                                         options.clip_schedule or args_class.clip_schedule,
                                                         args_class.seed if options.seed is None else options.seed,
                                                         variant_suffix(vars(options)))
            checkpoint = load_checkpoint(run_dir / "checkpoint.pt", "--resume: checkpoint")
            args = resumed_args(args_class, options, run_dir, checkpoint)
            if args is None:  # finished: evaluated if it was not, else nothing to do
                if options.eval_episodes > 0 and not (run_dir / "eval.json").exists():
                    print(f"{run_dir}: the run is finished but was not evaluated; evaluating it")
                    return write_evaluation(checkpoint, run_dir, options, args_class, make_agent, device)
                print(f"{run_dir}: the run is finished; nothing to resume")
                return 0
        else:
            args = configuration.resolve_args(args_class, options)
            run_dir = options.run_dir or default_run_dir(args.env_id, args.clip_schedule, args.seed,
                                                         variant_suffix(saved_settings(args)))
            prepare_run_dir(run_dir, options.overwrite)
            (run_dir / "config.json").write_text(config_json(args))
        run = Run(args, run_dir, checkpoint)  # a resumed run's envs, restored (and checked) before anything runs
    except (UsageError, ValueError, tasks.MissingPackage) as error:  # ValueError: a flag of how to run out of range
        print(f"ppo_clip.py: error: {error}", file=sys.stderr)
        return 2

    print(f"{run_dir}: the settings that differ from Args' defaults (docs/method.md, \"Changing a setting\"):",
          *configuration.settings_lines(args, None if options.resume else options), sep="\n")
    try:
        state = train(args, run)
    except KeyboardInterrupt:
        print(f"\nStopped at once; the last checkpoint in {run_dir} is intact: continue with --resume", file=sys.stderr)
        return 130
    if not state["finished"]:
        return 130
    return write_evaluation(state, run_dir, options, args_class, make_agent, device) if options.eval_episodes > 0 else 0
