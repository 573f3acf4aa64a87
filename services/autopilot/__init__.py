"""Skylane autopilot service."""
