"""Request and response models of the HTTP API: the OpenAPI document is built from them."""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, model_validator

# A JSON number that is finite; strings, booleans and nested lists are refused.
Number = Annotated[float, Field(strict=True, allow_inf_nan=False)]
# Schema bounds far above any real model (the settings' max_batch and the card's obs_dim
# are the real limits); the body limit keeps the parse itself small.
MAX_VALUES_PER_OBSERVATION = 65_536
MAX_OBSERVATIONS = 65_536


class ActRequest(BaseModel):
    """``POST /act``: one observation or a batch, and how to sample."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"observation": [0.1, -0.2, 0.0, 0.05], "steps": 1, "candidates": 4, "seed": 0}]
        },
    )

    observation: list[Number] | None = Field(
        None, max_length=MAX_VALUES_PER_OBSERVATION, description="one observation; give this or 'observations'"
    )
    observations: list[Annotated[list[Number], Field(max_length=MAX_VALUES_PER_OBSERVATION)]] | None = Field(
        None, max_length=MAX_OBSERVATIONS, description="a batch of observations"
    )
    model: str | None = Field(None, description="model name (default: the service's default model)")
    steps: StrictInt | None = Field(None, ge=1, description="K transport steps (default: the model's K)")
    candidates: StrictInt | None = Field(None, ge=1, description="N candidates scored by the critic (default 4)")
    deterministic: StrictBool = Field(
        True, description="true: drop the stochastic tail (paper's evaluation); false: full hybrid sampler"
    )
    seed: StrictInt | None = Field(
        None, ge=0, le=2**63 - 1, description="same request and seed, same actions; row i of a batch uses seed + i"
    )

    @model_validator(mode="after")
    def _one_of(self) -> ActRequest:
        if (self.observation is None) == (self.observations is None):
            raise ValueError("give exactly one of 'observation' (one observation) or 'observations' (a batch)")
        if self.observations is not None and len(self.observations) == 0:
            raise ValueError("'observations' must hold at least one observation")
        return self


class ActResponse(BaseModel):
    """Actions inside the env's bounds, with the critic's score of each."""

    model: str
    steps: int
    candidates: int
    deterministic: bool
    nfe: int = Field(description="actor network evaluations per action, all candidates counted")
    action: list[float] | None = Field(None, description="for 'observation'")
    q_value: float | None = Field(None, description="min(q1, q2) of 'action'")
    actions: list[list[float]] | None = Field(None, description="for 'observations'")
    q_values: list[float] | None = Field(None, description="min(q1, q2) of each action")


class ModelList(BaseModel):
    """``GET /models``: the loaded model cards and any folder that was refused."""

    default: str | None
    models: list[dict]
    refused: dict[str, str]


class ErrorBody(BaseModel):
    """Every 4xx answer: ``error`` says what is wrong; ``detail`` lists each field."""

    error: str
    detail: list[dict] = []


def inline_refs(schema: dict) -> dict:
    """A JSON schema with its ``$defs`` substituted in place (the route reads its body itself,
    so FastAPI does not list these models among the OpenAPI components)."""
    defs = schema.pop("$defs", {})

    def resolve(node):
        if isinstance(node, dict):
            if "$ref" in node:
                return resolve(defs[node["$ref"].rsplit("/", 1)[-1]])
            return {k: resolve(v) for k, v in node.items()}
        if isinstance(node, list):
            return [resolve(v) for v in node]
        return node

    return resolve(schema)
