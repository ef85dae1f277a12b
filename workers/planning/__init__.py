"""Planning pipelines: perception, parameter estimation, action search, sessions."""
