"""Evaluation reports: standard errors, the hardest split and comparison tables."""
