"""Experiment drivers behind the Hydra entry points in ``trainers/``."""
