"""Backend 1: the SE(3) EKF of the course write-ups (dead reckoning, mapping, full VI-SLAM)."""
