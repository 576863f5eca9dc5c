"""Frozen copies of code the product has replaced, for side-by-side benchmarks and golden fixtures (not installed)."""
