"""Bad inputs exit non-zero with one line naming the flag or file and what is allowed, and touch nothing on disk."""

import dataclasses
import json
import typing

import pytest
import torch

import ppo_clip
import runs
from conftest import TINY, python
from ppo_clip import Args


@pytest.fixture
def finished_run(tmp_path):
    run_dir = tmp_path / "finished"
    assert ppo_clip.main([*TINY, "--run-dir", str(run_dir)]) == 0
    return run_dir


@pytest.fixture(scope="module")
def finished_once(tmp_path_factory):
    """A finished run for the tests that must leave it as it is."""
    run_dir = tmp_path_factory.mktemp("bad_input") / "finished"
    assert ppo_clip.main([*TINY, "--run-dir", str(run_dir)]) == 0
    return run_dir


def snapshot(run_dir):
    return {path.name: path.read_bytes() for path in sorted(run_dir.iterdir())}


# Settings that hold a strategy's ε constant (CartPole's ε0 is 0.2), and the flags that the error names.
CONSTANT = [
    (["--clip-schedule", "zshape", "--clip-end", "0.2"], ["--clip-end 0.2 = --clip-init 0.2"]),
    (["--clip-schedule", "movavg", "--clip-lower", "0.2"], ["--clip-lower 0.2 >= --clip-upper 0.2"]),
    (["--clip-schedule", "linear", "--clip-end", "0.2"], ["--clip-end 0.2 >= --clip-init 0.2"]),
    (["--clip-schedule", "exponential", "--clip-alpha", "1"], ["--clip-alpha 1", "below 1"]),
    (["--clip-schedule", "exponential", "--clip-end", "0.3"], ["--clip-end 0.3 >= --clip-init 0.2"]),
]

BAD = [
    (["--env-id", "NoSuchEnv-v9"], ["--env-id", "CartPole-v1", "HopperBulletEnv-v0"]),
    (["--clip-schedule", "cosine"], ["--clip-schedule", "constant", "linear", "exponential", "zshape", "movavg"]),
    (["--clip-init", "0"], ["--clip-init", "> 0"]),
    (["--clip-init", "-0.2"], ["--clip-init", "> 0"]),
    (["--clip-schedule", "exponential", "--clip-alpha", "0"], ["--clip-alpha", "> 0"]),
    (["--clip-schedule", "exponential", "--clip-alpha", "1.5"], ["--clip-alpha", "<= 1"]),
    (["--clip-schedule", "movavg", "--clip-window", "0"], ["--clip-window", ">= 1"]),
    (["--clip-schedule", "movavg", "--clip-window", "2.5"], ["--clip-window", "integer"]),
    (["--clip-schedule", "movavg", "--clip-lower", "0.3", "--clip-upper", "0.2"], ["--clip-lower", "--clip-upper"]),
    (["--clip-schedule", "movavg", "--clip-lower", "0.3"], ["--clip-lower", "--clip-upper", "--clip-init"]),
    *((args, [*flags, "would be constant", "--clip-schedule constant"]) for args, flags in CONSTANT),
    (["--minibatch-size", "512"], ["--minibatch-size", "--num-envs", "--num-steps", "at most 256"]),
    (["--minibatch-size", "100"], ["--minibatch-size", "does not divide", "128"]),
    (["--num-envs", "0"], ["--num-envs", ">= 1"]),
    (["--gamma", "1.5"], ["--gamma", "<= 1"]),
    (["--net-arch", "64,x"], ["--net-arch", "64,64"]),
    (["--device", "tpu9"], ["--device", "cpu", "cuda"]),
    (["--activation", "gelu"], ["--activation", "tanh", "relu"]),
    (["--clip-feed", "mean"], ["--clip-feed", "last-minibatch", "last-epoch"]),
    (["--env-id", "CarRacing-v3", "--normalize"], ["--pixels", "--normalize", "--no-normalize"]),
    (["--max-episode-steps", "0"], ["--max-episode-steps", ">= 1"]),
    (["--torch-threads", "0"], ["--torch-threads", ">= 1"]),
    (["--eval-only", "--checkpoint", "x.pt", "--eval-episodes", "-1"], ["--eval-episodes", ">= 0"]),
]


@pytest.mark.parametrize("args, words", BAD, ids=[" ".join(args) for args, _ in BAD])
def test_bad_input_is_one_line_naming_the_flag(args, words, finished_once, cli):
    before = snapshot(finished_once)
    code, out, err = cli(*TINY, "--run-dir", finished_once, "--overwrite", *args)
    assert code != 0
    assert len(err.strip().splitlines()) == 1, err
    for word in words:
        assert word in err
    assert snapshot(finished_once) == before  # not even --overwrite removed anything


@pytest.mark.parametrize("args", [args for args, _ in CONSTANT], ids=[" ".join(args) for args, _ in CONSTANT])
def test_a_strategy_held_constant_writes_nothing(args, tmp_path, cli):
    code, _, err = cli(*TINY, "--run-dir", tmp_path / "run", *args)
    assert code == 2 and err.startswith(f"ppo_clip.py: error: --clip-schedule {args[1]} with ")
    assert not (tmp_path / "run").exists()


def outside(field) -> list:
    """Values just outside a field's declared range (and a fraction, for an int)."""
    meta, values = field.metadata, []
    if "low" in meta:
        values.append(meta["low"] if meta.get("low_open") else meta["low"] - 1)
    if "high" in meta:
        values.append(meta["high"] + 0.5)
    return values + ([2.5] if typing.get_type_hints(Args)[field.name] in (int, int | None) else [])


OUTSIDE = [(field.name, value) for field in dataclasses.fields(Args) for value in outside(field)]


@pytest.mark.parametrize("name, value", OUTSIDE, ids=[f"{name}={value}" for name, value in OUTSIDE])
def test_every_declared_range_is_checked_however_the_settings_are_made(name, value):
    # Built in code (as report.py and the tests do), from a resumed run's config, or from flags: Args checks it.
    flag = "--" + name.replace("_", "-")
    with pytest.raises(ValueError, match=f"^{flag} must be (an integer|[<>]=? )"):
        Args(**{name: value})
    with pytest.raises(ValueError, match=f"^{flag} must be "):
        Args(**{**dataclasses.asdict(Args()), name: value})


def test_the_ranges_the_strategies_need_are_declared_on_their_settings():
    assert {"clip_init", "clip_alpha", "clip_window", "clip_lower", "clip_end",
                                    "torch_threads", "eval_episodes"} <= {name for name, _ in OUTSIDE}


def test_a_finished_run_is_not_overwritten(finished_run, cli):
    before = snapshot(finished_run)
    code, _, err = cli(*TINY, "--run-dir", finished_run)
    assert code != 0
    assert "already holds a finished run" in err and "--resume" in err and "--overwrite" in err
    assert snapshot(finished_run) == before
    code, out, _ = cli("--resume", "--run-dir", finished_run, "--eval-episodes", "0")
    assert code == 0 and "nothing to resume" in out
    assert snapshot(finished_run) == before
    code, _, _ = cli(*TINY, "--run-dir", finished_run, "--overwrite", "--seed", "9")
    assert code == 0
    assert torch.load(finished_run / "checkpoint.pt", weights_only=True)["config"]["seed"] == 9


def test_resume_evaluates_a_finished_run_that_was_not(finished_run, cli):
    # Training finished, evaluation did not (interrupted, or --eval-episodes 0): --resume evaluates, and only that.
    before = snapshot(finished_run)
    code, out, _ = cli("--resume", "--run-dir", finished_run, "--eval-episodes", "3")
    assert code == 0 and "not evaluated" in out and "3 episodes" in out
    assert json.loads((finished_run / "eval.json").read_text())["episodes"] == 3
    after = snapshot(finished_run)
    assert {name: after[name] for name in before if not name.startswith("events")} == {
        name: data for name, data in before.items() if not name.startswith("events")}
    code, out, _ = cli("--resume", "--run-dir", finished_run)
    assert code == 0 and "nothing to resume" in out


def test_a_checkpoint_from_before_the_new_settings_resumes_as_it_ran(finished_run, cli):
    # Checkpoints written before --clip-feed and --truncation-bootstrap existed fed movavg the epoch mean.
    state = torch.load(finished_run / "checkpoint.pt", weights_only=True)
    for key in runs.LEGACY_SETTINGS:
        del state["config"][key]
    torch.save(state, finished_run / "checkpoint.pt")
    code, _, err = cli("--resume", "--run-dir", finished_run, "--clip-feed", "last-minibatch", "--eval-episodes", "0")
    assert code == 2 and "--clip-feed (saved: last-epoch)" in err


def test_a_checkpoint_whose_saved_settings_are_out_of_range(finished_run, cli):
    state = torch.load(finished_run / "checkpoint.pt", weights_only=True)
    state["finished"], state["config"]["clip_init"] = False, -0.2  # a hand-edited or damaged config
    torch.save(state, finished_run / "checkpoint.pt")
    before = snapshot(finished_run)
    code, _, err = cli("--resume", "--run-dir", finished_run)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "saved settings are invalid" in err and "--clip-init" in err and str(finished_run) in err
    assert snapshot(finished_run) == before


def test_a_checkpoint_whose_strategy_is_held_constant(finished_run, cli):
    # As the MuJoCo tasks at ε0 = 0.1 were, with zshape's ε_end of 0.1 before it became min(0.1, ε0/2).
    state = torch.load(finished_run / "checkpoint.pt", weights_only=True)
    state["finished"] = False
    state["config"].update(clip_schedule="zshape", clip_init=0.1, clip_end=0.1)
    torch.save(state, finished_run / "checkpoint.pt")
    before = snapshot(finished_run)
    code, _, err = cli("--resume", "--run-dir", finished_run)
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "saved settings are invalid: --clip-schedule zshape with --clip-end 0.1 = --clip-init 0.1" in err
    assert snapshot(finished_run) == before


@pytest.mark.parametrize("content", [b"", b"not a checkpoint at all", None])
def test_missing_or_corrupt_checkpoint(content, finished_run, tmp_path, cli):
    path = finished_run / "checkpoint.pt"
    if content is None:
        path.unlink()
        reason = "no checkpoint"
    else:
        path.write_bytes(content)
        reason = "not a readable checkpoint"
    before = snapshot(finished_run)
    for args in (["--resume", "--run-dir", finished_run], ["--eval-only", "--checkpoint", path]):
        code, _, err = cli(*args)
        assert code != 0
        assert len(err.strip().splitlines()) == 1 and reason in err and str(path) in err
        assert snapshot(finished_run) == before


def test_truncated_checkpoint(finished_run, cli):
    path = finished_run / "checkpoint.pt"
    path.write_bytes(path.read_bytes()[:5000])
    code, _, err = cli("--eval-only", "--checkpoint", path)
    assert code != 0 and "not a readable checkpoint" in err and len(err.strip().splitlines()) == 1


def test_a_foreign_torch_file_is_refused(tmp_path, cli):
    path = tmp_path / "weights.pt"
    torch.save({"weight": torch.zeros(3)}, path)
    code, _, err = cli("--eval-only", "--checkpoint", path)
    assert code != 0 and "not a checkpoint written by ppo_clip.py" in err


def test_resume_with_changed_settings_is_refused(tmp_path, cli):
    run_dir = tmp_path / "run"
    assert ppo_clip.main([*TINY, "--run-dir", str(run_dir)]) == 0
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    state["finished"] = False
    torch.save(state, run_dir / "checkpoint.pt")
    code, _, err = cli("--resume", "--run-dir", run_dir, "--learning-rate", "0.5")
    assert code != 0 and "--learning-rate" in err and "saved" in err


@pytest.mark.slow
def test_exit_code_from_the_shell(finished_run):
    result = python("--clip-schedule", "cosine", "--run-dir", finished_run)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert result.stderr.startswith("ppo_clip.py: error: argument --clip-schedule: invalid choice")
