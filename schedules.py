"""The five time-dependent clipping-range strategies of PPO-Clip: the article's Eqs. 5-9 (M. Farsang and
L. Szegletes, "Controlling Agents by Constrained Policy Updates", 2021; docs/method.md, "The five strategies").

Each strategy maps training progress to the clipping range ε_t used by one update:

    t = environment steps collected so far (all parallel envs, including the rollout just collected)
    T = total timesteps of the run

ε_t is computed once per iteration, after the rollout and before the optimisation epochs, and held fixed
during that update. Progress past the budget (the last rollout may overshoot T when T is not a
multiple of the batch) counts as t = T.

Only the moving-average strategy has state: a window of recently observed policy-change sizes. It is fed by
`observe()` after each update and saved and restored with `state_dict()` / `load_state_dict()`.

`make_clip_schedule(args)` builds the strategy that `args.clip_schedule` names from the run's settings (ppo_clip.Args:
clip_init, clip_end, clip_alpha, clip_window, clip_lower, clip_upper), through the SCHEDULES registry. Args checks
each parameter's range; what no single parameter says raises `ValueError` here, with a message that names the
command-line flags of `ppo_clip.py`: an unknown strategy, or settings that hold a strategy's ε_t at one value for the
whole run (zshape's ε_end = ε0, movavg's ε_lb >= ε_ub, ...), which would be PPO with a constant ε under another name.

A new strategy is a subclass of ClipSchedule with `_at(fraction)` (and `from_settings` if it reads more than ε0, and
`constant_because` if some of its settings hold ε_t constant), registered in SCHEDULES: the flag --clip-schedule then
offers it (README, "Changing the method").
"""

from __future__ import annotations

import math
from collections import deque


class Floor:
    """A default lower end of ε that follows ε0: min(cap, ε0/2), below ε0 at any ε0 (FLOOR is the one in use)."""

    def __init__(self, cap: float):
        self.cap = cap

    def of(self, clip_init: float) -> float:
        return min(self.cap, clip_init / 2)

    def __str__(self):
        return f"min({self.cap:g}, ε0/2)"


def shown(default: float | Floor) -> str:
    """A default as --help writes it: a number, or a Floor's rule."""
    return str(default) if isinstance(default, Floor) else f"{default:g}"


# zshape's ε_end and movavg's ε_lb where --clip-end / --clip-lower are not given: the study's 0.1 on each of its tasks
# (ε0 0.2 or 0.4). A fixed 0.1 would hold ε at ε0 where ε0 = 0.1 (Walker2d-v5, HalfCheetah-v5): zshape would fall
# from ε0 to ε0, and movavg's ε_lb would meet its ε_ub.
FLOOR = Floor(0.1)


class ClipSchedule:
    """ε_t as a function of progress. Subclasses implement `_at(fraction)` with fraction = t/T in [0, 1]."""

    def __init__(self, clip_init: float):
        self.clip_init = clip_init

    @classmethod
    def from_settings(cls, args) -> ClipSchedule:
        """The strategy with the run's parameters (the fields of ppo_clip.Args that it reads)."""
        return cls(args.clip_init)

    def value(self, global_step: int, total_timesteps: int) -> float:
        """ε for the update that follows a rollout ending at `global_step` of `total_timesteps`."""
        return self._at(min(global_step / total_timesteps, 1.0))

    def _at(self, fraction: float) -> float:
        raise NotImplementedError

    def constant_because(self) -> tuple[str, str] | None:
        """Where these settings hold ε_t at one value for the whole run: (the settings that do, naming their flags;
        what the flags must be instead). make_clip_schedule refuses such a run. None: ε_t moves (or is meant not to)."""
        return None

    def observe(self, ratio_deviation: float) -> None:
        """Called after each update with the size of its policy change, mean |r − 1|; only movavg uses it."""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Stateless strategies have nothing to restore."""


class ConstantClip(ClipSchedule):
    """ε_t = ε0 (the article's Eq. 5): the PPO-Clip of Schulman et al. (2017)."""

    def _at(self, fraction):
        return self.clip_init


class DecayingClip(ClipSchedule):
    """A strategy that falls from ε0 towards a final ε_end (--clip-end); subclasses give the curve, `_at`."""

    default_clip_end: float | Floor = 0.0  # ε_end where --clip-end is not given (a Floor: from ε0)

    def __init__(self, clip_init, clip_end):
        super().__init__(clip_init)
        self.clip_end = clip_end

    @classmethod
    def from_settings(cls, args):
        return cls(args.clip_init, cls.clip_end_of(args))

    @classmethod
    def clip_end_of(cls, args) -> float:
        """ε_end: --clip-end, or this strategy's default_clip_end when it is not given."""
        if args.clip_end is not None:
            return args.clip_end
        default = cls.default_clip_end
        return default.of(args.clip_init) if isinstance(default, Floor) else default

    def constant_because(self):
        # A curve from ε0 to ε_end is flat where the two meet.
        if self.clip_end == self.clip_init:
            return (f"--clip-end {self.clip_end:g} = --clip-init {self.clip_init:g}",
                    f"--clip-end (default: {shown(self.default_clip_end)}) must differ from --clip-init")
        return None


class FlooredClip(DecayingClip):
    """A DecayingClip whose curve falls from ε0 and is floored at ε_end, max(curve, ε_end): linear and exponential."""

    def constant_because(self):
        # The curve never rises above ε0: from ε_end = ε0 up, the floor is all there is.
        if self.clip_end >= self.clip_init:
            return (f"--clip-end {self.clip_end:g} >= --clip-init {self.clip_init:g}",
                    f"--clip-end (default: {shown(self.default_clip_end)}) must be below --clip-init")
        return None


class LinearClip(FlooredClip):
    """ε_t = max(ε0 · (T − t)/T, ε_end) (the article's Eq. 6, with ε_end = 0)."""

    def _at(self, fraction):
        return max(self.clip_init * (1.0 - fraction), self.clip_end)


class ExponentialClip(FlooredClip):
    """ε_t = max(α^(100·t/T) · ε0, ε_end) (the article's Eq. 7): ε shrinks by a factor α every 1% of the run."""

    def __init__(self, clip_init, clip_end, alpha):
        super().__init__(clip_init, clip_end)
        self.alpha = alpha

    @classmethod
    def from_settings(cls, args):
        return cls(args.clip_init, cls.clip_end_of(args), args.clip_alpha)

    def _at(self, fraction):
        return max(self.alpha ** (100.0 * fraction) * self.clip_init, self.clip_end)

    def constant_because(self):
        if self.alpha == 1:
            return f"--clip-alpha {self.alpha:g}", "--clip-alpha must be below 1"
        return super().constant_because()


class ZShapeClip(DecayingClip):
    """ε_t = ε_end + (ε0 − ε_end) / (1 + exp(10·(t − T/2)/(T/2))): a falling logistic curve.

    It starts at ≈ε0, passes (ε0 + ε_end)/2 at t = T/2 and ends at ≈ε_end. The article prints (its Eq. 8)
    ε0 + ε_T / (1 + e^…), which would start at ε0 + ε_T and end at ε0, contradicting its own text (the curve
    "starts slowly decaying from an initial value ϵ_0 [...] and finally converges to a final value of ϵ_T");
    the authors' code computes the form used here.
    """

    default_clip_end = FLOOR

    def _at(self, fraction):
        # (t − T/2) / (T/2) = 2·t/T − 1
        return self.clip_end + (self.clip_init - self.clip_end) / (1.0 + math.exp(10.0 * (2.0 * fraction - 1.0)))


class MovingAverageClip(ClipSchedule):
    """ε_t = min(max(mean(window), ε_lb), ε_ub), the window holding the last n observed policy-change sizes.

    The window starts as n copies of ε0. After each update it receives the mean of |r − 1| (before clipping)
    over the update's last minibatch, as the authors' code computes it (--clip-feed last-epoch: over its last
    epoch, the same quantity with less noise). The article's Eq. 9 reads as if the window held "the last n clipping
    values, whose average is the current clipping range": averaging past ε values themselves would never move.
    """

    def __init__(self, clip_init, window, lower, upper):
        super().__init__(clip_init)
        self.lower = lower
        self.upper = upper
        self.window = deque([clip_init] * window, maxlen=window)

    @classmethod
    def from_settings(cls, args):
        lower = FLOOR.of(args.clip_init) if args.clip_lower is None else args.clip_lower
        upper = args.clip_init if args.clip_upper is None else args.clip_upper  # ε_ub defaults to ε0
        return cls(args.clip_init, int(args.clip_window), lower, upper)

    def _at(self, fraction):
        return min(max(sum(self.window) / len(self.window), self.lower), self.upper)

    def constant_because(self):
        # min(max(mean, ε_lb), ε_ub) is ε_ub whatever the mean once ε_lb >= ε_ub.
        if self.lower >= self.upper:
            return (f"--clip-lower {self.lower:g} >= --clip-upper {self.upper:g}",
                    f"--clip-lower (default: {FLOOR}) must be below --clip-upper (default: --clip-init)")
        return None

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


SCHEDULES = {"constant": ConstantClip, "linear": LinearClip, "exponential": ExponentialClip, "zshape": ZShapeClip,
             "movavg": MovingAverageClip}


def clip_end_help() -> str:
    """--clip-end's help line: the registered strategies that read it (DecayingClip's) and their default ε_end."""
    defaults = {name: cls.default_clip_end for name, cls in SCHEDULES.items() if issubclass(cls, DecayingClip)}
    usual = DecayingClip.default_clip_end
    others = "".join(f"; {name} {shown(value)}" for name, value in defaults.items() if value != usual)
    return f"{', '.join(defaults)}: final ε_end (default: {shown(usual)}{others})"


def make_clip_schedule(args) -> ClipSchedule:
    """The strategy `args.clip_schedule` with the run's parameters (ValueError naming the flag). Each parameter's
    range is checked where it is declared, by ppo_clip.Args; what is left is what no single setting says: the
    strategy, and settings that hold its ε_t constant (its constant_because), a run that --clip-schedule constant makes
    under its own name."""
    if args.clip_schedule not in SCHEDULES:
        raise ValueError(f"--clip-schedule must be one of {', '.join(SCHEDULES)}; got {args.clip_schedule!r}")
    schedule = SCHEDULES[args.clip_schedule].from_settings(args)
    constant = schedule.constant_because()
    if constant is not None:
        settings, allowed = constant
        clip_range = schedule.value(0, 1)
        raise ValueError(f"--clip-schedule {args.clip_schedule} with {settings} would be constant: PPO with a constant "
                         f"ε of {clip_range:g} (use --clip-schedule constant --clip-init {clip_range:g}); {allowed}")
    return schedule
