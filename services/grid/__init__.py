"""Skylane grid service."""
