"""Message-bus adapters: the Zenoh bus and an in-memory bus with the same interface."""

from .base import Bus as Bus
from .base import Closeable as Closeable
from .base import Publisher as Publisher
from .base import PublisherOptions as PublisherOptions
from .base import Sample as Sample
