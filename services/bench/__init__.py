"""Skylane bench service."""
