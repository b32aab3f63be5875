"""BeaconLoc's composition root: the CLI, the server, the demo, the commands and the benchmarks.

The only package that wires ``server``, ``clients`` and ``web`` together."""
