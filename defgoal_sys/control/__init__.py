"""Servo policies built around the learned ones (refinement stages)."""
