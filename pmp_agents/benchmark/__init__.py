"""Benchmarks: the side-by-side harness and throughput scripts."""
