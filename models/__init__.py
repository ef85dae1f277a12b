"""DLO models: analytical mass-spring simulator, dynamics network, corrector CNN.

Imports nothing of ours.
"""
