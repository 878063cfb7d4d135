"""Embedded simulation benchmarks (MetaWorld MT10) that render the camera views the policies consume."""
