"""Adapters: one module per fast-moving dependency, so API changes touch one file."""
