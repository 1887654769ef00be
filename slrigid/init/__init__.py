"""Initialiser layer: initial values from the corners (closed forms, PnP, propagation, pose-level fit)."""
