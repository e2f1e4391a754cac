"""Figures: shaped 2-D fields, rollouts, correction masks."""
