"""Benchmarks on the Matterport3D graphs beyond R2R's own files (R4R today)."""
