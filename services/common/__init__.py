"""Shared contracts every service imports: keyspace, wire messages, codec, Zenoh settings."""
