"""Bench foundation: registries, labels, seeding, run directories and checkpoint files."""
