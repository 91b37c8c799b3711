"""Scoring a run against ground truth: ``metrics`` (camera errors, MPJPE, PCP; arrays in, numbers out, no I/O)
and ``ground_truth`` (reads a run's outputs and a scene's gt/ and applies the metrics).
"""
