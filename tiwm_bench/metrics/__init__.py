"""Open-loop metrics as pure numpy functions: displacement errors and collision rates."""
