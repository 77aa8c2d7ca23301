"""The codec state of one server: what decoding its models' requests needs, built once.

``main`` builds a :class:`ServedCodec` from the repository and the settings, with the service,
and every transport reads it (``service.codec``): the byte and count limits of each model's
requests, the decoder (its thread pool and budget of bytes in decode), and each model's image
features.
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any

from geco_server.codec.images import ImageSpec, decode_images, image_specs
from geco_server.codec.limits import DecodeLimits, ServedLimits
from geco_server.codec.offload import DecodeBudget, Decoder
from geco_server.runtime.metadata import ModelMetadata
from geco_server.runtime.settings import ServerSettings


@dataclass(frozen=True)
class ServedCodec:
    """``limits``: every served model's; ``decoder``: runs big decodes off the event loop,
    ``--max-request-bytes`` bytes at most at once; ``images``: each model's image features."""

    limits: ServedLimits
    decoder: Decoder
    images: Mapping[str, Mapping[str, ImageSpec]]

    @classmethod
    def build(
        cls,
        metadata: Mapping[str, ModelMetadata],
        settings: ServerSettings,
        default: str | None = None,
    ) -> ServedCodec:
        return cls(
            limits=DecodeLimits.for_models(metadata, settings, default),
            decoder=Decoder(DecodeBudget(settings.max_request_bytes)),
            images={name: image_specs(meta) for name, meta in metadata.items()},
        )

    async def decode_images(
        self, model: str, observation: Mapping[str, Any], connection: Hashable | None = None
    ) -> Mapping[str, Any]:
        """``observation`` of ``model`` with every encoded image decoded (``codec/images``)."""
        return await decode_images(self.images[model], self.decoder, observation, connection)

    def close(self) -> None:
        self.decoder.close()
