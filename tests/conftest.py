"""Fixtures shared by the training, baseline and ablation tests (built at test time, never committed)."""

from __future__ import annotations

from pathlib import Path

import pytest
from factories import synthetic_nuplan_scenario, write_nuplan_root

from tiwm_data.build.builder import build_dataset
from tiwm_data.dataset.scenario import Scenario
from tiwm_data.raster.cache import build_raster_cache
from tiwm_data.raster.config import RasterConfig
from tiwm_data.synthetic.config import SyntheticConfig
from tiwm_data.synthetic.source import SyntheticSource


@pytest.fixture(scope="session")
def small_synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """10 synthetic scenarios (128 train and 32 val samples) with a tiwm6 raster cache. Read only."""
    out = tmp_path_factory.mktemp("small-synth") / "synth"
    config = SyntheticConfig(num_scenarios=10, logs_per_part=1, val_every_n_logs=2)
    build_dataset(SyntheticSource(config), out, executor="sequential", progress=False)
    build_raster_cache(out, RasterConfig(), executor="sequential", progress=False)
    return out


@pytest.fixture(scope="session")
def nuplan_scenario() -> Scenario:
    """The synthetic scenario the nuPlan fixtures are written from."""
    return synthetic_nuplan_scenario()


@pytest.fixture(scope="session")
def nuplan_root(nuplan_scenario: Scenario, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A nuPlan tree (no export markers) with one log and its map. Read only: tests that change it copy it."""
    root = tmp_path_factory.mktemp("nuplan") / "nuplan-v1.1"
    write_nuplan_root(root, nuplan_scenario)
    return root
