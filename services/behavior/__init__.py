"""The behaviour service: acting by imagination with the current models."""
