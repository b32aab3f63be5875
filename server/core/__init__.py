"""The estimation core: pure numpy, no I/O, no threads, no clocks, no global RNG.

Every function that samples takes a ``numpy.random.Generator``. Frames and units are
those of :mod:`server.core.se2`: world frame, metres, radians in (-pi, pi].
"""

from .batch import step_batch as step_batch
from .localizer import (
    STRATEGIES as STRATEGIES,
)
from .localizer import (
    BeaconReadings as BeaconReadings,
)
from .localizer import (
    LandmarkReadings as LandmarkReadings,
)
from .localizer import (
    Localizer as Localizer,
)
from .localizer import (
    LocalizerConfig as LocalizerConfig,
)
from .localizer import (
    StepResult as StepResult,
)
from .localizer import (
    config_for_strategy as config_for_strategy,
)
from .maps import BeaconMap as BeaconMap
from .maps import LandmarkMap as LandmarkMap
