"""The HTTP routes; each only translates between HTTP and the acting core (``service.core``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.core import ActingCore


async def acting_core(request: Request) -> ActingCore:
    """The app's acting core, as a FastAPI dependency (async: resolved on the event loop,
    without a trip through the thread pool)."""
    return request.app.state.core


Core = Annotated[ActingCore, Depends(acting_core)]
