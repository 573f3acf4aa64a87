"""Skylane control service."""
