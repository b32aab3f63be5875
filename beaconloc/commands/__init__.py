"""The product commands behind ``beaconloc map``, ``import``, ``export``, ``evaluate``,
``reproduce`` and ``reproduce-visual``, one module per command (``figures.py`` draws
``reproduce``'s figures)."""
