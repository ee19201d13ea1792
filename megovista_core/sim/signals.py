"""C²-smooth scalar signals with analytic first and second derivatives.

``MinJerkPath`` joins waypoints with quintic minimum-jerk segments (zero velocity and
acceleration at every knot, hence C² everywhere); ``SineSum`` adds smooth oscillation.
Both evaluate vectorised over time arrays (seconds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


@dataclass(frozen=True)
class MinJerkPath:
    """Piecewise minimum-jerk interpolation of ``values`` at strictly increasing ``times``.

    Before the first knot and after the last the signal holds its end value.
    """

    times: Array
    values: Array

    def _seg(self, t: Array) -> tuple[Array, Array, Array, Array]:
        t = np.asarray(t, dtype=np.float64)
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        t0, t1 = self.times[i], self.times[i + 1]
        T = t1 - t0
        s = np.clip((t - t0) / T, 0.0, 1.0)
        extra = (1,) * (np.ndim(self.values) - 1)  # vector-valued paths broadcast over samples
        d = self.values[i + 1] - self.values[i]
        return s.reshape(s.shape + extra), T.reshape(T.shape + extra), d, self.values[i]

    def value(self, t: Array) -> Array:
        s, _, d, v0 = self._seg(t)
        return v0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)

    def d1(self, t: Array) -> Array:
        s, T, d, _ = self._seg(t)
        inside = (s > 0) & (s < 1)
        return np.where(inside, d * (30 * s**2 - 60 * s**3 + 30 * s**4) / T, 0.0)

    def d2(self, t: Array) -> Array:
        s, T, d, _ = self._seg(t)
        inside = (s > 0) & (s < 1)
        return np.where(inside, d * (60 * s - 180 * s**2 + 120 * s**3) / T**2, 0.0)


@dataclass(frozen=True)
class SineSum:
    """``Σ a_k sin(2π f_k t + φ_k)``."""

    amplitudes: Array
    frequencies_hz: Array
    phases: Array

    def value(self, t: Array) -> Array:
        t = np.asarray(t, dtype=np.float64)[..., None]
        return (self.amplitudes * np.sin(2 * np.pi * self.frequencies_hz * t + self.phases)).sum(-1)

    def d1(self, t: Array) -> Array:
        t = np.asarray(t, dtype=np.float64)[..., None]
        w = 2 * np.pi * self.frequencies_hz
        return (self.amplitudes * w * np.cos(w * t + self.phases)).sum(-1)

    def d2(self, t: Array) -> Array:
        t = np.asarray(t, dtype=np.float64)[..., None]
        w = 2 * np.pi * self.frequencies_hz
        return (-self.amplitudes * w * w * np.sin(w * t + self.phases)).sum(-1)

    @staticmethod
    def random(rng: np.random.Generator, n: int, amplitude: float, fmin: float,
               fmax: float) -> "SineSum":
        """``n`` components with amplitudes summing to about ``amplitude``."""
        a = rng.uniform(0.5, 1.0, n)
        a *= amplitude / a.sum()
        return SineSum(a, rng.uniform(fmin, fmax, n), rng.uniform(0, 2 * np.pi, n))


@dataclass(frozen=True)
class Signal:
    """Sum of a minimum-jerk path and sines."""

    path: MinJerkPath
    sines: SineSum | None = None

    def value(self, t: Array) -> Array:
        v = self.path.value(t)
        return v + self.sines.value(t) if self.sines is not None else v

    def d1(self, t: Array) -> Array:
        v = self.path.d1(t)
        return v + self.sines.d1(t) if self.sines is not None else v

    def d2(self, t: Array) -> Array:
        v = self.path.d2(t)
        return v + self.sines.d2(t) if self.sines is not None else v


def random_sweeps(rng: np.random.Generator, duration: float, lo: float, hi: float,
                  speed_range: tuple[float, float], hold_range: tuple[float, float],
                  start: float = 0.0, burst_prob: float = 0.0,
                  burst_speed: float | None = None, t_start: float = -1.0) -> MinJerkPath:
    """Waypoints of hold-then-sweep motion (a head turning and pausing).

    Args:
        rng: random generator.
        duration: seconds to cover (from ``t_start``; one extra segment is added).
        lo, hi: value range of the targets.
        speed_range: peak speed of a sweep (units/s), uniform.
        hold_range: pause between sweeps, seconds, uniform.
        start: the first value.
        burst_prob: chance that a sweep is a burst at ``burst_speed`` peak speed.
        burst_speed: peak speed of bursts.
        t_start: time of the first knot.

    Returns:
        The path; min-jerk peak speed is 1.875 × amplitude / segment duration.
    """
    times = [t_start]
    values = [start]
    t = t_start
    v = start
    while t < duration + 1.0:
        hold = rng.uniform(*hold_range)
        t += hold
        times.append(t)
        values.append(v)
        target = rng.uniform(lo, hi)
        if abs(target - v) < 0.15 * (hi - lo):
            target = lo + hi - target if abs(lo + hi - target - v) > abs(target - v) else target
        speed = rng.uniform(*speed_range)
        if burst_speed is not None and rng.random() < burst_prob:
            speed = burst_speed
        seg = max(1.875 * abs(target - v) / speed, 0.15)
        t += seg
        v = target
        times.append(t)
        values.append(v)
    return MinJerkPath(np.asarray(times), np.asarray(values))
