"""Skylane safety service."""
