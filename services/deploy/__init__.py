"""Skylane deploy service."""
