"""Write benchmarks/README.md's measured tables from the measurements saved under benchmarks/measurements/.

    python benchmarks/population.py --task Pendulum-v1 --iterations 2 --compile \\
        --json benchmarks/measurements/population/Pendulum-v1__gymnasium.json
    python benchmarks/env_backends.py --json benchmarks/measurements/env_backends.json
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
              "HopperBulletEnv-v0", "Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")
BLOCK = re.compile(r"(<!-- tables\.py: (?P<name>[\w-]+) -->\n).*?(<!-- /tables\.py -->)", re.S)


def order(task: str, backend: str) -> tuple:
    return (TASK_ORDER.index(task) if task in TASK_ORDER else len(TASK_ORDER), task, backend != "gymnasium")


def population_rows(measurements: list[dict]) -> list[dict]:
    """Per measurement: runs per core-hour of each population size against single runs of the same backend, and of
    gymnasium's where that task was also measured on gymnasium; the largest population's split of time."""
    gym_single = {m["task"]: sum(m["singles"]) / len(m["singles"])
                  for m in measurements if m["env_backend"] == "gymnasium"}
    rows = []
    for m in sorted(measurements, key=lambda m: order(m["task"], m["env_backend"])):
        single = sum(m["singles"]) / len(m["singles"])
        largest = m["populations"][-1]
        outside = largest["seconds"] - largest["pieces"]["env steps"]
        rows.append({
            "task": m["task"], "backend": m["env_backend"], "steps": largest["steps"], "single": single,
            "ratios": {p["size"]: p["size"] * single / p["seconds"] for p in m["populations"]},
            "against_gymnasium": (largest["size"] * gym_single[m["task"]] / largest["seconds"]
                                  if m["env_backend"] != "gymnasium" and m["task"] in gym_single else None),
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


def tables(measurements: Path = MEASUREMENTS) -> dict[str, str]:
    """Every table the README carries, by block name, from the saved measurements."""
    made = {}
    populations = [json.loads(path.read_text()) for path in sorted((measurements / "population").glob("*.json"))]
    if populations:
        made["population"] = population_table(populations)
        made["population-time"] = population_time_table(populations)
    if (measurements / "env_backends.json").exists():
        made["env-backends"] = env_backends_table(json.loads((measurements / "env_backends.json").read_text()))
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
