"""Calibrators: one module per method, plus the shared interface (base.py)."""
