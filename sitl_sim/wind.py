"""Wind for a fleet: a steady wind plus seeded gusts, one independent gust history per vehicle.

Gusts are a sum of sinusoids whose amplitudes follow a Dryden-like spectrum (flat below
1 / (2 pi GUST_TIME_S), falling as 1/f^2 above) and whose frequencies and phases come from the seed.
A sum of sinusoids makes sample(t) a pure function of t: the same seed gives the same wind
however often and in whatever order it is sampled, which a filtered-noise process cannot.
"""

from __future__ import annotations

import numpy as np

N_COMPONENTS = 16  # per vehicle and axis: enough that the gusts do not look periodic
F_MIN_HZ, F_MAX_HZ = 0.01, 1.0  # slow drifts up to what a 1.5 kg quad still feels as a push
GUST_TIME_S = 3.0  # Dryden L/V: a 30 m turbulence scale carried past at ~10 m/s
VERTICAL_RATIO = 0.5  # near the ground vertical gusts are weaker than horizontal ones


class Wind:
    """Air velocity (N, 3) NED, m/s, for n vehicles: the mean wind blows *from* from_dir_deg."""

    def __init__(self, n: int, mean_speed: float, from_dir_deg: float, gust_strength: float, seed: int):
        if mean_speed < 0 or gust_strength < 0:
            raise ValueError("wind speeds must be non-negative")
        self.n = n
        heading = np.radians(from_dir_deg)
        # the air moves towards the opposite of where it comes from
        self.mean = np.array([-np.cos(heading), -np.sin(heading), 0.0]) * mean_speed
        self.gust_strength = gust_strength

        rng = np.random.default_rng(seed)
        edges = np.geomspace(F_MIN_HZ, F_MAX_HZ, N_COMPONENTS + 1)
        # one frequency drawn inside each band, per vehicle and axis, so vehicles decorrelate
        freq = edges[:-1] + (edges[1:] - edges[:-1]) * rng.random((n, 3, N_COMPONENTS))
        self._omega = 2.0 * np.pi * freq
        self._phase = rng.uniform(0.0, 2.0 * np.pi, (n, 3, N_COMPONENTS))
        psd = 1.0 / (1.0 + (GUST_TIME_S * self._omega) ** 2)
        power = psd * np.diff(edges)  # per-band power; shape (n, 3, K) after broadcasting
        # scale so each axis has standard deviation sigma (a sinusoid of amplitude a has variance a^2 / 2)
        amp = np.sqrt(2.0 * power / power.sum(axis=2, keepdims=True))
        sigma = gust_strength * np.array([1.0, 1.0, VERTICAL_RATIO])
        self._amp = amp * sigma[None, :, None]

    def sample(self, t: float) -> np.ndarray:
        """(N, 3) air velocity NED at time t, s."""
        out = np.broadcast_to(self.mean, (self.n, 3)).copy()
        if self.gust_strength > 0.0:
            out += (self._amp * np.sin(self._omega * t + self._phase)).sum(axis=2)
        return out
