"""tiwm_data: nuPlan logs or a seeded synthetic city -> typed Parquet shards -> BEV rasters."""

__version__ = "0.1.0"
