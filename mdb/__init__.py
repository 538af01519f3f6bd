"""MDB on Zenoh: the Multilevel Darwinist Brain as services on a Zenoh bus."""

__version__ = "0.1.0"
