"""Building a dataset: the source registry and the build that writes shards part by part."""
