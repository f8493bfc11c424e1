"""Benchmarks and evaluation scripts of csr_ros."""
