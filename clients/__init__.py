"""Simulated robots and their sensors. Imports ``server.protocol`` only, never ``server.core``."""
