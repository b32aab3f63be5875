"""The viser 3D viewer of BeaconLoc (built in a later issue)."""
