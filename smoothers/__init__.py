"""Backend 2: a GTSAM iSAM2 factor graph over the same landmarks (and a batch reference solve)."""
