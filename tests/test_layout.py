"""One home per concern, each of a size a reader can hold: modules of at most 600 lines (the lecture, ppo_clip.py,
at most 575) and functions of at most 60."""

import ast
import re
import subprocess

import pytest

from conftest import ROOT

MODULE_LINES, LECTURE_LINES, FUNCTION_LINES = 600, 575, 60


def modules() -> list[str]:
    """The project's Python files that git tracks, tests aside (a test's length is its cases')."""
    listed = subprocess.run(["git", "ls-files", "*.py"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode:
        pytest.skip("not a git checkout")
    return [path for path in listed.stdout.split() if not path.startswith("tests/")]


def test_modules_and_functions_stay_short():
    found = modules()
    assert {"ppo_clip.py", "runs.py", "configuration.py", "envs.py", "tasks.py", "env_state.py"} <= set(found)
    too_long = []
    for path in found:
        text = (ROOT / path).read_text()
        limit = LECTURE_LINES if path == "ppo_clip.py" else MODULE_LINES
        if len(text.splitlines()) > limit:
            too_long.append(f"{path}: {len(text.splitlines())} lines, more than {limit}")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                length = node.end_lineno - node.lineno + 1
                if length > FUNCTION_LINES:
                    too_long.append(f"{path}:{node.lineno} {node.name}: {length} lines, more than {FUNCTION_LINES}")
    assert not too_long, "\n".join(too_long)



def test_population_has_no_second_copy_of_the_lecture():
    # Its own rollout, update or loop would be a second place to fix; rebuilding objects behind their constructors
    # (__new__, vars().update) would hide what they hold.
    for path in ("population.py", "stacked.py"):
        tree = ast.parse((ROOT / path).read_text())
        names = {node.name for node in ast.walk(tree) if isinstance(node, ast.FunctionDef)}
        assert not names & {"collect_rollout", "compute_gae", "ppo_update", "update", "train_loop", "training_loop"}
        source = ast.unparse(tree)
        for written in ("__new__", "torch.optim.Adam(", "compute_gae("):
            assert written not in source, f"{path}: {written}"
        assert not re.search(r"vars\([^)]*\)\.update", source), path
