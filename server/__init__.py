"""BeaconLoc localization server: estimation core, wire protocol, service and adapters."""
