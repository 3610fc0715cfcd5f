"""The command line: the study's settings, what a run writes, bad inputs, TensorBoard, determinism, evaluation."""

import csv
import dataclasses
import json
import re
import subprocess
import typing

import pytest
import torch

import configuration
import ppo_clip
import runs
import schedules
import tasks
from conftest import TINY, events, python, read_episodes, resolve

TAGS = [
    "charts/episodic_return", "charts/episodic_length", "charts/clip_range", "charts/learning_rate", "charts/SPS",
    "losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl", "losses/clipfrac",
    "losses/ratio_deviation", "losses/ratio_deviation_last_minibatch", "losses/explained_variance",
]


@pytest.mark.parametrize(
    "env_id, expected",
    [
        ("CartPole-v1", dict(total_timesteps=100_000, num_envs=8, num_steps=32, minibatch_size=256, update_epochs=20,
                             gamma=0.98, gae_lambda=0.8, learning_rate=1e-3, lr_schedule="linear", clip_init=0.2)),
        ("Pendulum-v0", dict(env_id="Pendulum-v1", total_timesteps=2_000_000, num_envs=8, num_steps=2048,
                             minibatch_size=64, update_epochs=10, gamma=0.99, gae_lambda=0.95, learning_rate=3e-4)),
        ("Acrobot-v1", dict(total_timesteps=200_000, num_envs=16, num_steps=256, update_epochs=4, gae_lambda=0.94,
                            normalize=True)),
        ("LunarLanderContinuous-v3", dict(num_envs=16, num_steps=1024, gamma=0.999, gae_lambda=0.98, ent_coef=0.01)),
        ("BipedalWalker-v3", dict(num_steps=2048, learning_rate=2.5e-4, normalize=True, ent_coef=0.001)),
        ("HopperBulletEnv-v0", dict(total_timesteps=1_000_000, num_envs=16, num_steps=512, minibatch_size=128,
                                    update_epochs=20, gae_lambda=0.92, learning_rate=3e-5, time_feature=True,
                                    normalize=True, net_arch=[256, 256], activation="relu", ortho_init=False,
                                    log_std_init=-2.0, clip_init=0.4)),
        ("Walker2DBulletEnv-v0", dict(total_timesteps=2_000_000, gae_lambda=0.92, clip_init=0.4, time_feature=True)),
        ("HalfCheetahBulletEnv-v0", dict(total_timesteps=2_000_000, gae_lambda=0.9, net_arch=[256, 256])),
    ],
)
def test_study_settings_are_the_defaults(env_id, expected):
    config = resolve("--env-id", env_id)
    expected = {"env_id": env_id, **expected}
    assert {key: config[key] for key in expected} == expected
    assert config["vf_coef"] == 0.5 and config["max_grad_norm"] == 0.5


def test_each_setting_has_its_own_flag():
    args = ["--env-id", "HopperBulletEnv-v0", "--total-timesteps", "5e4", "--num-envs", "2", "--num-steps", "64",
            "--minibatch-size", "32", "--update-epochs", "3", "--learning-rate", "1e-3", "--lr-schedule", "linear",
            "--gamma", "0.9", "--gae-lambda", "0.5", "--ent-coef", "0.1", "--vf-coef", "1", "--max-grad-norm", "2",
            "--clip-init", "0.3", "--clip-schedule", "zshape", "--clip-end", "0.05", "--net-arch", "32",
            "--activation", "tanh", "--ortho-init", "--log-std-init", "0", "--no-normalize", "--no-time-feature",
            "--seed", "7"]
    config = resolve(*args)
    assert config == {**config, "total_timesteps": 50_000, "num_envs": 2, "num_steps": 64, "minibatch_size": 32,
                      "update_epochs": 3, "learning_rate": 1e-3, "lr_schedule": "linear", "gamma": 0.9,
                      "gae_lambda": 0.5, "ent_coef": 0.1, "vf_coef": 1.0, "max_grad_norm": 2.0, "clip_init": 0.3,
                      "clip_schedule": "zshape", "clip_end": 0.05, "net_arch": [32], "activation": "tanh",
                      "ortho_init": True, "log_std_init": 0.0, "normalize": False, "time_feature": False, "seed": 7}


def as_text(value) -> str:
    """A value as its flag takes it: layer sizes as 64,64, or none."""
    return (",".join(map(str, value)) or "none") if isinstance(value, list) else str(value)


def as_flag(name, value=None):
    """The flag of field `name` (and, with a value, the flag that sets it), written out here as the README says."""
    flag = "--" + name.replace("_", "-")
    if isinstance(value, bool):
        return flag if value else "--no-" + flag[2:]
    return flag if value is None else f"{flag} {as_text(value)}"


def test_help_documents_every_setting_as_declared(monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")  # --help's lines unwrapped, as argparse wraps them at hyphens too
    parser = configuration.build_parser(ppo_clip.Args)
    actions = {action.dest: action for action in parser._actions}
    unlisted, text = dict(actions), parser.format_help()
    defaults, study_keys = ppo_clip.Args(), {key for task in tasks.STUDY_SETTINGS.values() for key in task}
    types = typing.get_type_hints(ppo_clip.Args)
    for field in dataclasses.fields(ppo_clip.Args):
        action, default, kind = unlisted.pop(field.name), getattr(defaults, field.name), types[field.name]
        declared = field.metadata["help"]() if callable(field.metadata["help"]) else field.metadata["help"]
        shown = action.help.replace("%%", "%")  # as --help prints it
        assert action.option_strings[0] == as_flag(field.name) and shown.startswith(declared), field.name
        assert f"{', '.join(action.option_strings)} {action.metavar or ''}".strip() in text, field.name
        assert shown in text, field.name
        if field.name in study_keys:
            assert shown.endswith(f"(default: the study's value for --env-id; otherwise {as_text(default)})")
        elif default is not None and field.metadata.get("action") != "store_true":
            assert shown.endswith(f"(default: {as_text(default)})"), field.name
        if kind is bool:
            assert action.option_strings[1:] == ([] if field.metadata.get("action") else [as_flag(field.name, False)])
        elif default is not None:  # the flag parses its default's text back into the default, of the runtime type
            parsed = getattr(parser.parse_args([as_flag(field.name), as_text(default)]), field.name)
            assert parsed == default and type(parsed) is type(default), field.name
        if typing.get_origin(kind) is typing.Literal:
            assert tuple(action.choices) == typing.get_args(kind), field.name
    assert actions["clip_schedule"].choices is schedules.SCHEDULES  # the registry, as it is when the flags are parsed
    assert set(unlisted) == {"help"}  # no flag without a field


def test_the_tasks_settings_are_of_their_fields_types():
    # The annotations are the runtime types: a task's net_arch is a list, as config.json gives it back.
    types = configuration.field_types(ppo_clip.Args)
    for env_id, settings in tasks.STUDY_SETTINGS.items():
        for key, value in settings.items():
            kind = types[key]
            if typing.get_origin(kind) is typing.Literal:
                assert value in typing.get_args(kind), (env_id, key)
            elif kind == list[int]:
                assert type(value) is list and all(type(size) is int for size in value), (env_id, key)
            else:
                assert type(value) is kind, (env_id, key)
        assert json.loads(json.dumps(configuration.saved_settings(ppo_clip.Args(**settings)))) == {
            **configuration.saved_settings(ppo_clip.Args()), **settings}, env_id


def test_help_lists_every_task_with_its_settings():
    epilog = configuration.build_parser(ppo_clip.Args).epilog
    defaults = dataclasses.asdict(ppo_clip.Args())
    for env_id in tasks.study_tasks(extensions=True):
        settings = {**defaults, **tasks.STUDY_SETTINGS[env_id]}
        [row] = [line.split() for line in epilog.splitlines() if line.startswith(f"    {env_id} ")]
        assert row == [env_id, *(f"{settings[key]:g}" if isinstance(settings[key], (int, float)) else settings[key]
                                 for key in tasks.TABLE_COLUMNS)]
        others = [as_flag(key, value) for key, value in tasks.STUDY_SETTINGS[env_id].items()
                  if key not in tasks.TABLE_COLUMNS and value != defaults[key]]
        entry = re.search(rf"^  {re.escape(env_id)}:(.*(?:\n     .*)*)", epilog, re.MULTILINE)
        assert (" ".join(entry[1].split()) if entry else "") == " ".join(others), env_id
    assert "Hopper-v5: --normalize --ent-coef 0.00229519 --vf-coef 0.835671 --max-grad-norm 0.7" in epilog


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny") / "run"
    assert ppo_clip.main([*TINY, "--run-dir", str(run_dir), "--eval-episodes", "3"]) == 0
    return run_dir


def test_run_directory_contents(tiny_run):
    assert sorted(p.name for p in tiny_run.iterdir() if not p.name.startswith("events")) == [
        "checkpoint.pt", "config.json", "episodes.csv", "eval.json", "summary.json", "updates.csv"]
    config = json.loads((tiny_run / "config.json").read_text())
    for key in configuration.run_fields(ppo_clip.Args):
        assert key in config
    assert config["versions"]["torch"] == torch.__version__
    assert config["versions"]["gymnasium"] == "1.4.0"

    episodes = read_episodes(tiny_run)
    assert episodes and list(episodes[0]) == ["global_step", "return", "length"]
    steps = [int(row["global_step"]) for row in episodes]
    assert steps == sorted(steps) and steps[-1] <= 1024
    assert all(float(row["return"]) == float(row["length"]) for row in episodes)  # CartPole's raw return: +1 a step

    state = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["global_step"] == 1024 and state["iteration"] == 4
    for key in ("agent", "optimizer", "schedule", "normalization", "torch_rng", "env_state", "config"):
        assert key in state
    assert not (tiny_run / "checkpoint.pt.tmp").exists()
    evaluation = json.loads((tiny_run / "eval.json").read_text())
    assert evaluation["episodes"] == 3 and len(evaluation["returns"]) == 3
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["finished"] and summary["global_step"] == 1024 and summary["iterations"] == 4
    assert 0 < summary["train_seconds"] < 300
    assert runs.run_status(tiny_run) == "finished"


def test_summary_records_how_the_run_was_made(tiny_run):
    summary = json.loads((tiny_run / "summary.json").read_text())
    assert summary["resumes"] == 0
    [session] = summary["sessions"]
    assert session["from_step"] == 0 and session["to_step"] == 1024
    assert session["compile"] is False and session["vector_env"] == "sync" and session["device"] == "cpu"
    assert session["torch_threads"] == 1 and session["cpu_count"] >= 1
    assert session["cpu"] == runs.cpu_model() and session["cpu"] not in ("", "unknown")
    assert session["cpu_capability"] == torch.backends.cpu.get_cpu_capability() and session["cpu_capability"]
    assert 0 < session["train_seconds"] <= summary["train_seconds"]
    head = runs.git("rev-parse", "HEAD")  # the tests run from a checkout (CI's clone): the run names its commit
    assert re.fullmatch("[0-9a-f]{40}", session["commit"]) and session["commit"] == head
    assert session["dirty"] is bool(runs.git("status", "--porcelain", "--untracked-files=no", "--", ".",
                                             *(f":(exclude){path}" for path in runs.OUTPUTS)))


def test_source_revision_sees_a_dirty_tree_and_no_repository(tmp_path, monkeypatch):
    repository = tmp_path / "repository"
    (repository / "results").mkdir(parents=True)
    (repository / "results" / "run.csv").write_text("1\n")
    (repository / "code.py").write_text("x = 1\n")
    for command in (["init", "-q"], ["add", "."], ["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c"]):
        call = ["git", "-C", str(repository), *command]
        assert subprocess.run(call, capture_output=True).returncode == 0
    monkeypatch.setattr(runs, "HERE", repository)
    clean = runs.source_revision()
    assert clean["dirty"] is False and clean["commit"] == runs.git("rev-parse", "HEAD")
    (repository / "results" / "run.csv").write_text("2\n")  # an output changed: still clean
    assert runs.source_revision()["dirty"] is False
    (repository / "code.py").write_text("x = 2\n")
    assert runs.source_revision() == {"commit": clean["commit"], "dirty": True}
    monkeypatch.setattr(runs, "HERE", tmp_path)  # not a repository: nothing to name
    assert runs.source_revision() == {"commit": None, "dirty": None}


def test_updates_csv_matches_tensorboard(tiny_run):
    with open(tiny_run / "updates.csv", newline="") as file:
        rows = list(csv.DictReader(file))
    assert tuple(rows[0]) == runs.UPDATE_COLUMNS == ("global_step", *runs.UPDATE_TAGS)
    assert [int(row["global_step"]) for row in rows] == [256, 512, 768, 1024]
    accumulator = events(tiny_run)
    for column, tag in runs.UPDATE_TAGS.items():
        if column == "action_std":
            assert all(row[column] == "" for row in rows) and tag not in accumulator.Tags()["scalars"]  # discrete
        else:
            assert [float(row[column]) for row in rows] == pytest.approx([e.value for e in accumulator.Scalars(tag)])


def test_a_finished_run_without_checkpoint_is_still_finished(tiny_run, tmp_path):
    # results/ keeps config.json, episodes.csv, updates.csv, summary.json and eval.json, not the checkpoint
    copy = tmp_path / "copy"
    copy.mkdir()
    for name in ("config.json", "episodes.csv", "updates.csv", "summary.json", "eval.json"):
        (copy / name).write_bytes((tiny_run / name).read_bytes())
    assert runs.run_status(copy) == "finished"
    (copy / "summary.json").unlink()
    assert runs.run_status(copy) == "started"


def test_tensorboard_tags(tiny_run):
    accumulator = events(tiny_run)
    scalars = set(accumulator.Tags()["scalars"])
    assert set(TAGS) <= scalars
    assert "eval/mean_return" in scalars
    assert accumulator.Tags()["tensors"]  # add_text("hyperparameters") is stored as a tensor summary
    clip = accumulator.Scalars("charts/clip_range")
    assert [event.step for event in clip] == [256, 512, 768, 1024]


def test_first_update_sees_the_first_rollout(tmp_path):
    # ε is computed after the rollout, so update k sees t = k · n_envs · n_steps.
    run_dir = tmp_path / "linear"
    assert ppo_clip.main([*TINY, "--clip-schedule", "linear", "--clip-init", "0.4", "--total-timesteps", "2048",
                          "--run-dir", str(run_dir)]) == 0
    clip = events(run_dir).Scalars("charts/clip_range")
    assert [event.step for event in clip] == [256 * k for k in range(1, 9)]
    assert [event.value for event in clip] == pytest.approx([0.4 * (1 - 256 * k / 2048) for k in range(1, 9)])
    lr = events(run_dir).Scalars("charts/learning_rate")  # CartPole's lin_1e-3 uses the same progress
    assert [event.value for event in lr] == pytest.approx([1e-3 * (1 - 256 * k / 2048) for k in range(1, 9)])


@pytest.mark.parametrize("feed, tag", [(None, "losses/ratio_deviation_last_minibatch"),
                                       ("last-minibatch", "losses/ratio_deviation_last_minibatch"),
                                       ("last-epoch", "losses/ratio_deviation")])
def test_movavg_run_logs_its_window_updates(feed, tag, tmp_path):
    # By default the window receives mean |r - 1| of the update's last minibatch, as the authors' code computes.
    # (4 minibatches per epoch: at CartPole's study settings the one minibatch is the whole epoch.)
    run_dir = tmp_path / "movavg"
    assert ppo_clip.main([*TINY, "--minibatch-size", "64", "--clip-schedule", "movavg", "--clip-window", "2",
                          "--clip-lower", "0.01",
                          "--clip-upper", "0.5", "--run-dir", str(run_dir),
                          *(["--clip-feed", feed] if feed else [])]) == 0
    assert json.loads((run_dir / "config.json").read_text())["clip_feed"] == (feed or "last-minibatch")
    accumulator = events(run_dir)
    clip = [event.value for event in accumulator.Scalars("charts/clip_range")]
    deviation = [event.value for event in accumulator.Scalars(tag)]
    other = "losses/ratio_deviation" if tag.endswith("minibatch") else "losses/ratio_deviation_last_minibatch"
    assert deviation[0] != pytest.approx(accumulator.Scalars(other)[0].value, rel=1e-3)
    assert clip[0] == pytest.approx(0.2)
    assert clip[1] == pytest.approx((0.2 + deviation[0]) / 2)
    assert clip[2] == pytest.approx(min(max((deviation[0] + deviation[1]) / 2, 0.01), 0.5))
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["schedule"]["window"] == pytest.approx(deviation[-2:])


@pytest.mark.slow
def test_no_truncation_bootstrap_is_its_own_run(tmp_path, monkeypatch):
    # Acrobot's episodes hit the 500-step limit at first: the two variants train differently from the first update.
    monkeypatch.chdir(tmp_path)
    acrobot = ["--env-id", "Acrobot-v1", "--total-timesteps", "8192", "--num-envs", "4", "--num-steps", "1024",
               "--eval-episodes", "0"]
    assert ppo_clip.main(acrobot) == 0
    assert ppo_clip.main([*acrobot, "--no-truncation-bootstrap"]) == 0
    default, study = tmp_path / "runs" / "Acrobot-v1__constant__1", tmp_path / "runs" / (
        "Acrobot-v1__constant__1" + runs.NO_BOOTSTRAP_SUFFIX)
    assert json.loads((default / "config.json").read_text())["truncation_bootstrap"] is True
    assert json.loads((study / "config.json").read_text())["truncation_bootstrap"] is False
    assert (default / "updates.csv").read_text() != (study / "updates.csv").read_text()
    code = ppo_clip.main(["--resume", "--run-dir", str(study), "--truncation-bootstrap"])
    assert code == 2  # the variant is part of the run's identity


def test_same_seed_same_episodes(tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        assert ppo_clip.main([*TINY, "--seed", str(seed), "--run-dir", str(tmp_path / name)]) == 0
    a, b, c = ((tmp_path / name / "episodes.csv").read_text() for name in "abc")
    assert a == b
    assert a != c


def test_eval_only_on_a_checkpoint(tiny_run, cli):
    code, out, _ = cli("--checkpoint", tiny_run / "checkpoint.pt", "--eval-only", "--eval-episodes", "4")
    assert code == 0
    assert "4 episodes, return" in out and "±" in out


@pytest.mark.slow
@pytest.mark.parametrize("env_id", [env for env in tasks.study_tasks() if env not in ("CartPole-v1", "CarRacing-v3")])
def test_each_task_trains_and_evaluates(env_id, tmp_path, cli):
    run_dir = tmp_path / "run"
    code, out, err = cli("--env-id", env_id, "--num-envs", "2", "--num-steps", "64", "--minibatch-size", "64",
                         "--update-epochs", "2", "--total-timesteps", "256", "--eval-episodes", "1",
                         "--run-dir", run_dir)
    assert code == 0, err
    assert "evaluation of" in out
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert state["finished"] and state["global_step"] == 256
    assert (state["normalization"] is not None) == state["config"]["normalize"]
    assert len(events(run_dir).Scalars("charts/clip_range")) == 2


def test_async_envs_give_the_same_run(tmp_path):
    for vector_env in ("sync", "async"):
        assert ppo_clip.main([*TINY, "--vector-env", vector_env, "--run-dir", str(tmp_path / vector_env)]) == 0
    assert (tmp_path / "sync" / "episodes.csv").read_text() == (tmp_path / "async" / "episodes.csv").read_text()
    assert torch.load(tmp_path / "async" / "checkpoint.pt", weights_only=True)["env_state"] is None
    assert json.loads((tmp_path / "async" / "summary.json").read_text())["sessions"][0]["vector_env"] == "async"


@pytest.mark.slow
def test_progress_bar_shows_steps_rate_clip_range_and_return(tmp_path):
    result = python(*TINY, "--progress", "--run-dir", tmp_path / "run")
    assert result.returncode == 0, result.stderr
    last = result.stderr.replace("\r", "\n").strip().splitlines()[-1]
    assert "1.02k/1.02k" in last and "step/s" in last
    assert "clip_range=0.200" in last and "mean_return=" in last


@pytest.mark.slow
def test_compile_flag_trains_through_the_compiled_loss(tmp_path):
    """--compile: the run goes through one torch.compile'd graph for all its updates and writes a normal run."""
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    assert ppo_clip.main([*TINY, "--compile", "--clip-schedule", "linear", "--run-dir", str(tmp_path / "c")]) == 0
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == 1  # a new ε every update, no recompilation
    assert len(events(tmp_path / "c").Scalars("losses/policy_loss")) >= 2
    assert torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["finished"]
    assert json.loads((tmp_path / "c" / "summary.json").read_text())["sessions"][0]["compile"] is True


def test_a_run_first_prints_each_setting_that_differs_from_args_and_where_it_came_from(cli, tmp_path):
    """One order, Args < the task's settings < the command line, and a run says which one gave each setting."""
    run_dir = tmp_path / "run"
    code, out, err = cli(*TINY, "--clip-schedule", "linear", "--gamma", "0.9", "--run-dir", run_dir)
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0] == (f"{run_dir}: the settings that differ from Args' defaults (docs/method.md, "
                        "\"Changing a setting\"):")
    listed = lines[1:lines.index(next(line for line in lines[1:] if not line.startswith("  ")))]
    assert "  learning_rate 0.001 (CartPole-v1's study setting; --learning-rate overrides)" in listed
    assert "  gamma 0.9 (--gamma)" in listed  # the command line over the study's 0.98
    assert "  clip_end 0.0 (linear's default; --clip-end overrides)" in listed
    assert "  total_timesteps 1024 (--total-timesteps)" in listed
    saved = json.loads((run_dir / "config.json").read_text())
    defaults = dataclasses.asdict(ppo_clip.Args())
    differing = {key for key in configuration.run_fields(ppo_clip.Args) if saved[key] != defaults[key]}
    assert {line.split()[0] for line in listed} == differing  # each that differs, and no other (num_envs 8 is Args')

    code, out, err = cli("--resume", "--run-dir", run_dir, "--eval-episodes", "0")
    assert code == 0 and "nothing to resume" in out


def test_named_settings_are_the_source_of_what_they_set():
    args = configuration.resolve_flags(ppo_clip.Args, ["--env-id", "Hopper-v5", "--settings", "cleanrl",
                                                       "--learning-rate", "1e-4"])
    sources = configuration.setting_sources(args, configuration.build_parser(ppo_clip.Args).parse_args(
        ["--env-id", "Hopper-v5", "--settings", "cleanrl", "--learning-rate", "1e-4"]))
    assert sources["learning_rate"] == (1e-4, "--learning-rate")
    assert sources["settings"] == ("cleanrl", "--settings")
    assert sources["num_envs"][1] == "--settings cleanrl; --num-envs overrides"
    assert configuration.setting_sources(args)["learning_rate"] == (1e-4, "saved with the run")
