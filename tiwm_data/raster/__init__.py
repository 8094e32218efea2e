"""BEV rasters: their frozen config (`config`), the rasterizer (`rasterize`) and the Parquet raster cache
(`cache_format`: its layout, encodings and reader; `cache`: building it).

    from tiwm_data.raster import RasterConfig, ScenarioRasterizer

The names below are loaded on first use: `config` sits in the lowest layer (the dataset reads it), while
`rasterize` and `cache` sit above the dataset, so importing them here eagerly would be a cycle.
"""

from typing import Any

__all__ = ["RasterConfig", "ScenarioRasterizer", "build_raster_cache", "pixel_from_ego", "rasterize_frame"]

_HOMES = {"RasterConfig": "config", "ScenarioRasterizer": "rasterize", "pixel_from_ego": "rasterize",
          "rasterize_frame": "rasterize", "build_raster_cache": "cache"}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        from importlib import import_module

        return getattr(import_module(f"tiwm_data.raster.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'tiwm_data.raster' has no attribute {name!r}")
