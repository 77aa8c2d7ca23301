"""``schemathesis`` against the server's own OpenAPI schema: generated requests to every
documented route must never get a 5xx, and documented responses must match the schema.

Bounded: ``GECO_SCHEMATHESIS_EXAMPLES`` examples per operation (default 25).
"""

from __future__ import annotations

import json
import os

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import response_schema_conformance
from server_harness import ServerFactory

from geco_client import msgpack_numpy

EXAMPLES = int(os.environ.get("GECO_SCHEMATHESIS_EXAMPLES", "25"))


@schemathesis.serializer("application/x-ndjson")
def _ndjson(ctx: object, value: object) -> bytes:
    items = value if isinstance(value, list) else [value]
    return b"".join(json.dumps(item).encode() + b"\n" for item in items)


@schemathesis.serializer("application/msgpack")
def _msgpack(ctx: object, value: object) -> bytes:
    return msgpack_numpy.packb(value)


@pytest.fixture(scope="module")
def api_schema(module_server_factory: ServerFactory) -> schemathesis.BaseSchema:
    server = module_server_factory("--max-steps-limit", "64")
    return schemathesis.openapi.from_url(server.url("/openapi.json"))


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
)
def test_no_5xx_and_responses_match_the_schema(case: schemathesis.Case) -> None:
    case.call_and_validate(checks=[not_a_server_error, response_schema_conformance])
