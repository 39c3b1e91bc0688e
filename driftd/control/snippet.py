"""The feed-forward of a solved steady drift as a TOML snippet (``driftd equilibrium``'s output): ``[controller]``
``delta_ff_rad`` / ``omega_ff_rad_s``, with the operating point and its stability as comments."""

from __future__ import annotations

from typing import Any


def feedforward_toml(eq: Any, radius_m: float, beta_rad: float, source: str) -> str:
    """``eq``: hal.vehicle.equilibrium's solution for the ``[vehicle]`` of config ``source``. The values are what a
    controller built without a model uses; the daemon solves the same point itself from ``[vehicle]``."""
    eig = ", ".join(f"{e.real:.3f}{e.imag:+.3f}j" for e in eq.eigenvalues)
    return "\n".join((
        f"# driftd equilibrium: the steady drift of [vehicle] in {source} at radius_m = {radius_m:g}, "
        f"beta_rad = {beta_rad:g}",
        f"# speed_m_s = {eq.speed_m_s:.4f}, yaw_rate_rad_s = {eq.yaw_rate_rad_s:.4f}, "
        f"stable = {'true' if eq.stable else 'false'}, residual = {eq.residual:.2e}",
        f"# eigenvalues: {eig}",
        "# driftd run solves this itself from [vehicle]; [controller] uses these only without a model.",
        "[controller]",
        f"delta_ff_rad = {eq.delta_ff_rad:.5f}",
        f"omega_ff_rad_s = {eq.omega_ff_rad_s:.3f}",
    ))
