"""Skylane physics service."""
