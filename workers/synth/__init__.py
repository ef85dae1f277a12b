"""Synthetic scenes and DLO data for demos, tests and training."""
