"""Every property of the wire contract's schemas in a live server's /openapi.json has a description.

The wire contract is client/schema.py (docs/design.md section 3): the study specification with everything
nested in it, the requests and the replies. A schema of it in the OpenAPI document whose property has no
description (or an empty one) fails here, named with the property.
"""

from __future__ import annotations

import inspect

import httpx
from pydantic import BaseModel

from mboa.client import schema

# The schemas a user writing a worker or a spec reads first; each must be in the document.
REQUIRED = {
    "StudySpec",
    "PolicySpec",
    "ModelSpec",
    "TerminationRule",
    "PeriodicDimension",
    "StateBound",
    "GPSpec",
    "AcquisitionSpec",
    "InitialDesign",
    "AskRequest",
    "AddTrialRequest",
    "TellRequest",
    "HeartbeatRequest",
    "FailRequest",
    "Trajectory",
    "Trial",
    "StudySummary",
    "StudyView",
    "ModelDiagnostics",
    "ErrorBody",
}


# (schema, property, a phrase its description must hold)
FACTS = [
    ("ModelSpec", "rollouts", "eq. 11"),
    ("ModelSpec", "rollouts", "Default 10"),
    ("ModelSpec", "ridge", "Default 1e-6"),
    ("ModelSpec", "horizon_reward", "last step"),
    ("TellRequest", "return", "undiscounted sum"),
    ("Trajectory", "states", "T + 1"),
    ("Trajectory", "states", "raw observations"),
    ("PolicySpec", "noise_std", "eq. 19"),
    ("PolicySpec", "gain", "action units"),
    ("StudySpec", "seed", "initial design"),
]


def _wire_models() -> set[str]:
    """The names of the pydantic models client/schema.py defines (not those it imports)."""
    return {
        name
        for name, value in vars(schema).items()
        if inspect.isclass(value) and issubclass(value, BaseModel) and value.__module__ == schema.__name__
    }


def _component_name(name: str, components: dict) -> list[str]:
    """A model's schema names in the document: FastAPI splits a model into -Input and -Output where the
    two differ."""
    return [key for key in components if key == name or key in (f"{name}-Input", f"{name}-Output")]


def test_every_property_of_the_wire_schemas_has_a_description_with_the_facts_asked_for(server):
    document = httpx.get(f"{server.url}/openapi.json", timeout=30).json()
    components = document["components"]["schemas"]
    wire = _wire_models()
    assert not REQUIRED - wire, f"not models of client/schema.py: {sorted(REQUIRED - wire)}"
    missing_schemas = sorted(name for name in REQUIRED if not _component_name(name, components))
    assert not missing_schemas, f"not in /openapi.json: {missing_schemas}"
    undescribed = []
    checked = 0
    for name in sorted(wire):
        for key in _component_name(name, components):
            properties = components[key].get("properties", {})
            assert properties, f"{key} has no properties in /openapi.json"
            for prop, definition in properties.items():
                checked += 1
                text = definition.get("description")
                if not isinstance(text, str) or not text.strip():
                    undescribed.append(f"{key}.{prop}")
    assert not undescribed, f"properties without a description in /openapi.json: {undescribed}"
    assert checked > 100  # every field of the twenty schemas above was looked at

    # A few descriptions carry the facts a worker in another language needs (units, defaults, equations).
    for name, prop, phrase in FACTS:
        key = _component_name(name, components)[0]
        text = components[key]["properties"][prop]["description"]
        assert phrase in text, f"{key}.{prop} should say {phrase!r}: {text!r}"
