"""What a checkpoint sees of a Meta-World episode, read off its observation features.

The observation builder is the client's (:class:`geco_client.sim.views.Views`: the state cut
to the model's width, frames rendered only for the observations that are sent), so
``geco-robot`` and the evaluations here build the same observations. This one adds what only
evaluations need: a shift of what the policy is told (``geco.sim.shifts``), and an optional
JPEG round trip of each frame before the policy sees it, as a robot sending JPEG causes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from geco.config import ObservationFeature
from geco.sim.camera import jpeg_roundtrip
from geco.sim.shifts import observe
from geco_client.sim import views as _views
from geco_client.sim.views import STATE_WIDTHS

__all__ = ["STATE_WIDTHS", "Views"]


@dataclass(frozen=True)
class Views(_views.Views):
    """The observation builder of one checkpoint, its frames optionally through JPEG."""

    jpeg_quality: int | None = None  # encode + decode each frame before the policy sees it
    jpeg_subsampling: str = "4:2:0"  # its chroma subsampling (geco.sim.camera.SUBSAMPLING)

    @classmethod
    def of(
        cls, features: Sequence[Any], jpeg_quality: int | None = None, subsampling: str = "4:2:0"
    ) -> Views:
        """From a checkpoint's observation features (``ObservationFeature`` or its dict)."""
        spec = [
            (f if isinstance(f, ObservationFeature) else ObservationFeature.model_validate(f))
            for f in features
        ]
        base = _views.Views.of_spec(
            [{"key": f.key, "kind": f.kind, "shape": list(f.shape)} for f in spec]
        )
        return cls(base.state_dim, base.cameras, jpeg_quality, subsampling)

    def frame(self, env: Any, camera: str, size: int) -> np.ndarray:
        frame = super().frame(env, camera, size)
        if self.jpeg_quality is None:
            return frame
        return jpeg_roundtrip(frame, self.jpeg_quality, self.jpeg_subsampling)

    def observe(
        self, env: Any, state: np.ndarray, task: str, shift: str = "none"
    ) -> dict[str, Any]:
        """The observation of ``env`` (its true state ``state``) under ``shift``."""
        return self.complete(env, observe(state, task, shift))
