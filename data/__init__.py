"""Shipped robot, error-model and trajectory files, installed as ``cablepose.data``."""
