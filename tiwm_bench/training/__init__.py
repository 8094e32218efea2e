"""Training: one TIWM variant's run and its parts (process group, data, resume, epoch), and the MLP baseline."""
