"""The scenario model: in-memory scenarios, their Parquet tables, the dataset directory and its samples."""
