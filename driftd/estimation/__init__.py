"""Estimation: anchor localisation, the EKF, resilient sideslip and radius."""
