"""The versioned shard schemas, one JSON file per table (package data of `tiwm_data.storage.schemas`)."""
