"""population.py: many runs in one process, each member trained as its single run would be and independent of the
others."""

import copy
import json
import signal
import subprocess
import sys

import pytest
import torch
import torch.nn as nn

import configuration
import envs
import population
import ppo_clip
import runs
import stacked
from conftest import ROOT, checkpoint_step, finish, wait_until

SMALL = ["--env-id", "CartPole-v1", "--total-timesteps", "2048", "--eval-episodes", "0"]


def train(*args):
    return population.main([str(arg) for arg in args])


def member_args(env_id, seed, clip_schedule="constant", **settings):
    options = configuration.build_parser(ppo_clip.Args).parse_args(["--env-id", env_id, "--seed", str(seed),
                                                           "--clip-schedule", clip_schedule])
    args = configuration.resolve_args(ppo_clip.Args, options)
    for key, value in settings.items():
        setattr(args, key, value)
    return args


@pytest.mark.parametrize("env_id, settings", [
    ("CartPole-v1", {}),
    ("CartPole-v1", {"compile": True}),  # the vmapped loss through torch.compile
    ("Pendulum-v1", {"num_steps": 64, "minibatch_size": 128, "update_epochs": 3}),
    ("HopperBulletEnv-v0", {"num_envs": 2, "num_steps": 64, "minibatch_size": 32, "update_epochs": 2}),  # gSDE
])
def test_one_update_equals_the_single_run_update(env_id, settings, tmp_path):
    # The same rollout and the same permutations: after one update every member's parameters are its single run's.
    device = torch.device("cpu")
    members = [population.make_member(member_args(env_id, seed, schedule, **settings), tmp_path / str(seed), None,
                                      device) for seed, schedule in ((1, "constant"), (2, "zshape"), (3, "movavg"))]
    pop = population.Population(members, device)
    buffer, generator = pop.buffer, torch.Generator().manual_seed(0)
    for tensor in (buffer.obs, buffer.logprobs):
        tensor.copy_(torch.randn(tensor.shape, generator=generator))
    buffer.actions.copy_(torch.randint(0, 2, buffer.actions.shape, generator=generator) if buffer.actions.dtype ==
                         torch.long else torch.randn(buffer.actions.shape, generator=generator))
    advantages, returns = torch.randn(buffer.rewards.shape, generator=generator), torch.randn(buffer.rewards.shape)
    clip_ranges = [0.2, 0.15, 0.1]
    args = members[0].args
    expected = []
    for i, member in enumerate(members):
        single = copy.deepcopy(member.agent)
        single_buffer = ppo_clip.RolloutBuffer(args.num_steps, args.num_envs, member.vec_env.single_observation_space,
                                               member.vec_env.single_action_space, device)
        columns = slice(i * args.num_envs, (i + 1) * args.num_envs)
        for name in ("obs", "actions", "logprobs"):
            getattr(single_buffer, name).copy_(getattr(buffer, name)[:, columns])
        torch.set_rng_state(member.generator.get_state())  # the single run's global stream is the member's
        ppo_clip.ppo_update(single, ppo_clip.make_optimizer(single, args), single_buffer, advantages[:, columns],
                            returns[:, columns], clip_ranges[i], args)
        expected.append(single)
    stats = pop.update(pop.policy, pop.optimizer, buffer, advantages, returns, clip_ranges, args, pop.loss)
    assert all(len(values) == len(members) for values in stats.values())  # each statistic, one per member
    for single, member, i in zip(expected, members, range(len(members)), strict=True):
        initial = dict(member.agent.named_parameters())
        assert not all(torch.equal(tensor, initial[name]) for name, tensor in single.named_parameters())  # it trained
        for name, tensor in single.named_parameters():
            torch.testing.assert_close(pop.policy.params[name][i], tensor, rtol=1e-5, atol=1e-6, msg=name)


def test_a_truncation_bootstraps_from_its_own_members_value_of_its_final_observation(tmp_path):
    # CartPole with a time limit of 12 steps: envs truncate at different steps, so StackedPolicy.value gets the final
    # observations of only some of the population's envs, and must put each one's V where its env is
    device = torch.device("cpu")
    members = [population.make_member(member_args("CartPole-v1", seed, max_episode_steps=12), tmp_path / str(seed),
                                      None, device) for seed in (1, 2)]
    for member in members:
        member.next_obs = envs.obs_to_tensor(member.vec_env.reset(seed=member.args.seed)[0], device)
    pop = population.Population(members, device)
    steps, step = [], pop.envs.step

    def recorded(actions):
        stepped = step(actions)
        steps.append((pop.envs.truncated.copy(), stepped[4]["final_obs"]))
        return stepped

    pop.envs.step = recorded
    ppo_clip.collect_rollout(pop.envs, pop.policy, pop.buffer, torch.cat([m.next_obs for m in members]), 0, device)
    per_member = members[0].args.num_envs
    assert any(0 < len(truncated) < 2 * per_member for truncated, _ in steps)  # some envs truncated, not all
    for t, (truncated, final_obs) in enumerate(steps):
        expected = torch.zeros(2 * per_member)
        for column in truncated:
            with torch.no_grad():
                expected[column] = members[column // per_member].agent.value(
                    envs.obs_to_tensor(final_obs[column][None], device))[0]
        torch.testing.assert_close(pop.buffer.final_values[t], expected, rtol=1e-5, atol=1e-6)


def test_gradients_are_clipped_per_member():
    # member 0's gradients are far above the clip, member 1's below it: one norm over the population would scale
    # member 1's too
    flat = torch.zeros(2, 7, requires_grad=True)
    flat.grad = torch.tensor([[30.0, 40.0, 0.0, 0.0, 0.0, 0.0, 120.0], [0.01, 0.02, 0.0, 0.03, 0.0, 0.0, 0.0]])
    singles = [nn.Parameter(torch.zeros(7)) for _ in range(2)]
    for single, grad in zip(singles, flat.grad, strict=True):
        single.grad = grad.clone()
        nn.utils.clip_grad_norm_([single], 0.5)
    norms = stacked.clip_grad_norms_(flat, 0.5)
    assert norms.tolist() == pytest.approx([130.0, (0.01**2 + 0.02**2 + 0.03**2) ** 0.5])
    for single, grad in zip(singles, flat.grad, strict=True):
        assert torch.allclose(grad, single.grad)
    assert torch.equal(flat.grad[1], torch.tensor([0.01, 0.02, 0.0, 0.03, 0.0, 0.0, 0.0]))  # untouched


@pytest.mark.slow
@pytest.mark.parametrize("task", [SMALL, ["--env-id", "Pendulum-v1", "--total-timesteps", "2048", "--num-steps", "64",
                                          "--use-sde", "--sde-sample-freq", "4", "--max-episode-steps", "50",
                                          "--eval-episodes", "0"]])
def test_a_member_is_independent_of_the_others(task, tmp_path):
    # zshape seed 3 in a population of 2 and in one of 5: the same run, to the bit
    assert train(*task, "--schedules", "constant,zshape", "--seeds", "3", "--out", tmp_path / "two") == 0
    assert train(*task, "--schedules", "zshape", "--seeds", "1-5", "--out", tmp_path / "five") == 0
    env_id = task[1]
    for name in ("episodes.csv", "updates.csv"):
        two = (tmp_path / "two" / f"{env_id}__zshape__3" / name).read_bytes()
        assert two == (tmp_path / "five" / f"{env_id}__zshape__3" / name).read_bytes(), name
        assert two.count(b"\n") > 3


@pytest.mark.slow
def test_async_envs_train_each_member_as_sync_envs_do(tmp_path):
    # --vector-env async: each member's envs in worker processes of their own, all stepped at once; the same episodes
    # and updates as the sync envs stepped one member after another
    for vector_env in ("sync", "async"):
        assert train(*SMALL, "--num-envs", "2", "--minibatch-size", "64", "--schedules", "constant,zshape",
                     "--seeds", "1", "--vector-env", vector_env, "--out", tmp_path / vector_env) == 0
    for name in ("CartPole-v1__constant__1/episodes.csv", "CartPole-v1__zshape__1/updates.csv"):
        assert (tmp_path / "sync" / name).read_bytes() == (tmp_path / "async" / name).read_bytes(), name


@pytest.mark.slow
def test_each_member_is_a_run(tmp_path, cli):
    assert train(*SMALL[:-2], "--eval-episodes", "2", "--schedules", "movavg", "--seeds", "1,2",
                 "--out", tmp_path) == 0
    run_dir = tmp_path / "CartPole-v1__movavg__2"
    assert {"config.json", "episodes.csv", "updates.csv", "summary.json", "eval.json", "checkpoint.pt"} <= {
        path.name for path in run_dir.iterdir()}
    assert list(run_dir.glob("events.out.tfevents.*"))
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["finished"] and summary["global_step"] == 2048 and summary["sessions"][0]["population"] == 2
    assert runs.run_status(run_dir) == "finished"
    code, out, err = cli("--eval-only", "--checkpoint", run_dir / "checkpoint.pt", "--eval-episodes", 1)
    assert code == 0 and "evaluation of CartPole-v1" in out, err


@pytest.mark.slow
def test_ctrl_c_then_resume_continues_the_population_exactly(tmp_path):
    args = ["--env-id", "CartPole-v1", "--total-timesteps", "8192", "--checkpoint-interval", "0", "--members",
            "constant:1,movavg:2"]
    assert train(*args, "--eval-episodes", "0", "--out", tmp_path / "reference") == 0
    process = start_population(*args, "--out", tmp_path / "interrupted")
    wait_until(lambda: checkpoint_step(tmp_path / "interrupted" / "CartPole-v1__movavg__2") >= 2048, process)
    process.send_signal(signal.SIGINT)
    code, _, err = finish(process)
    assert code == 130, err
    steps = {checkpoint_step(path) for path in (tmp_path / "interrupted").iterdir()}
    assert len(steps) == 1 and 0 < steps.pop() < 8192  # every member saved, at the same step
    assert train(*args, "--eval-episodes", "0", "--out", tmp_path / "interrupted", "--resume") == 0
    for member in ("CartPole-v1__constant__1", "CartPole-v1__movavg__2"):
        for name in ("episodes.csv", "updates.csv"):
            resumed = (tmp_path / "interrupted" / member / name).read_text()
            assert resumed == (tmp_path / "reference" / member / name).read_text(), (member, name)
        sessions = json.loads((tmp_path / "interrupted" / member / "summary.json").read_text())["sessions"]
        assert len(sessions) == 2 and all(session["population"] == 2 for session in sessions)


def start_population(*args):
    """population.py started in a subprocess (without evaluation), to be signalled or waited for with `finish`."""
    return subprocess.Popen([sys.executable, str(ROOT / "population.py"), "--eval-episodes", "0", *map(str, args)],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.parametrize("flags, message", [
    (["--seeds", "1,1"], "--seeds 1,1: a seed is given twice"),
    (["--schedules", "zshape,zshape"], "a strategy is given twice"),
    (["--schedules", "cosine"], "--schedules: unknown strategy 'cosine'"),
    (["--clip-schedules", "constant,zshape"], "--clip-schedules is now --schedules"),  # run_all.sh's one spelling
    (["--clip-schedules=zshape"], "--clip-schedules is now --schedules"),
    (["--seed", "3"], "--seed is not for a population"),
    (["--env-id", "CarRacing-v3"], "a population trains vector observations"),
    (["--env-id", "NoSuchEnv-v0"], "--env-id 'NoSuchEnv-v0' is not a registered gymnasium environment"),
])
def test_bad_input_is_one_line_and_writes_nothing(flags, message, tmp_path, capsys):
    assert train(*SMALL, *flags, "--out", tmp_path / "out") == 2
    err = capsys.readouterr().err
    assert err.startswith("population.py: error: ") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def test_members_that_differ_in_other_settings_are_refused():
    settings = [member_args("CartPole-v1", 1), member_args("CartPole-v1", 2, learning_rate=1e-4)]
    with pytest.raises(configuration.UsageError,
                       match="differ only in seed and strategy; these differ: --learning-rate"):
        population.check_members(settings)
    population.check_members([member_args("CartPole-v1", 1), member_args("CartPole-v1", 2, "zshape")])
    # training_loop feeds movavg's window one statistic for the population, the one the members' --clip-feed names
    settings = [member_args("CartPole-v1", 1, "movavg"),
                member_args("CartPole-v1", 2, "movavg", clip_feed="last-epoch")]
    with pytest.raises(configuration.UsageError, match="these differ: --clip-feed"):
        population.check_members(settings)


def test_a_population_trains_through_the_lectures_loop(tmp_path, monkeypatch):
    # population.py keeps no rollout, GAE, update, loop or optimizer of its own: it calls ppo_clip's, with its hooks
    called = {name: 0 for name in ("training_loop", "collect_rollout", "compute_gae", "ppo_update", "make_optimizer")}
    def spy(name, function):
        def counted(*args, **kwargs):
            called[name] += 1
            return function(*args, **kwargs)
        return counted

    for name in called:
        monkeypatch.setattr(ppo_clip, name, spy(name, getattr(ppo_clip, name)))
    assert train(*SMALL, "--seeds", "1,2", "--out", tmp_path) == 0
    iterations = 2048 // (8 * 32)
    assert called == {"training_loop": 1, "collect_rollout": iterations, "compute_gae": iterations,
                      "ppo_update": iterations, "make_optimizer": 1 + 2}  # the stacked Adam, and each member's


def test_a_member_whose_run_has_started_is_refused(tmp_path, capsys):
    (tmp_path / "CartPole-v1__constant__2").mkdir(parents=True)
    (tmp_path / "CartPole-v1__constant__2" / "episodes.csv").write_text("global_step,return,length\n")
    assert train(*SMALL, "--seeds", "1,2", "--out", tmp_path) == 2
    assert "CartPole-v1__constant__2 already holds a run" in capsys.readouterr().err
    assert not (tmp_path / "CartPole-v1__constant__1").exists()
