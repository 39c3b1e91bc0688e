"""Fixtures for the vision tests: a clean and a noisy renderer (helpers: tests/vision/vision_kit.py)."""

from __future__ import annotations

import numpy as np
import pytest

from hal.sim.render import BarrelRenderer, RenderParams


@pytest.fixture(scope="session")
def clean_renderer() -> BarrelRenderer:
    return BarrelRenderer()


@pytest.fixture(scope="session")
def noisy_renderer() -> BarrelRenderer:
    return BarrelRenderer(params=RenderParams(image_noise_sigma=4.0, depth_subpixel_px=0.08, depth_hole_prob=0.02),
                          rng=np.random.default_rng(7))
