"""Decode limits derived from the served models' specs: the one place they are computed.

A request can only ever need what its model declares: its observation keys (plus the request
parameters), tensors of the declared shapes (and the warm-start ``prev_actions``, at most a
whole chunk ``[horizon, action_dim]``), and a prompt of at most ``MAX_PROMPT_CHARS``
characters. :meth:`DecodeLimits.for_model` turns one model's spec into the bounds every decoder
applies *before or while* parsing, so a body that is well inside ``--max-request-bytes`` but
shaped to be expensive (a map of 800 000 keys, 3 M numbers for a ``[1, 39]`` tensor, lists
nested five deep) is refused at the cost of reading its first bytes:

- **msgpack** (HTTP, WebSocket, scoring items): ``max_map_len`` = observation keys +
  parameters (at least the 4 fields of an ndarray map), ``max_array_len`` = the largest tensor's
  elements (at least ``MAX_DIMS``), ``max_str_len`` = the prompt in UTF-8 (4 bytes a character),
  ``max_bin_len`` = the largest tensor at 8 bytes an element (or the prompt), at most
  ``max_containers`` lists and maps in all (lists nested five deep multiply the others), and
  a whole body or frame of at most ``msgpack_bytes``; msgpack's C decoder refuses a container
  at its header.
- **JSON** (HTTP ``/v1``, scoring lines): at most ``json_bytes`` (each element written out in
  ``JSON_ELEMENT_BYTES``, the prompt with every character ``\\uXXXX``-escaped twice) and at most
  ``json_separators`` of ``,`` ``[`` ``{`` (counted at C speed before ``json.loads``): every
  value but one per container follows a comma, so this bounds what the parser builds.
- **Open Inference Protocol** REST: the same per row, times ``--max-batch-size`` rows; raw
  tensor bytes at the protocol's strict datatypes (FP32 states, UINT8 images, BYTES prompts).
- **WebSocket**: a frame is assembled (and unmasked) before the app sees it, so the server's
  message limit is the largest frame any served model can take (``ws_message_bytes``, at most
  ``--max-ws-message-bytes``): beyond it the frame's header alone closes the connection 1009.
- **gRPC**: protobuf parses a whole message before our code runs, so the receive limit is what
  the largest request of any served model can take (``grpc_message_bytes``, capped by
  ``--max-request-bytes``), and the message's fields are counted on the wire before it is
  parsed (``grpc/bounds.py``); counts (observation tensors, inputs, parameters, outputs, typed
  elements) are checked again before any tensor is decoded.

:meth:`DecodeLimits.for_models` computes them once, at start, per model (the default model's
serves the default routes), into the ``limits`` of the server's ``codec/served.ServedCodec``,
which ``main`` builds with the service and the transports read. Every refusal is a
row of :class:`Limit` (400 / ``INVALID_ARGUMENT``, a :class:`LimitExceeded`) naming the limit
and the model, answered after :data:`REFUSAL_DELAY_S` (:func:`refusal_delay`).
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass
from typing import Any

from geco.observation import MAX_PROMPT_CHARS
from geco_client.wire import PARAMETER_KEYS
from geco_server.codec.tensors import MAX_DIMS
from geco_server.runtime.errors import InvalidRequest, ModelNotFound, Overloaded, ServerError
from geco_server.runtime.metadata import ModelMetadata
from geco_server.runtime.settings import ServerSettings

#: A prompt's largest UTF-8 encoding, and its largest JSON one (a character outside the BMP
#: written as two ``\\uXXXX`` escapes).
PROMPT_BYTES = 4 * MAX_PROMPT_CHARS
PROMPT_JSON_BYTES = 12 * MAX_PROMPT_CHARS
#: Bytes one tensor element may take: the widest dtype a decoder accepts (int64, float64); in
#: msgpack nested lists (a float64 is 9 bytes, plus list headers); in JSON (a float64 repr is
#: at most 24 characters, plus its separator and generous pretty-printing whitespace).
WIRE_ELEMENT_BYTES = 8
MSGPACK_ELEMENT_BYTES = 16
JSON_ELEMENT_BYTES = 48
#: Bytes per feature for its key (escaped) and the ndarray map / tensor header around it, and
#: per request for the parameters, ids, model names, requested outputs and whitespace.
FEATURE_OVERHEAD = 256
REQUEST_OVERHEAD = 4096
#: Separators a request may hold beyond its elements' (keys, parameters, outputs).
SEPARATOR_SLACK = 256
#: The Open Inference Protocol's datatypes are strict: bytes an element of each feature kind.
OIP_ITEMSIZE = {"state": 4, "image": 1}
#: Request parameters an OIP request may carry (GeCO's, Triton's reserved, ``triton_*``), and
#: outputs it may request (there are six).
OIP_MAX_PARAMETERS = 32
OIP_MAX_OUTPUTS = 8


#: The smallest encoded image: a PNG is at least 67 bytes, a JPEG well over 100.
MIN_ENCODED_BYTES = 64


#: Seconds a request refused for a structural limit waits before its answer. No well-behaved
#: client ever meets one (the limits are what the model can take), so only a hostile or broken
#: client waits: one that sends such bodies in a loop gets at most 1 / REFUSAL_DELAY_S
#: refusals a second per connection, and its refusals cannot take the event loop.
REFUSAL_DELAY_S = 0.025


class LimitExceeded(InvalidRequest):
    """A request refused for its structure or size (a row of :class:`Limit`)."""


class Limit(enum.Enum):
    """Every way a request is refused for its structure or size: the error and its message."""

    MAP = (LimitExceeded, "{what}: a map of {size} entries exceeds the limit of {limit}{of}")
    ARRAY = (LimitExceeded, "{what}: an array of {size} items exceeds the limit of {limit}{of}")
    STR = (LimitExceeded, "{what}: a string of {size} bytes exceeds the limit of {limit}{of}")
    BIN = (LimitExceeded, "{what}: a bin of {size} bytes exceeds the limit of {limit}{of}")
    EXT = (LimitExceeded, "{what}: an ext of {size} bytes exceeds the limit of {limit}{of}")
    CONTAINERS = (LimitExceeded, "{what}: more than {limit} lists and maps{of}")
    BYTES = (LimitExceeded, "{what} of {size} bytes exceeds the limit of {limit} bytes{of}")
    SEPARATORS = (
        LimitExceeded,
        "{what} holds {size} separators (',' '[' '{{'), more than the limit of {limit}{of}",
    )
    ITEMS = (LimitExceeded, "{what}: {size} {unit} exceed the limit of {limit}{of}")
    COUNT = (LimitExceeded, "{what}: {size} {things} exceed the limit of {limit}{of}")
    ELEMENTS = (
        LimitExceeded,
        "{what}: {size} elements a row exceed the limit of {limit} (the largest tensor){of}",
    )
    DECODE_BUSY = (
        Overloaded,
        "{size} bytes are in decode or waiting for it, more than the server's budget of "
        "{limit} bytes in decode; retry",
    )

    def error(
        self, what: str, size: int, limit: int, model: str | None = None, **fields: Any
    ) -> ServerError:
        kind, template = self.value
        of = f" for model {model!r}" if model else ""
        fields.setdefault("unit", "items")
        message = template.format(what=what, size=size, limit=limit, of=of, **fields)
        error: ServerError = kind(message)
        return error


#: msgpack-numpy's ``LimitError.what`` → the row of :class:`Limit` it is refused with.
MSGPACK_LIMITS = {
    "map": Limit.MAP,
    "array": Limit.ARRAY,
    "str": Limit.STR,
    "bin": Limit.BIN,
    "ext": Limit.EXT,
    "containers": Limit.CONTAINERS,
}


class BodyRefused(LimitExceeded):
    """A body refused for its size before it was read in full: the connection is closed after
    the answer (``Connection: close``), so the server does not go on receiving the rest."""

    def headers(self) -> dict[str, str]:
        return {**super().headers(), "Connection": "close"}


@dataclass(frozen=True)
class ByteCap:
    """A cap on a body's bytes derived from a model's spec (``http.body.read_body``'s)."""

    limit: int
    model: str
    what: str = "body"

    def error(self, size: int) -> ServerError:
        refusal = Limit.BYTES.error(self.what, size, self.limit, self.model)
        return BodyRefused(refusal.message)


@dataclass(frozen=True)
class DecodeLimits:
    """What one model's requests may hold, derived from its observation spec."""

    model: str
    features: int  # observation keys
    inputs: int  # OIP inputs: the observation keys and the warm-start ``prev_actions``
    entries: int  # keys of a flat request map: observation keys + parameters
    max_elements: int  # the largest tensor (``prev_actions`` included), in elements
    total_elements: int  # all tensors of one request (``prev_actions`` included), in elements
    nested_lists: int  # lists a whole observation takes written as nested lists
    has_prompt: bool
    max_str_bytes: int
    max_bin_bytes: int
    msgpack_bytes: int  # a whole msgpack body or frame
    json_bytes: int  # a whole JSON body
    json_separators: int
    rows: int  # rows of an OIP request (--max-batch-size)
    oip_json_bytes: int
    oip_json_separators: int
    oip_binary_bytes: int
    oip_max_parameters: int
    oip_max_outputs: int
    grpc_bytes: int  # a geco.v1 InferRequest
    oip_grpc_bytes: int  # an OIP ModelInferRequest
    min_item_bytes: int  # the smallest msgpack/JSON encoding a valid observation can have
    min_row_bytes: int  # the same as one row of columns (the keys written once for all rows)

    @classmethod
    def for_model(cls, meta: ModelMetadata, settings: ServerSettings) -> DecodeLimits:
        tensors = [f for f in meta.observation if f.kind != "prompt"]
        prompts = [f for f in meta.observation if f.kind == "prompt"]
        elements = {f.key: math.prod(f.shape) for f in tensors}
        # The warm-start parameter ``prev_actions``: at most a whole chunk, [horizon, dim].
        warm_shape = (meta.action.horizon, meta.action.dim)
        warm = math.prod(warm_shape)
        largest = max([*elements.values(), warm])
        observed = sum(elements.values())
        total = observed + warm
        # The fewest bytes a valid observation's tensors take: a state one a value, an image
        # the smallest JPEG or PNG of it (an encoded image is much smaller than its pixels).
        smallest = sum(
            min(elements[f.key], MIN_ENCODED_BYTES) if f.kind == "image" else elements[f.key]
            for f in tensors
        )
        keys = sum(len(f.key.encode()) for f in meta.observation)
        key_overhead = FEATURE_OVERHEAD * (len(meta.observation) + 1)
        prompt_bytes = PROMPT_BYTES * len(prompts)
        prompt_json = PROMPT_JSON_BYTES * len(prompts)
        prompt_chars = MAX_PROMPT_CHARS * len(prompts)
        rows = settings.max_batch_size
        longest_key = max(len(f.key.encode()) for f in meta.observation)
        oip_row_bytes = sum(_oip_bytes(f.kind, elements[f.key]) for f in tensors) + 4 * warm
        return cls(
            model=meta.model,
            features=len(meta.observation),
            inputs=len(meta.observation) + 1,
            entries=len(meta.observation) + len(PARAMETER_KEYS),
            max_elements=max(largest, MAX_DIMS),
            total_elements=total,
            nested_lists=sum(_nested_lists(f.shape) for f in tensors) + _nested_lists(warm_shape),
            has_prompt=bool(prompts),
            max_str_bytes=max(PROMPT_BYTES if prompts else 0, longest_key, 64),
            max_bin_bytes=max(WIRE_ELEMENT_BYTES * largest, PROMPT_BYTES if prompts else 0, 64),
            msgpack_bytes=MSGPACK_ELEMENT_BYTES * total
            + prompt_bytes
            + key_overhead
            + REQUEST_OVERHEAD,
            json_bytes=JSON_ELEMENT_BYTES * total + prompt_json + key_overhead + REQUEST_OVERHEAD,
            json_separators=2 * total + prompt_chars + SEPARATOR_SLACK,
            rows=rows,
            oip_json_bytes=rows * (JSON_ELEMENT_BYTES * total + prompt_json)
            + key_overhead
            + REQUEST_OVERHEAD,
            oip_json_separators=rows * (2 * total + prompt_chars + len(prompts)) + SEPARATOR_SLACK,
            oip_binary_bytes=rows * (oip_row_bytes + (4 + PROMPT_BYTES) * len(prompts)),
            oip_max_parameters=OIP_MAX_PARAMETERS,
            oip_max_outputs=OIP_MAX_OUTPUTS,
            grpc_bytes=WIRE_ELEMENT_BYTES * total + prompt_bytes + key_overhead + REQUEST_OVERHEAD,
            oip_grpc_bytes=rows * (WIRE_ELEMENT_BYTES * total + (8 + PROMPT_BYTES) * len(prompts))
            + key_overhead
            + REQUEST_OVERHEAD,
            min_item_bytes=1 + keys + len(meta.observation) + smallest + len(prompts),
            min_row_bytes=max(1, smallest + len(prompts)),
        )

    @classmethod
    def for_models(
        cls,
        metadata: Mapping[str, ModelMetadata],
        settings: ServerSettings,
        default: str | None = None,
    ) -> ServedLimits:
        models = {name: cls.for_model(meta, settings) for name, meta in metadata.items()}
        need = max(max(m.grpc_bytes, m.oip_grpc_bytes) for m in models.values())
        frame = max(m.msgpack_bytes for m in models.values())
        return ServedLimits(
            models=models,
            default=default if default is not None else next(iter(models)),
            grpc_message_bytes=min(settings.max_request_bytes, need),
            ws_message_bytes=min(settings.ws_max_size, frame),
            decode_budget_bytes=settings.max_request_bytes,
        )

    # --- per decoder ----------------------------------------------------------------------

    def msgpack(self) -> dict[str, int]:
        """``msgpack_numpy.unpackb`` keywords for one observation (a request map)."""
        return {
            "max_map_len": max(self.entries, 4),
            "max_array_len": self.max_elements,
            "max_str_len": self.max_str_bytes,
            "max_bin_len": self.max_bin_bytes,
            "max_ext_len": 16,  # a timestamp's; refused with its own message after parsing
            # The request map, each feature as an ndarray (its map and shape list) or as
            # nested lists, each parameter as a numpy scalar.
            "max_containers": 1 + 2 * self.inputs + self.nested_lists + len(PARAMETER_KEYS),
        }

    def body_cap(self, msgpack: bool, what: str = "body") -> ByteCap:
        """The cap on a ``/v1`` body or a WebSocket frame of this model."""
        return ByteCap(self.msgpack_bytes if msgpack else self.json_bytes, self.model, what)

    def oip_body_cap(self, compressed: bool = False) -> ByteCap:
        """The cap on an OIP REST body (JSON, or JSON header + binary tensors); a compressed
        body may be a little larger than what it inflates to."""
        limit = self.oip_json_bytes + self.oip_binary_bytes
        if compressed:
            limit += limit // 64 + 1024
        return ByteCap(limit, self.model)

    def max_items(self, body_bytes: int) -> int:
        """The most observations a scoring body of ``body_bytes`` bytes can hold."""
        return max(1, body_bytes // self.min_item_bytes)

    def max_rows(self, body_bytes: int) -> int:
        """The most rows columns of ``body_bytes`` bytes in all can hold (a map of arrays)."""
        return max(1, body_bytes // self.min_row_bytes)


def max_encoded_bytes(elements: int) -> int:
    """The most bytes an encoded image of ``elements`` pixels·channels may take: twice the raw
    array and a few kilobytes (incompressible PNG is a little larger than raw, JPEG at
    quality 100 of noise up to ~1.5×)."""
    return 2 * elements + 4096


def _oip_bytes(kind: str, elements: int) -> int:
    """Bytes one row of a feature takes in OIP binary data: raw, or an encoded image's most
    (:func:`max_encoded_bytes`) and its BYTES length."""
    raw = OIP_ITEMSIZE[kind] * elements
    return max(raw, 4 + max_encoded_bytes(elements)) if kind == "image" else raw


def _nested_lists(shape: tuple[int, ...]) -> int:
    """Lists a tensor of ``shape`` takes written as nested lists (one for a vector)."""
    return sum(math.prod(shape[:i]) for i in range(len(shape))) if shape else 0


@dataclass(frozen=True)
class ServedLimits:
    """The limits of every served model, and those of the whole server."""

    models: Mapping[str, DecodeLimits]
    default: str
    grpc_message_bytes: int  # the gRPC receive limit: the largest request any model can take
    ws_message_bytes: int  # the WebSocket message limit: the largest frame any model can take
    decode_budget_bytes: int  # bytes in decode at once, server-wide

    def of(self, model: str | None) -> DecodeLimits:
        name = model or self.default
        try:
            return self.models[name]
        except KeyError:
            raise ModelNotFound(
                f"model {name!r} not found; serving {sorted(self.models)}"
            ) from None


def check_count(what: str, things: str, size: int, limit: int, model: str | None) -> None:
    """Refuse ``size`` ``things`` (tensors, inputs, parameters…) beyond ``limit``."""
    if size > limit:
        raise Limit.COUNT.error(what, size, limit, model, things=things)


@contextlib.asynccontextmanager
async def refusal_delay() -> AsyncIterator[None]:
    """Hold a :class:`LimitExceeded` escaping the block for :data:`REFUSAL_DELAY_S` (the loop
    is free meanwhile), then let it go on to be answered."""
    try:
        yield
    except LimitExceeded:
        await asyncio.sleep(REFUSAL_DELAY_S)
        raise
