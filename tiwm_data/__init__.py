"""tiwm_data: nuPlan logs or a seeded synthetic city -> typed Parquet shards -> BEV rasters.

    from tiwm_data import open_dataset, RasterSampleDataset
"""

from typing import Any

from tiwm_data.dataset import open_dataset
from tiwm_data.version import __version__

__all__ = ["RasterSampleDataset", "__version__", "open_dataset"]


def __getattr__(name: str) -> Any:
    # The PyTorch Dataset is imported on first use, so that `import tiwm_data` does not load torch.
    if name == "RasterSampleDataset":
        from tiwm_data.loaders import RasterSampleDataset

        return RasterSampleDataset
    raise AttributeError(f"module 'tiwm_data' has no attribute {name!r}")
