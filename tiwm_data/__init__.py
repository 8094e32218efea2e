"""tiwm_data: nuPlan logs or a seeded synthetic city -> typed Parquet shards -> BEV rasters -> samples.

Every name lives in one module; the layers and what each folder holds are in docs/architecture.md.
"""
