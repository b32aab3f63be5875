"""What every route module of the REST API shares: the service dependency and running
blocking work off the event loop."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, ParamSpec, TypeVar

import anyio
from fastapi import Depends, Request

from server.service.service import LocalizationService

P = ParamSpec("P")
T = TypeVar("T")


def get_service(request: Request) -> LocalizationService:
    svc: LocalizationService = request.app.state.service
    return svc


Service = Annotated[LocalizationService, Depends(get_service)]


async def run_sync(fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """Run blocking work (store I/O, waiting for a worker) off the event loop."""
    return await anyio.to_thread.run_sync(lambda: fn(*args, **kwargs))
