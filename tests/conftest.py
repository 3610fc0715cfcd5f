import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

# A CartPole run small enough for a test: 8 envs × 32 steps = 256 per iteration, 4 iterations.
TINY = ["--env-id", "CartPole-v1", "--total-timesteps", "1024", "--eval-episodes", "0"]


@pytest.fixture
def cli(capsys):
    """Run ppo_clip.main in this process; returns (exit code, stdout, stderr)."""
    import ppo_clip

    def run(*args):
        code = ppo_clip.main([str(arg) for arg in args])
        out = capsys.readouterr()
        return code, out.out, out.err

    return run


def python(*args, **kwargs):
    """ppo_clip.py in a subprocess (for signals and exit codes), from the repository root."""
    return subprocess.run([sys.executable, str(ROOT / "ppo_clip.py"), *map(str, args)], cwd=ROOT,
                          capture_output=True, text=True, **kwargs)
