"""I/O layer: the setup and observations readers, the writers (one atomic writer), exports,
corner detection."""
