"""Shipped model files (a package so the wheel carries them)."""
