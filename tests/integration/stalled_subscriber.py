"""A subscriber that stops reading: ``python -m tests.integration.stalled_subscriber
ENDPOINT KEY TOKEN`` opens a Zenoh client session on ``ENDPOINT``, declares the
liveliness token ``TOKEN`` (so that others see whether its link is up) and subscribes to
``KEY`` with a callback that runs on Zenoh's receiving thread, prints ``stalled`` on the
first sample and never returns. Its own process, so that the stuck thread is not one of
the test process's Zenoh threads. It runs until it is killed (or stdin closes)."""

from __future__ import annotations

import sys
import threading

import zenoh

from server.bus.zenoh_bus import zenoh_config


def main(endpoint: str, key: str, token: str) -> None:
    forever = threading.Event()

    def stall(_sample: zenoh.Sample) -> None:
        if not forever.is_set():
            print("stalled", flush=True)
        forever.set()
        threading.Event().wait()  # the receiving thread is stuck from here on

    session = zenoh.open(zenoh_config(connect=[endpoint]))
    alive = session.liveliness().declare_token(token)  # kept: dropped, it is undeclared
    sub = session.declare_subscriber(key, zenoh.handlers.Callback(stall, indirect=False))
    print("ready", flush=True)
    sys.stdin.read()  # until the test closes stdin (or kills this process)
    del alive, sub


if __name__ == "__main__":
    main(*sys.argv[1:4])
