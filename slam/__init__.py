"""EKF-SLAM for a car with a range-bearing landmark sensor (Solà's formulation)."""
