"""Evaluations behind ``python -m defgoal_sys.evaluate``."""
