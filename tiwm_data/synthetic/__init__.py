"""Seeded procedural city: road network, signals, traffic simulation, scenario mining."""
