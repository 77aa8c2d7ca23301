"""What a request carries besides the observation, as client and server both read it.

The server depends on the client distribution, so the constants of the wire that both sides
check live here (no torch, nothing of the server).
"""

from __future__ import annotations

#: Per-request parameters a request may carry besides the model's observation keys.
PARAMETER_KEYS = (
    "max_steps",
    "tolerance",
    "seed",
    "return_trace",
    "timeout",
    "prev_actions",
    "inference_delay",
)
#: The largest request ``seed`` (and sampler seed drawn when a request gives none): 2⁶³ − 1.
MAX_SEED = 2**63 - 1
