"""Training CLIs that need the data generators."""
