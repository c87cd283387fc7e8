"""Experiments: one module per experiment of the seed paper (and beyond)."""
