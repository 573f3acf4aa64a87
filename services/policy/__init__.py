"""Skylane policy service."""
