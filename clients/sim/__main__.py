"""``python -m clients.sim OUT_DIR ...`` runs ``beaconloc simulate`` without the server CLI."""

from clients.sim.cli import main

raise SystemExit(main())
