"""Skylane recorder service."""
