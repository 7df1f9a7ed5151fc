"""The benchmarks behind ``cdsm bench`` (layer 7, front ends)."""
