"""The HTTP routes; each only translates between HTTP and the acting core (``service.core``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth import Credentials, credentials
from service.core import ActingCore
from service.errors import UnsupportedMediaType, shown


async def acting_core(request: Request) -> ActingCore:
    """The app's acting core, as a FastAPI dependency (async: resolved on the event loop,
    without a trip through the thread pool)."""
    return request.app.state.core


Core = Annotated[ActingCore, Depends(acting_core)]


def request_credentials(request: Request) -> Credentials:
    """The key headers of a request, read as the ASGI gate reads them."""
    return credentials(request.scope["headers"])


def media_type(request: Request) -> str | None:
    """The request's content type without parameters, lower case (None without one)."""
    content_type = request.headers.get("content-type")
    return None if content_type is None else content_type.split(";")[0].strip().lower()


def require_media_type(request: Request, *allowed: str) -> None:
    """415 unless the request has no content type or one of ``allowed``. A web page can
    send a cross-site POST without asking first only as text/plain, a form or multipart:
    refusing every other type keeps any page the operator opens from acting or reloading."""
    kind = media_type(request)
    if kind is not None and kind not in allowed:
        raise UnsupportedMediaType(
            f"send the body as {' or '.join(allowed)}, got {shown(request.headers['content-type'])}"
        )


def require_json_or_none(request: Request) -> None:
    """``require_media_type`` for the JSON routes (``/act``, ``/models/reload``)."""
    require_media_type(request, "application/json")
