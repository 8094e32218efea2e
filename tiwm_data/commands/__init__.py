"""What the `tiwm-data` commands do beyond parsing: info, show, validate and one-line errors."""
