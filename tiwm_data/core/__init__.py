"""Foundation: errors, config checks, constants, geometry, boxes and version, known to every layer."""
