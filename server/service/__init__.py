"""Service layer: runs the estimation core over scenarios and (later) live robot sessions."""
