"""Skylane: a distributed simulator for urban drone traffic control, over Zenoh."""

__version__ = "0.1.0"
