"""The HTTP routes; each only translates between HTTP and the acting core (``service.core``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.core import ActingCore
from service.errors import UnsupportedMediaType, shown


async def acting_core(request: Request) -> ActingCore:
    """The app's acting core, as a FastAPI dependency (async: resolved on the event loop,
    without a trip through the thread pool)."""
    return request.app.state.core


Core = Annotated[ActingCore, Depends(acting_core)]


def require_json_or_none(request: Request) -> None:
    """415 unless the request has no content type or ``application/json``: a web page can
    send a cross-site POST without asking first only as text/plain, a form or multipart,
    so refusing those keeps any page the operator opens from acting or reloading."""
    content_type = request.headers.get("content-type")
    if content_type is not None and content_type.split(";")[0].strip().lower() != "application/json":
        raise UnsupportedMediaType(f"send the body as application/json, got {shown(content_type)}")
