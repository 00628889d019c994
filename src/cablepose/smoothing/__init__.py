"""Smoothers over many samples: whole-trajectory smoother, sliding window, motion priors."""
