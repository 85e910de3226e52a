"""Bundled first-stage adapters (installed as ``trnet.adapters``)."""
