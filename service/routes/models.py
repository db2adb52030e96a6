"""The loaded model cards, one card, and reloading the model dir."""

from __future__ import annotations

import logging

from fastapi import APIRouter, Request

from service.limits import over_grpc_limit
from service.routes import Core, request_credentials, require_json_or_none
from service.schemas import ErrorBody, ModelList

router = APIRouter(tags=["models"])
log = logging.getLogger("trfp.service")


def public_card(policy) -> dict:
    """A card as the API shows it: no training command (it names the run's paths)."""
    card = policy.card.model_dump()
    card["training"].pop("command", None)
    return card


@router.get("/models", response_model=ModelList)
def list_models(request: Request, core: Core) -> ModelList:
    """The loaded model cards, the default model, and refused folders with the reason."""
    registry = core.registry
    cards = [public_card(registry.models[name]) | {"name": name} for name in sorted(registry.models)]
    return ModelList(default=registry.default, models=cards, refused=registry.refused)


@router.post("/models/reload", response_model=ModelList, responses={401: {"model": ErrorBody}})
def reload_models(request: Request, core: Core) -> ModelList:
    """Rescan the model dir without a restart: new and replaced folders are loaded; a
    folder that fails to load is refused and its previous version, if any, keeps serving."""
    core.authenticate(request_credentials(request))
    require_json_or_none(request)
    core.registry.load_all()
    grpc_limit = getattr(request.app.state, "grpc_message_limit", None)
    if grpc_limit is not None:
        for name, needs in over_grpc_limit(core.settings, core.registry, grpc_limit).items():
            log.warning(
                "model %s serves over HTTP, but its largest gRPC request (%d bytes) is over the gRPC "
                "message size limit fixed at startup (%d bytes): larger gRPC requests get RESOURCE_EXHAUSTED "
                "until a restart; set TRFP_MAX_BODY_BYTES for models added by reloads",
                name,
                needs,
                grpc_limit,
            )
    return list_models(request, core)


@router.get("/models/{name}", responses={404: {"model": ErrorBody}})
def model_card(name: str, request: Request, core: Core) -> dict:
    """One model card (``model.json``)."""
    name, policy = core.find_model(name)
    return public_card(policy) | {"name": name}
