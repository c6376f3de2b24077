"""Gradient-based gain tuning for hydrojax controllers."""
