"""LeRobot v3.0 datasets, Enfold training windows, normalization statistics and converters."""
