"""Files on disk: safe paths, locks, the shard schema, atomic writers and integrity checks."""
