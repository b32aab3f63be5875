"""Service layer: live robot sessions, maps and beacons, and the offline scenario runner."""
