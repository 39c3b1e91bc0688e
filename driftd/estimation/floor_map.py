"""A learned, floor-fixed map of the tyre model's turn-rate error (``[estimator] floor_map``).

Why: grip that varies around the floor (a patch every ~0.5 s at drift speed) makes the nominal tyre model's
cross-track force wrong by a different amount at every place. br, the filter's turn-rate error state, follows that
change with a lag, and the lap-learning controller turns the estimate's periodic error into the truth's
(docs/estimation.md "A floor map of the force error"). The error is fixed to the floor, so the car meets it again on
every lap: this map learns it pass after pass and the prediction takes it as an input, so br only carries the rest.

Contract:
- A sample is the turn-rate error the accelerometer sees at once (rad/s: the specific force across the velocity
  less the tyre model's and the bias, over the speed) at the car's ground position (m, the estimator's frame).
- :meth:`FloorMap.learn` takes it less its slow mean (``mean_tau_s``): a constant error is br's (it costs the filter
  nothing), only the part that varies with the place is the map's. It is spread bilinearly over the four grid nodes
  around the position, each node a running mean over at most ``memory_samples`` samples.
- :meth:`FloorMap.at` is the bilinear read of the nodes, shrunk towards 0 by its standard error with the Wiener
  weight tau^2 / (tau^2 + se^2). Both variances are fitted from the map itself every ``refit_samples`` samples
  (empirical Bayes): sigma^2 the samples' variance about their node's mean, tau^2 the node means' variance beyond
  their noise, less ``shrink_k`` of its standard error. A floor with nothing to learn has tau^2 = 0 and reads 0
  everywhere. Every node's weight decays with time (``stale_s``, swept at each refit on the map's own clock, the last
  sample's time), so a place not driven for long shrinks to 0 and is then dropped. Values are clipped to
  +/-``clip_rad_s``.
- At most ``max_cells`` nodes: beyond it a new node is not created (counted in ``full``).
- Pure and deterministic: state changes only in ``learn`` and ``reset``, so a replay rebuilds it bit for bit; a read
  (4 dict look-ups, no exp) is cheap enough for every prediction step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class FloorMapParams:
    """The map's settings (from ``EstimatorParams.floor_map_*``; docs there)."""

    cell_m: float = 0.35
    max_cells: int = 20000
    memory_samples: float = 1000.0
    stale_s: float = 60.0
    mean_tau_s: float = 20.0
    shrink_k: float = 0.5
    clip_rad_s: float = 0.5
    min_weight: float = 10.0  # nodes with fewer samples do not count in the signal's variance
    refit_samples: int = 100  # the shrinkage is refitted every this many samples


class FloorMap:
    """Grid nodes ``(i, j)`` at ``(i, j) * cell_m``, each ``[mean_rad_s, weight, var_rad2_s2]``. Mutable; one per
    core."""

    __slots__ = ("_inv_cell", "_swept_ns", "cells", "full", "mean_rad_s", "noise_var", "p", "samples", "signal_var",
                 "t_ns")

    def __init__(self, p: FloorMapParams) -> None:
        self.p = p
        self._inv_cell = 1.0 / p.cell_m
        self.cells: dict[tuple[int, int], list[float]] = {}
        self.full = 0
        self.reset()

    def reset(self) -> None:
        """Forget everything learnt (the filter restarted: its positions may have been wrong)."""
        self.cells.clear()
        self.t_ns: int | None = None
        self._swept_ns = 0
        self.mean_rad_s = 0.0
        self.samples = 0
        self.signal_var = 0.0  # tau^2: the variance of the error from place to place (0: nothing to learn)
        self.noise_var = 0.0  # sigma^2: one sample's variance about its node's mean

    def _nodes(self, x_m: float, y_m: float) -> tuple[tuple[tuple[int, int], float], ...]:
        """The four grid nodes around (x_m, y_m) and their bilinear weights."""
        gx, gy = x_m * self._inv_cell, y_m * self._inv_cell
        i, j = math.floor(gx), math.floor(gy)
        fx, fy = gx - i, gy - j
        return (((i, j), (1.0 - fx) * (1.0 - fy)), ((i + 1, j), fx * (1.0 - fy)),
                ((i, j + 1), (1.0 - fx) * fy), ((i + 1, j + 1), fx * fy))

    def learn(self, t_ns: int, x_m: float, y_m: float, sample_rad_s: float) -> None:
        """One turn-rate error sample (rad/s) at ground (x_m, y_m) at ``t_ns`` (non-decreasing)."""
        p = self.p
        if self.t_ns is None:
            self._swept_ns = t_ns
        dt_s = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        self.samples += 1
        # the slow mean: a growing average until mean_tau_s is reached, then an exponential one
        self.mean_rad_s += max(1.0 / self.samples, min(dt_s / p.mean_tau_s, 1.0)) * (sample_rad_s - self.mean_rad_s)
        s = sample_rad_s - self.mean_rad_s
        cells, clip = self.cells, p.clip_rad_s
        for key, w in self._nodes(x_m, y_m):
            if w <= 0.0:
                continue
            cell = cells.get(key)
            if cell is None:
                if len(cells) >= p.max_cells:
                    self.full += 1
                    continue
                cell = cells[key] = [0.0, 0.0, 0.0]
            weight = min(cell[1] + w, p.memory_samples)
            g = w / weight
            d = s - cell[0]
            cell[0] = min(max(cell[0] + g * d, -clip), clip)
            cell[1] = weight
            cell[2] = (1.0 - g) * (cell[2] + g * d * d)  # the weighted running variance (West's update)
        if self.samples % p.refit_samples == 0:
            self._sweep(t_ns)
            self._refit()

    def _sweep(self, t_ns: int) -> None:
        """Every node's weight decays by the time since the last sweep (``stale_s``); a node with almost nothing
        left is dropped (its read is ~0 anyway), which also frees the memory of places no longer driven."""
        decay = math.exp(-(t_ns - self._swept_ns) * 1e-9 / self.p.stale_s)
        self._swept_ns = t_ns
        gone = []
        for key, cell in self.cells.items():
            cell[1] *= decay
            if cell[1] < 1e-3:
                gone.append(key)
        for key in gone:
            del self.cells[key]

    def _refit(self) -> None:
        """The shrinkage's two variances from the nodes with ``min_weight`` samples or more (empirical Bayes):
        sigma^2 their samples' mean variance, tau^2 = mean(m^2 - sigma^2 / W) less ``shrink_k`` of its standard
        error (nodes share samples with their neighbours: counted as a quarter each), at least 0."""
        nodes = [c for c in self.cells.values() if c[1] >= self.p.min_weight]
        if len(nodes) < 8:
            self.signal_var = 0.0
            return
        self.noise_var = sum(c[1] * c[2] for c in nodes) / sum(c[1] for c in nodes)
        se2 = self.noise_var * sum(1.0 / c[1] for c in nodes) / len(nodes)
        excess = sum(c[0] * c[0] for c in nodes) / len(nodes) - se2
        self.signal_var = max(excess - self.p.shrink_k * math.sqrt(8.0 / len(nodes)) * se2, 0.0)

    def at(self, x_m: float, y_m: float) -> float:
        """The learnt turn-rate error (rad/s) at ground (x_m, y_m); 0 where nothing was learnt.

        The bilinear read m = sum w_k m_k of the four nodes, shrunk by its own standard error (the Wiener weight
        tau^2 / (tau^2 + se^2), se^2 = sigma^2 sum w_k^2 / W_k): where little was learnt it reads ~0."""
        tau2 = self.signal_var
        if tau2 <= 0.0:
            return 0.0
        get = self.cells.get
        m = info = 0.0  # info: sum w_k^2 / W_k, i.e. se^2 / sigma^2
        for key, w in self._nodes(x_m, y_m):
            cell = get(key)
            if cell is not None:
                m += w * cell[0]
                info += w * w / cell[1]
        if info == 0.0:
            return 0.0
        v = m * tau2 / (tau2 + self.noise_var * info)
        return min(max(v, -self.p.clip_rad_s), self.p.clip_rad_s)
