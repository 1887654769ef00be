"""Solve layer: one LM attempt on a problem, its result and the verdicts on it."""
