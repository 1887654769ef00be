"""Graph layer: the GTSAM factor graph of a problem, its gauge and its rank (what the data determine)."""
