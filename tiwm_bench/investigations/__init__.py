"""What the investigation scripts (scripts/investigations/) share: grouping samples by what the crop shows."""
