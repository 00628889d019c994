"""Simulator of a UACDPR: statics, trajectories, sensor errors."""
