"""Write benchmarks/README.md's measured tables from the measurements saved under benchmarks/measurements/.

    python benchmarks/population.py --task Pendulum-v1 --iterations 2 --compile \\
        --json benchmarks/measurements/population/Pendulum-v1__gymnasium.json
    python benchmarks/env_backends.py --json benchmarks/measurements/env_backends.json
    python benchmarks/throughput.py --task Pendulum-v1 --compile \\
        --json benchmarks/measurements/throughput/Pendulum-v1__2.json
    python benchmarks/breakdown.py --task Pendulum-v1 --compile \\
        --json benchmarks/measurements/breakdown/Pendulum-v1.json
    python benchmarks/carracing_frames.py --json benchmarks/measurements/carracing_frames.json
    python benchmarks/tables.py            # rewrites the tables in benchmarks/README.md
    python benchmarks/tables.py --check    # exits 1 if the README's tables are not the measurements'

Each table sits in the README between `<!-- tables.py: NAME -->` and `<!-- /tables.py -->`; the text around it is
the page's own. As report.py does for results/, the numbers in a table are never typed by hand.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
MEASUREMENTS = HERE / "measurements"
README = HERE / "README.md"
TASK_ORDER = ("CartPole-v1", "Pendulum-v1", "Acrobot-v1", "LunarLanderContinuous-v3", "BipedalWalker-v3",
              "CarRacing-v3", "HopperBulletEnv-v0", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
BLOCK = re.compile(r"(<!-- tables\.py: (?P<name>[\w-]+) -->\n).*?(<!-- /tables\.py -->)", re.S)


def order(task: str, backend: str) -> tuple:
    return (TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER), task, backend != "gymnasium")


def population_rows(measurements: list[dict]) -> list[dict]:
    """Per measurement: runs per core-hour of each population size against single runs of the same backend, and of
    gymnasium's where that task was also measured on gymnasium; the largest population's split of time."""
    def label(m: dict) -> str:  # the task, and its named settings as a run's directory name gives them
        return m["task"] + ("" if m.get("settings", "study") == "study" else f"__{m['settings']}")

    gym_single = {label(m): sum(m["singles"]) / len(m["singles"])
                  for m in measurements if m["env_backend"] == "gymnasium"}
    rows = []
    for m in sorted(measurements, key=lambda m: (*order(m["task"], m["env_backend"])[:2], label(m),
                                                 m["env_backend"] != "gymnasium")):
        single = sum(m["singles"]) / len(m["singles"])
        largest = m["populations"][-1]
        outside = largest["seconds"] - largest["pieces"]["env steps"]
        rows.append({
            "task": label(m), "backend": m["env_backend"], "steps": largest["steps"], "single": single,
            "ratios": {p["size"]: p["size"] * single / p["seconds"] for p in m["populations"]},
            "against_gymnasium": (largest["size"] * gym_single[label(m)] / largest["seconds"]
                                  if m["env_backend"] != "gymnasium" and label(m) in gym_single else None),
            "outside": (single - m["single_env_seconds"]) * largest["size"] / outside,
            "largest": largest["size"],
            "shares": {piece: seconds / largest["seconds"] for piece, seconds in largest["pieces"].items()},
        })
    return rows


def population_table(measurements: list[dict]) -> str:
    rows = population_rows(measurements)
    sizes = sorted({size for row in rows for size in row["ratios"]})
    largest = max(row["largest"] for row in rows)
    header = (["task", "envs", "steps a run", "single run"] + [f"N = {size}" for size in sizes]
              + [f"N = {largest}, outside env steps", f"N = {largest} against gymnasium's single runs"])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [row["task"], row["backend"], f"{row['steps']:,}", f"{row['single']:.1f} s"]
        cells += [f"{row['ratios'][size]:.2f}×" if size in row["ratios"] else "—" for size in sizes]
        cells += [f"{row['outside']:.2f}×",
                  f"{row['against_gymnasium']:.2f}×" if row["against_gymnasium"] is not None else "—"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def population_time_table(measurements: list[dict]) -> str:
    """Where the largest population's time goes, as shares of it."""
    rows = population_rows(measurements)
    pieces = list(rows[0]["shares"])
    lines = ["| task | envs | N | " + " | ".join(pieces) + " |", "|" + "---|" * (3 + len(pieces))]
    for row in rows:
        lines.append(f"| {row['task']} | {row['backend']} | {row['largest']} | "
                     + " | ".join(f"{row['shares'][piece]:.0%}" for piece in pieces) + " |")
    return "\n".join(lines)


def env_backends_table(measurement: dict) -> str:
    lines = ["| task | envs in one call | gymnasium (steps/s) | EnvPool (steps/s) | EnvPool / gymnasium |",
             "|---|---|---|---|---|"]
    for row in sorted(measurement["rows"], key=lambda row: (order(row["task"], ""), row["num_envs"])):
        lines.append(f"| {row['task']} | {row['num_envs']} | {row['gymnasium']:,.0f} | {row['envpool']:,.0f} | "
                     f"{row['envpool'] / row['gymnasium']:.2f}× |")
    return "\n".join(lines)


def median(values: list[float]) -> float:
    ordered = sorted(values)
    middle = len(ordered) // 2
    return ordered[middle] if len(ordered) % 2 else (ordered[middle - 1] + ordered[middle]) / 2


def spread(values: list[float], unit: str = "") -> str:
    """The median, and the range where there is more than one value."""
    if len(values) == 1:
        return f"{values[0]:,.0f}{unit}"
    return f"{median(values):,.0f}{unit} ({min(values):,.0f}–{max(values):,.0f})"


def ratios(measurement: dict, kind: str) -> list[float]:
    """ours/SB3 per repeat: the two ran side by side in each."""
    return [ours["sps"] / sb3["sps"] for ours, sb3 in zip(measurement[kind], measurement["sb3"], strict=True)]


def ratio_spread(values: list[float]) -> str:
    return f"{median(values):.2f}×" + (f" ({min(values):.2f}–{max(values):.2f})" if len(values) > 1 else "")


def by_task(measurements: list[dict]) -> list[dict]:
    return sorted(measurements, key=lambda m: (order(m["task"], ""), m.get("iterations", 0)))


def throughput_table(measurements: list[dict]) -> str:
    """Env steps per second of ours, ours with --compile and SB3's PPO, side by side, and the env alone."""
    lines = ["| task | env steps a measurement | repeats | ours (steps/s) | ours, `--compile` | SB3 | ours / SB3 | "
             "ours with `--compile` / SB3 | the env alone |", "|" + "---|" * 9]
    for m in by_task(measurements):
        compiled = "ours-compile" in m
        ceiling = f"{m['ceiling'][0]['sps']:,.0f}"
        if "ceiling-gymnasium" in m:
            ceiling += f" ({m['ceiling-gymnasium'][0]['sps']:,.0f} with gymnasium's class)"
        iterations = f"{m['iterations']} iteration{'s' * (m['iterations'] > 1)}"
        lines.append(" | ".join([
            f"| {m['task']}", f"{m['ours'][0]['steps']:,} ({iterations})", str(m["repeats"]),
            spread([r["sps"] for r in m["ours"]]),
            spread([r["sps"] for r in m["ours-compile"]]) if compiled else "—",
            spread([r["sps"] for r in m["sb3"]]), f"**{ratio_spread(ratios(m, 'ours'))}**",
            ratio_spread(ratios(m, "ours-compile")) if compiled else "—", ceiling]) + " |")
    return "\n".join(lines)


def memory_table(measurements: list[dict]) -> str:
    """Peak RSS of each implementation's process (last repeat of each task's longest measurement), and ours' RSS at
    the end of the first and the second half of the run."""
    longest = {}
    for m in by_task(measurements):
        longest[m["task"]] = m
    lines = ["| task | ours | ours, `--compile` | SB3 | ours: RSS at the end of the first half, of the second |",
             "|---|---|---|---|---|"]
    for m in longest.values():
        peak = {kind: f"{m[kind][-1]['peak_rss_mb']:,.0f} MiB" if kind in m else "—"
                for kind in ("ours", "ours-compile", "sb3")}
        last = m["ours"][-1]
        lines.append(f"| {m['task']} | {peak['ours']} | {peak['ours-compile']} | {peak['sb3']} | "
                     f"{last['rss_first_half_end_mb']:,.0f} MiB, {last['rss_second_half_end_mb']:,.0f} MiB |")
    return "\n".join(lines)


def per_1000(measurement: dict, key: str) -> float:
    """Milliseconds per 1,000 env steps of a breakdown piece (measured in seconds per iteration)."""
    return measurement[key] / measurement["batch_size"] * 1e6


def breakdown_table(measurements: list[dict]) -> str:
    lines = ["| task | rollout | of which in the env | GAE | update (eager) | of which in kernels | "
             "update, `--compile` (warm) |", "|" + "---|" * 7]
    def step(m: dict, key: str) -> str:
        return f"{m[key] / m['gradient_steps'] * 1e3:.2f} ms a step"

    for m in by_task(measurements):
        compiled = (f"{per_1000(m, 'update_compiled'):,.0f} ms ({step(m, 'update_compiled')})"
                    if "update_compiled" in m else "—")
        lines.append(
            f"| {m['task']} ({m['num_envs']} envs × {m['num_steps']} steps, {m['update_epochs']} epochs, minibatch "
            f"{m['minibatch_size']}) | {per_1000(m, 'rollout'):,.0f} ms | {per_1000(m, 'env_in_rollout'):,.0f} ms | "
            f"{per_1000(m, 'gae'):,.1f} ms | {per_1000(m, 'update'):,.0f} ms ({step(m, 'update')}) | "
            f"{per_1000(m, 'update_kernels'):,.0f} ms ({step(m, 'update_kernels')}) | {compiled} |")
    return "\n".join(lines)


def update_against_table(measurements: list[dict]) -> str:
    """update_against.py's measurements: each commit's median update and kernels, and the ratio of the medians."""
    lines = ["| task | commit | update (median) | timed updates | of which in kernels | update / kernels | "
             "update / the earlier commit's |", "|" + "---|" * 7]
    for m in by_task(measurements):
        for name, commit in (("against", m["against"]), ("this", m["machine"]["commit"])):
            seconds, kernels = m["update_seconds"][name], m["update_kernels"][name]
            against = median(seconds) / median(m["update_seconds"]["against"])
            lines.append(f"| {m['task']} | {commit} | {median(seconds):.2f} s | "
                         f"{', '.join(f'{value:.1f}' for value in seconds)} s | {kernels:.2f} s | "
                         f"{median(seconds) / kernels:.2f}× | {f'**{against:.2f}×**' if name == 'this' else '—'} |")
    return "\n".join(lines)


def train_against_table(measurements: list[dict]) -> str:
    """train_against.py's measurements: each case's median train_seconds with each commit, and their ratio."""
    lines = ["| case | commit | train_seconds (median) | timed runs | this / the earlier commit's |", "|" + "---|" * 5]
    for m in measurements:
        for case in m["cases"]:
            seconds = case["train_seconds"]
            for name, commit in (("against", m["against"]), ("this", m["machine"]["commit"])):
                ratio = median(seconds["this"]) / median(seconds["against"])
                lines.append(f"| {case['case']} | {commit} | {median(seconds[name]):.1f} s | "
                             f"{', '.join(f'{value:.1f}' for value in seconds[name])} s | "
                             f"{f'**{ratio:.3f}×**' if name == 'this' else '—'} |")
    return "\n".join(lines)


def floor_table(throughput: list[dict], breakdowns: list[dict]) -> str:
    """SB3's and our time per 1,000 env steps (throughput's medians, of the task's measurement with the most repeats)
    beside the floor (breakdown's env share plus kernels), and SB3's time over the floor: the largest ours/SB3 that
    the floor leaves possible."""
    chosen = {}
    for m in sorted(throughput, key=lambda m: (m["repeats"], -m["iterations"])):
        chosen[m["task"]] = m
    lines = ["| task | SB3 | ours | floor | largest ours / SB3 the floor allows |", "|---|---|---|---|---|"]
    for b in by_task([b for b in breakdowns if b["task"] in chosen]):
        m = chosen[b["task"]]
        sb3, ours = (1e6 / median([r["sps"] for r in m[kind]]) for kind in ("sb3", "ours"))
        floor = per_1000(b, "floor")
        lines.append(f"| {b['task']} | {sb3:,.0f} ms | {ours:,.0f} ms | {floor:,.0f} ms | **{sb3 / floor:.2f}×** |")
    return "\n".join(lines)


def carracing_table(measurement: dict) -> str:
    rates = measurement["steps_per_second"]
    gains = [pool / gym for pool, gym in zip(rates["envpool"], rates["gymnasium"], strict=True)]
    return "\n".join(["| env | steps/s, one env, frames processed |", "|---|---|",
                      f"| gymnasium | {spread(rates['gymnasium'])} |", f"| EnvPool | {spread(rates['envpool'])} |",
                      f"| EnvPool / gymnasium | {ratio_spread(gains)} |"])


def machine_line(where: dict | None) -> str:
    """A measurement's machine and commit, as the machines list names it (the kernels torch dispatched, where the
    measurement recorded them: machines of one model name can differ in them)."""
    if not where:
        return "not recorded"
    capability = f" ({where['cpu_capability']} kernels)" if "cpu_capability" in where else ""
    changes = " with local changes" if where["dirty"] else ""
    return (f"{where['cpu']}{capability}, {where['cpu_count']} cores, Python {where['versions']['python']}, torch "
            f"{where['versions']['torch']}, commit {where['commit']}{changes}")


def machines_list(named: dict[str, list[dict]]) -> str:
    """One line per machine and commit that made the page's measurements, with what it measured."""
    groups: dict[str, list[str]] = {}
    for name, measurements in named.items():
        for m in measurements:
            key = machine_line(m.get("machine"))
            groups.setdefault(key, [])
            if name not in groups[key]:
                groups[key].append(name)
    return "\n".join(f"- {key}: {', '.join(names)}" for key, names in groups.items())


def load(directory: Path) -> list[dict]:
    return [json.loads(path.read_text()) for path in sorted(directory.glob("*.json"))]


def tables(measurements: Path = MEASUREMENTS) -> dict[str, str]:
    """Every table the README carries, by block name, from the saved measurements."""
    made, named = {}, {}
    if populations := load(measurements / "population"):
        made["population"] = population_table(populations)
        made["population-time"] = population_time_table(populations)
        named["many runs in one process"] = populations
    if throughput := load(measurements / "throughput"):
        made["throughput"] = throughput_table(throughput)
        made["memory"] = memory_table(throughput)
        named["ours and SB3"] = throughput
    if breakdowns := load(measurements / "breakdown"):
        made["breakdown"] = breakdown_table(breakdowns)
        named["where the time goes"] = breakdowns
        if throughput:
            made["floor"] = floor_table(throughput, breakdowns)
    if against := load(measurements / "update_against"):
        made["update-against"] = update_against_table(against)
        named["the update against an earlier commit"] = against
    if trained := load(measurements / "train_against"):
        made["train-against"] = train_against_table(trained)
        named["whole runs against an earlier commit"] = trained
    for name, table, title in (("env_backends", env_backends_table, "EnvPool and gymnasium"),
                               ("carracing_frames", carracing_table, "CarRacing's frames")):
        if (path := measurements / f"{name}.json").exists():
            named[title] = [json.loads(path.read_text())]
            made[name.replace("_", "-")] = table(named[title][0])
    made["machines"] = machines_list(named)
    return made


def filled(page: str, made: dict[str, str]) -> str:
    """`page` with each table block replaced by its table; a block without a measurement is an error."""
    def fill(match: re.Match) -> str:
        if match["name"] not in made:
            raise SystemExit(f"tables.py: error: {README.name} has a block {match['name']!r} but "
                             f"{MEASUREMENTS.name}/ has no measurement for it")
        return match[1] + made[match["name"]] + "\n" + match[3]
    return BLOCK.sub(fill, page)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the README's tables differ from the "
                        "measurements', writing nothing")
    args = parser.parse_args(argv)
    page = README.read_text()
    new = filled(page, tables())
    if args.check:
        if new != page:
            print(f"tables.py: {README} is not what the measurements make: run python benchmarks/tables.py")
            return 1
        return 0
    README.write_text(new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
