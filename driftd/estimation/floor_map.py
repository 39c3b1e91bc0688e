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
  everywhere. A node's weight decays with the time since it was last learnt (``stale_s``, on the map's own clock,
  the last sample's time), so a stale value shrinks to 0 too. Every value is clipped to +/-``clip_rad_s``.
- At most ``max_cells`` nodes: beyond it a new node is not created (counted in ``full``).
- Pure and deterministic: state changes only in ``learn`` and ``reset``, so a replay rebuilds it bit for bit.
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
    """Grid nodes ``(i, j)`` at ``(i, j) * cell_m``, each ``[mean_rad_s, weight, t_ns, var_rad2_s2]``. Mutable; one
    per core."""

    __slots__ = ("_inv_cell", "cells", "full", "mean_rad_s", "noise_var", "p", "samples", "signal_var", "t_ns")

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
        self.mean_rad_s = 0.0
        self.samples = 0
        self.signal_var = 0.0  # tau^2: the variance of the error from place to place (0: nothing to learn)
        self.noise_var = 0.0  # sigma^2: one sample's variance about its node's mean

    def _nodes(self, x_m: float, y_m: float) -> tuple[int, int, float, float]:
        gx, gy = x_m * self._inv_cell, y_m * self._inv_cell
        i, j = math.floor(gx), math.floor(gy)
        return i, j, gx - i, gy - j

    def learn(self, t_ns: int, x_m: float, y_m: float, sample_rad_s: float) -> None:
        """One turn-rate error sample (rad/s) at ground (x_m, y_m) at ``t_ns`` (non-decreasing)."""
        p = self.p
        dt_s = 0.0 if self.t_ns is None else (t_ns - self.t_ns) * 1e-9
        self.t_ns = t_ns
        self.samples += 1
        # the slow mean: a growing average until mean_tau_s is reached, then an exponential one
        self.mean_rad_s += max(1.0 / self.samples, min(dt_s / p.mean_tau_s, 1.0)) * (sample_rad_s - self.mean_rad_s)
        s = sample_rad_s - self.mean_rad_s
        i, j, fx, fy = self._nodes(x_m, y_m)
        for key, w in (((i, j), (1 - fx) * (1 - fy)), ((i + 1, j), fx * (1 - fy)),
                       ((i, j + 1), (1 - fx) * fy), ((i + 1, j + 1), fx * fy)):
            if w <= 0.0:
                continue
            cell = self.cells.get(key)
            if cell is None:
                if len(self.cells) >= p.max_cells:
                    self.full += 1
                    continue
                cell = self.cells[key] = [0.0, 0.0, t_ns, 0.0]
            weight = min(self._decayed(cell) + w, p.memory_samples)
            g = w / weight
            d = s - cell[0]
            cell[0] = min(max(cell[0] + g * d, -p.clip_rad_s), p.clip_rad_s)
            cell[1] = weight
            cell[2] = t_ns
            cell[3] = (1.0 - g) * (cell[3] + g * d * d)  # the weighted running variance (West's update)
        if self.samples % p.refit_samples == 0:
            self._refit()

    def _refit(self) -> None:
        """The shrinkage's two variances from the nodes with ``min_weight`` samples or more (empirical Bayes):
        sigma^2 their samples' mean variance, tau^2 = mean(m^2 - sigma^2 / W) less ``shrink_k`` of its standard
        error (nodes share samples with their neighbours: counted as a quarter each), at least 0."""
        nodes = [(c[0], self._decayed(c), c[3]) for c in self.cells.values()]
        nodes = [n for n in nodes if n[1] >= self.p.min_weight]
        if len(nodes) < 8:
            self.signal_var = 0.0
            return
        total_w = sum(n[1] for n in nodes)
        self.noise_var = sum(n[1] * n[2] for n in nodes) / total_w
        se2 = [self.noise_var / n[1] for n in nodes]
        excess = sum(n[0] * n[0] for n in nodes) / len(nodes) - sum(se2) / len(se2)
        margin = self.p.shrink_k * math.sqrt(8.0 / len(nodes)) * sum(se2) / len(se2)
        self.signal_var = max(excess - margin, 0.0)

    def _decayed(self, cell: list[float]) -> float:
        """The node's weight after the time since it was learnt, on the map's clock."""
        assert self.t_ns is not None
        age_s = (self.t_ns - cell[2]) * 1e-9
        return cell[1] if age_s <= 0.0 else cell[1] * math.exp(-age_s / self.p.stale_s)

    def at(self, x_m: float, y_m: float) -> float:
        """The learnt turn-rate error (rad/s) at ground (x_m, y_m); 0 where nothing was learnt.

        The bilinear read m = sum w_k m_k of the four nodes, shrunk by its own standard error (the Wiener weight
        tau^2 / (tau^2 + se^2), se^2 = sigma^2 sum w_k^2 / W_k): where little was learnt it reads ~0."""
        tau2 = self.signal_var
        if tau2 <= 0.0:
            return 0.0
        i, j, fx, fy = self._nodes(x_m, y_m)
        get = self.cells.get
        m = 0.0
        info = 0.0  # sum w_k^2 / W_k: se^2 / sigma^2
        for key, w in (((i, j), (1 - fx) * (1 - fy)), ((i + 1, j), fx * (1 - fy)),
                       ((i, j + 1), (1 - fx) * fy), ((i + 1, j + 1), fx * fy)):
            cell = get(key)
            if cell is None:
                continue
            weight = self._decayed(cell)
            if weight <= 0.0:
                continue
            m += w * cell[0]
            info += w * w / weight
        if info == 0.0:
            return 0.0
        v = m * tau2 / (tau2 + self.noise_var * info)
        return min(max(v, -self.p.clip_rad_s), self.p.clip_rad_s)
