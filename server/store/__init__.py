"""Persistence of maps, their landmarks, beacons and occupancy grids behind the ``Store`` interface.

``SqliteStore`` keeps everything in one SQLite file (the embedded default); ``PostgresStore``
(``server.store.postgres``) in a PostgreSQL database that several servers share. Both
implement the ``Store`` protocol (``server.store.base``) with one schema and one migration
runner (``server.store.migrate``); ``open_store(settings)`` picks one (``BEACONLOC_DB_URL``
over ``BEACONLOC_DB_PATH``). Metres, world frame, Unix seconds.
"""

from .base import BEACON_FIELDS_UPDATABLE as BEACON_FIELDS_UPDATABLE
from .base import BeaconKind as BeaconKind
from .base import BeaconRecord as BeaconRecord
from .base import Conflict as Conflict
from .base import Cov2 as Cov2
from .base import GridInfo as GridInfo
from .base import GridRecord as GridRecord
from .base import InvalidRecord as InvalidRecord
from .base import LandmarkRecord as LandmarkRecord
from .base import MapRecord as MapRecord
from .base import NotFound as NotFound
from .base import Room as Room
from .base import SchemaVersionError as SchemaVersionError
from .base import Stale as Stale
from .base import Store as Store
from .base import StoreError as StoreError
from .factory import open_database as open_database
from .factory import open_store as open_store
from .sqlite import SCHEMA_VERSION as SCHEMA_VERSION
from .sqlite import SqliteStore as SqliteStore
