"""Measurement and geometry models: robot files, kinematics (eqs. 1-3), measurement functions, rotations, SE(3) helpers."""
