"""DLO models: analytical mass-spring simulator, dynamics network, corrector CNN, and the
primitives they and the workers share (polylines, shapes, checkpoints).

Imports nothing of ours outside models.
"""
