"""BeaconLoc's composition root: the CLI, the server process, the demo, experiments and benchmarks.

The only package that wires ``server``, ``clients`` and ``web`` together."""
