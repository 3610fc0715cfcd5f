"""The five time-dependent clipping-range strategies of PPO-Clip (SPEC §3).

Each strategy maps training progress to the clipping range ε_t used by one update:

    t = environment steps collected so far (all parallel envs, including the rollout just collected)
    T = total timesteps of the run

ε_t is computed once per iteration, after the rollout and before the optimisation epochs, and held fixed
during that update (SPEC §2). Progress past the budget (the last rollout may overshoot T when T is not a
multiple of the batch) counts as t = T.

Only the moving-average strategy has state: a window of recently observed policy-change sizes. It is fed by
`observe()` after each update and saved and restored with `state_dict()` / `load_state_dict()`.

Invalid parameters raise `ValueError` with a message that names the command-line flag of `ppo_clip.py`.
"""

from __future__ import annotations

import math
from collections import deque

SCHEDULES = ("constant", "linear", "exponential", "zshape", "movavg")


class ClipSchedule:
    """ε_t as a function of progress. Subclasses implement `_at(fraction)` with fraction = t/T in [0, 1]."""

    name = ""

    def __init__(self, clip_init: float):
        self.clip_init = clip_init

    def value(self, global_step: int, total_timesteps: int) -> float:
        """ε for the update that follows a rollout ending at `global_step` of `total_timesteps`."""
        return self._at(min(global_step / total_timesteps, 1.0))

    def _at(self, fraction: float) -> float:
        raise NotImplementedError

    def observe(self, ratio_deviation: float) -> None:
        """Called after each update with mean |r − 1| over its last epoch; only movavg uses it."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Stateless strategies have nothing to restore."""


class ConstantClip(ClipSchedule):
    """ε_t = ε0: the PPO-Clip of Schulman et al. (2017)."""

    name = "constant"

    def _at(self, fraction):
        return self.clip_init


class LinearClip(ClipSchedule):
    """ε_t = max(ε0 · (T − t)/T, ε_end)."""

    name = "linear"

    def __init__(self, clip_init, clip_end):
        super().__init__(clip_init)
        self.clip_end = clip_end

    def _at(self, fraction):
        return max(self.clip_init * (1.0 - fraction), self.clip_end)


class ExponentialClip(ClipSchedule):
    """ε_t = max(α^(100·t/T) · ε0, ε_end): ε shrinks by a factor α every 1% of the run."""

    name = "exponential"

    def __init__(self, clip_init, clip_end, alpha):
        super().__init__(clip_init)
        self.clip_end = clip_end
        self.alpha = alpha

    def _at(self, fraction):
        return max(self.alpha ** (100.0 * fraction) * self.clip_init, self.clip_end)


class ZShapeClip(ClipSchedule):
    """ε_t = ε_end + (ε0 − ε_end) / (1 + exp(10·(t − T/2)/(T/2))): a falling logistic curve.

    It starts at ≈ε0, passes (ε0 + ε_end)/2 at t = T/2 and ends at ≈ε_end. The article prints
    ε0 + ε_T / (1 + e^…), which would start at ε0 + ε_T and end at ε0, contradicting its own text ("starts
    from ε0 … converges to ε_T"); the authors' code computes the form used here.
    """

    name = "zshape"

    def __init__(self, clip_init, clip_end):
        super().__init__(clip_init)
        self.clip_end = clip_end

    def _at(self, fraction):
        # (t − T/2) / (T/2) = 2·t/T − 1
        return self.clip_end + (self.clip_init - self.clip_end) / (1.0 + math.exp(10.0 * (2.0 * fraction - 1.0)))


class MovingAverageClip(ClipSchedule):
    """ε_t = min(max(mean(window), ε_lb), ε_ub), the window holding the last n observed policy-change sizes.

    The window starts as n copies of ε0. After each update it receives the mean of |r − 1| (before clipping)
    over all samples of the update's last epoch. Averaging the past ε values themselves, as the article's
    equation reads literally, would never move; the authors' code feeds |r − 1| of the last minibatch only,
    and we use the epoch mean, the same quantity with less noise.
    """

    name = "movavg"

    def __init__(self, clip_init, window, lower, upper):
        super().__init__(clip_init)
        self.lower = lower
        self.upper = upper
        self.window = deque([clip_init] * window, maxlen=window)

    def _at(self, fraction):
        return min(max(sum(self.window) / len(self.window), self.lower), self.upper)

    def observe(self, ratio_deviation):
        self.window.append(float(ratio_deviation))

    def state_dict(self):
        return {"window": list(self.window)}

    def load_state_dict(self, state):
        if len(state["window"]) != self.window.maxlen:
            raise ValueError(
                f"--clip-window is {self.window.maxlen} but the checkpoint's window holds {len(state['window'])} values"
            )
        self.window = deque(state["window"], maxlen=self.window.maxlen)


def default_clip_end(schedule: str) -> float:
    """ε_end when --clip-end is not given: 0.1 for zshape, 0 for linear and exponential (SPEC §3)."""
    return 0.1 if schedule == "zshape" else 0.0


def make_clip_schedule(
    schedule: str,
    clip_init: float,
    clip_end: float | None = None,
    alpha: float = 0.99,
    window: int = 5,
    lower: float = 0.1,
    upper: float | None = None,
) -> ClipSchedule:
    """Build and validate a strategy. `clip_end=None` and `upper=None` take the SPEC defaults."""
    if schedule not in SCHEDULES:
        raise ValueError(f"--clip-schedule must be one of {', '.join(SCHEDULES)}; got {schedule!r}")
    if not clip_init > 0:
        raise ValueError(f"--clip-init must be > 0; got {clip_init}")
    clip_end = default_clip_end(schedule) if clip_end is None else clip_end
    upper = clip_init if upper is None else upper
    if not clip_end >= 0:
        raise ValueError(f"--clip-end must be >= 0; got {clip_end}")
    if not 0 < alpha <= 1:
        raise ValueError(f"--clip-alpha must be in (0, 1]; got {alpha}")
    if window != int(window) or window < 1:
        raise ValueError(f"--clip-window must be an integer >= 1; got {window}")
    if schedule == "constant":
        return ConstantClip(clip_init)
    if schedule == "linear":
        return LinearClip(clip_init, clip_end)
    if schedule == "exponential":
        return ExponentialClip(clip_init, clip_end, alpha)
    if schedule == "zshape":
        return ZShapeClip(clip_init, clip_end)
    if not lower >= 0:
        raise ValueError(f"--clip-lower must be >= 0; got {lower}")
    if lower > upper:
        raise ValueError(f"--clip-lower ({lower}) must be <= --clip-upper ({upper}; it defaults to --clip-init)")
    return MovingAverageClip(clip_init, int(window), lower, upper)
