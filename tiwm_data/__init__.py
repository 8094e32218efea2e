"""tiwm_data: nuPlan logs or a seeded synthetic city -> typed Parquet shards -> BEV rasters.

    from tiwm_data import open_dataset, RasterSampleDataset
"""

from typing import Any

__version__ = "0.1.0"  # before the imports below: tiwm_data.dataset reads it

from tiwm_data.dataset import open_dataset  # noqa: E402
__all__ = ["RasterSampleDataset", "open_dataset"]


def __getattr__(name: str) -> Any:
    # The PyTorch Dataset is imported on first use, so that `import tiwm_data` does not load torch.
    if name == "RasterSampleDataset":
        from tiwm_data.loaders import RasterSampleDataset

        return RasterSampleDataset
    raise AttributeError(f"module 'tiwm_data' has no attribute {name!r}")
