"""Weights shipped with the package (the small demo model; see docs/demo_model.md)."""
