"""The five clipping strategies and the progress t/T they read (docs/method.md), and a strategy registered at run
time."""

import csv
import math

import pytest

import configuration
import schedules
import tasks
from conftest import TINY, resolve
from ppo_clip import Args

SCHEDULES = schedules.SCHEDULES

T = 1_000_000
FLAG_NAMES = {"schedule": "clip_schedule", "alpha": "clip_alpha", "window": "clip_window", "lower": "clip_lower",
              "upper": "clip_upper"}


def make_clip_schedule(schedule, clip_init, **settings):
    """schedules.make_clip_schedule with the run's other settings at their defaults (Args)."""
    settings = {FLAG_NAMES.get(key, key): value for key, value in settings.items()}
    return schedules.make_clip_schedule(Args(clip_schedule=schedule, clip_init=clip_init, **settings))
FRACTIONS = (0, 0.25, 0.5, 0.75, 1)


@pytest.mark.parametrize(
    "schedule, expected",
    [
        ("constant", (0.2, 0.2, 0.2, 0.2, 0.2)),
        ("linear", (0.2, 0.15, 0.1, 0.05, 0.0)),
        ("exponential", (0.2, 0.155564, 0.121001, 0.094117, 0.073206)),
        ("zshape", (0.199995, 0.199331, 0.15, 0.100669, 0.100005)),
    ],
)
def test_spec_test_vectors(schedule, expected):
    clip = make_clip_schedule(schedule, 0.2)
    got = [clip.value(int(f * T), T) for f in FRACTIONS]
    assert got == pytest.approx(expected, abs=5e-7)


def test_floors_and_parameters():
    assert make_clip_schedule("linear", 0.2, clip_end=0.05).value(T, T) == pytest.approx(0.05)
    assert make_clip_schedule("linear", 0.2, clip_end=0.05).value(T // 2, T) == pytest.approx(0.1)
    assert make_clip_schedule("exponential", 0.2, clip_end=0.1).value(T, T) == pytest.approx(0.1)
    assert make_clip_schedule("exponential", 0.2, alpha=0.9).value(T // 100, T) == pytest.approx(0.18)
    zshape = make_clip_schedule("zshape", 0.4, clip_end=0.2)
    assert zshape.value(T // 2, T) == pytest.approx(0.3)


def test_progress_past_the_budget_counts_as_the_end():
    # The last rollout overshoots T when T is not a multiple of the batch.
    assert make_clip_schedule("linear", 0.2).value(T + 500, T) == 0.0
    assert make_clip_schedule("exponential", 0.2).value(2 * T, T) == pytest.approx(0.073206, abs=5e-7)


def test_movavg_window_follows_observed_deviations():
    clip = make_clip_schedule("movavg", 0.2, window=3, lower=0.0, upper=1.0)
    assert clip.value(0, T) == pytest.approx(0.2)  # window starts as n copies of ε0
    clip.observe(0.5)
    assert clip.value(0, T) == pytest.approx((0.2 + 0.2 + 0.5) / 3)
    clip.observe(0.5)
    clip.observe(0.5)
    assert clip.value(0, T) == pytest.approx(0.5)  # the ε0 entries have left the window
    clip.observe(0.2)
    assert clip.value(0, T) == pytest.approx(0.4)
    assert clip.value(T, T) == clip.value(0, T)  # it depends on what was observed, not on t


def test_movavg_bounds():
    clip = make_clip_schedule("movavg", 0.2, window=2)  # ε_lb = 0.1, ε_ub = ε0 = 0.2
    clip.observe(0.9)
    clip.observe(0.9)
    assert clip.value(0, T) == pytest.approx(0.2)
    clip.observe(0.01)
    clip.observe(0.01)
    assert clip.value(0, T) == pytest.approx(0.1)
    wide = make_clip_schedule("movavg", 0.2, window=1, lower=0.05, upper=0.3)
    wide.observe(0.25)
    assert wide.value(0, T) == pytest.approx(0.25)
    wide.observe(0.5)
    assert wide.value(0, T) == pytest.approx(0.3)
    wide.observe(0.01)
    assert wide.value(0, T) == pytest.approx(0.05)


def test_movavg_state_round_trip():
    clip = make_clip_schedule("movavg", 0.2, window=4, lower=0.0, upper=1.0)
    for deviation in (0.3, 0.05, 0.7):
        clip.observe(deviation)
    restored = make_clip_schedule("movavg", 0.2, window=4, lower=0.0, upper=1.0)
    assert restored.value(0, T) != clip.value(0, T)
    restored.load_state_dict(clip.state_dict())
    assert restored.value(0, T) == clip.value(0, T)
    clip.observe(0.9)
    restored.observe(0.9)
    assert restored.value(0, T) == clip.value(0, T)
    with pytest.raises(ValueError, match="--clip-window"):
        make_clip_schedule("movavg", 0.2, window=3).load_state_dict(clip.state_dict())


def test_stateless_schedules_ignore_observations():
    for name in ("constant", "linear", "exponential", "zshape"):
        clip = make_clip_schedule(name, 0.2)
        before = clip.value(T // 3, T)
        clip.observe(5.0)
        assert clip.value(T // 3, T) == before


@pytest.mark.parametrize(
    "kwargs, flag",
    [
        ({"schedule": "cosine"}, "--clip-schedule"),
        ({"clip_init": 0.0}, "--clip-init"),
        ({"clip_init": -0.1}, "--clip-init"),
        ({"schedule": "exponential", "alpha": 0.0}, "--clip-alpha"),
        ({"schedule": "exponential", "alpha": 1.01}, "--clip-alpha"),
        ({"schedule": "movavg", "window": 0}, "--clip-window"),
        ({"schedule": "movavg", "lower": 0.3, "upper": 0.2}, "--clip-lower"),
        ({"schedule": "linear", "clip_end": -0.1}, "--clip-end"),
    ],
)
def test_invalid_parameters_name_the_flag(kwargs, flag):
    kwargs = {"schedule": "constant", "clip_init": 0.2, **kwargs}
    with pytest.raises(ValueError, match=flag):
        make_clip_schedule(**kwargs)


class CosineClip(schedules.DecayingClip):
    """A strategy registered at run time, as the README shows: ε_end + (ε0 − ε_end)·(1 + cos(π·t/T))/2."""

    default_clip_end = 0.05

    def _at(self, fraction):
        return self.clip_end + (self.clip_init - self.clip_end) * (1 + math.cos(math.pi * fraction)) / 2


def test_a_registered_strategy_is_offered_built_and_trained(monkeypatch, tmp_path, cli):
    monkeypatch.setitem(SCHEDULES, "cosine", CosineClip)
    parser = configuration.build_parser(Args)
    [clip_schedule] = [action for action in parser._actions if action.dest == "clip_schedule"]
    assert "cosine" in clip_schedule.choices
    [clip_end] = [action for action in parser._actions if action.dest == "clip_end"]
    assert clip_end.help.startswith("linear, exponential, zshape, cosine: final ε_end (default: 0; zshape "
                                    "min(0.1, ε0/2); cosine 0.05)")
    assert resolve("--clip-schedule", "cosine")["clip_end"] == 0.05  # its class's default, into config.json
    clip = make_clip_schedule("cosine", 0.2, clip_end=0.0)
    assert [clip.value(int(f * T), T) for f in FRACTIONS] == pytest.approx((0.2, 0.170711, 0.1, 0.029289, 0), abs=5e-7)

    run_dir = tmp_path / "cosine"
    code, _, err = cli(*TINY, "--clip-schedule", "cosine", "--clip-init", "0.3", "--run-dir", run_dir)
    assert code == 0, err
    with open(run_dir / "updates.csv", newline="") as file:
        logged = [float(row["clip_range"]) for row in csv.DictReader(file)]
    assert logged == pytest.approx([CosineClip(0.3, 0.05).value(256 * k, 1024) for k in range(1, 5)])


def test_each_decaying_strategy_has_its_own_default_clip_end():
    for name, cls in SCHEDULES.items():
        if issubclass(cls, schedules.DecayingClip):
            assert make_clip_schedule(name, 0.4, clip_end=0.02).clip_end == 0.02
    assert make_clip_schedule("linear", 0.1).clip_end == make_clip_schedule("exponential", 0.1).clip_end == 0.0
    assert schedules.ZShapeClip.default_clip_end is schedules.FLOOR


@pytest.mark.parametrize("clip_init, floor", [(0.4, 0.1), (0.2, 0.1), (0.1, 0.05), (0.05, 0.025)])
def test_zshape_and_movavg_default_to_a_floor_below_their_initial_value(clip_init, floor):
    # min(0.1, ε0/2): the study's 0.1 from ε0 = 0.2 up; a fixed 0.1 would hold both constant at ε0 = 0.1.
    assert make_clip_schedule("zshape", clip_init).clip_end == floor
    assert make_clip_schedule("movavg", clip_init).lower == floor
    assert make_clip_schedule("zshape", clip_init, clip_end=0.1 * clip_init).clip_end == 0.1 * clip_init
    assert make_clip_schedule("movavg", clip_init, lower=0.0).lower == 0.0


CONSTANT = [  # settings that hold a strategy's ε at one value, the flags its error names, and that value
    ({"schedule": "zshape", "clip_end": 0.2}, ["--clip-end 0.2 = --clip-init 0.2", "must differ"], 0.2),
    ({"schedule": "movavg", "lower": 0.2}, ["--clip-lower 0.2 >= --clip-upper 0.2", "must be below"], 0.2),
    ({"schedule": "movavg", "lower": 0.15, "upper": 0.1}, ["--clip-lower 0.15 >= --clip-upper 0.1"], 0.1),
    ({"schedule": "linear", "clip_end": 0.2}, ["--clip-end 0.2 >= --clip-init 0.2", "must be below"], 0.2),
    ({"schedule": "linear", "clip_end": 0.3}, ["--clip-end 0.3 >= --clip-init 0.2"], 0.3),
    ({"schedule": "exponential", "alpha": 1.0}, ["--clip-alpha 1", "must be below 1"], 0.2),
    ({"schedule": "exponential", "clip_end": 0.25}, ["--clip-end 0.25 >= --clip-init 0.2"], 0.25),
]


@pytest.mark.parametrize("settings, words, clip_range", CONSTANT, ids=[str(settings) for settings, _, _ in CONSTANT])
def test_settings_that_hold_the_clip_range_constant_are_refused(settings, words, clip_range):
    # Such a run is PPO with a constant ε, under another strategy's name: the message says so, and which flags.
    settings = {"clip_init": 0.2, **settings}
    with pytest.raises(ValueError) as error:
        make_clip_schedule(**settings)
    message = str(error.value)
    assert message.startswith(f"--clip-schedule {settings['schedule']} with ") and "\n" not in message
    assert f"would be constant: PPO with a constant ε of {clip_range:g}" in message
    assert f"use --clip-schedule constant --clip-init {clip_range:g}" in message
    assert all(word in message for word in words), message


def test_settings_next_to_the_constant_ones_make_a_moving_clip_range():
    rising = make_clip_schedule("zshape", 0.1, clip_end=0.2)  # ε_end above ε0: a rising curve, not a constant one
    assert rising.value(0, T) == pytest.approx(0.1, abs=1e-4) and rising.value(T, T) == pytest.approx(0.2, abs=1e-4)
    assert make_clip_schedule("linear", 0.2, clip_end=0.199).value(0, T) == 0.2
    assert make_clip_schedule("exponential", 0.2, alpha=0.999).value(T, T) < 0.2
    assert make_clip_schedule("movavg", 0.2, lower=0.199).lower == 0.199
    for name in SCHEDULES:
        make_clip_schedule(name, 0.1)  # no strategy's defaults are refused at the MuJoCo tasks' ε0


def test_a_registered_decaying_strategy_is_refused_where_its_end_is_its_start(monkeypatch):
    monkeypatch.setitem(SCHEDULES, "cosine", CosineClip)
    with pytest.raises(ValueError, match="^--clip-schedule cosine with --clip-end 0.3 = --clip-init 0.3 would be "):
        make_clip_schedule("cosine", 0.3, clip_end=0.3)
    assert make_clip_schedule("cosine", 0.1, clip_end=0.3).value(T, T) == pytest.approx(0.3)  # rising is a strategy


def read_before(name: str, clip_init: float) -> dict:
    """What strategy `name` read (its attributes) before its floor followed ε0 (schedules.FLOOR), at ε0 0.2 or more."""
    return {"constant": {}, "linear": {"clip_end": 0.0}, "exponential": {"clip_end": 0.0, "alpha": 0.99},
            "zshape": {"clip_end": 0.1}, "movavg": {"lower": 0.1, "upper": clip_init, "window": [clip_init] * 5}}[name]


@pytest.mark.parametrize("env_id", [env_id for env_id in tasks.study_tasks(extensions=True)
                                    if tasks.task_settings(env_id).get("clip_init", Args.clip_init) >= 0.2])
def test_the_study_tasks_keep_each_strategy_as_it_was(env_id):
    # The nine tasks and Hopper-v5 (ε0 0.2 or 0.4): each run of theirs trains as it did before.
    for name in ("constant", "linear", "exponential", "zshape", "movavg"):
        config = resolve("--env-id", env_id, "--clip-schedule", name)
        assert config["clip_init"] in (0.2, 0.4)
        expected = {"clip_init": config["clip_init"], **read_before(name, config["clip_init"])}
        schedule = schedules.make_clip_schedule(Args(**config))
        assert {key: list(value) if key == "window" else value for key, value in vars(schedule).items()} == expected
        saved = {"clip_end": config["clip_end"], "lower": config["clip_lower"], "upper": config["clip_upper"]}
        assert saved == {key: expected.get(key) for key in saved}, name  # config.json: what the strategy used


@pytest.mark.parametrize("env_id", ["Walker2d-v5", "HalfCheetah-v5"])
def test_the_mujoco_tasks_at_a_clip_init_of_0_1_get_a_floor_of_0_05(env_id):
    zshape, movavg = (resolve("--env-id", env_id, "--clip-schedule", name) for name in ("zshape", "movavg"))
    assert zshape["clip_init"] == movavg["clip_init"] == 0.1
    assert zshape["clip_end"] == 0.05 and zshape["clip_lower"] is None  # config.json: what each strategy used
    assert movavg["clip_lower"] == 0.05 and movavg["clip_upper"] == 0.1 and movavg["clip_end"] is None
