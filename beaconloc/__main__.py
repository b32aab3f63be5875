import sys

from beaconloc.cli import main

sys.exit(main())
