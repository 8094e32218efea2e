"""The versioned shard schemas, one JSON file per table (installed as `tiwm_data.schemas`)."""
