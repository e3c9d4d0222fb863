"""Planners over the compiled model: O-DP (exact) and O-MBDP (memory-bounded)."""
