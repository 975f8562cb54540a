"""Training runs: the run folder on disk, building and training a run, its progress and training log,
and saved models.
"""
