"""The peer: the same GeCOPolicy behind openpi's own WebSocket server (``openpi-server`` 0.1.0).

Wrapped in openpi's ``BasePolicy`` (``infer(obs) -> dict``) and served by
``openpi_server.websocket_policy_server.WebsocketPolicyServer`` unchanged, exactly as a user
would serve a policy with it: one request at a time, inference on the event loop.
Usage: ``python openpi_peer.py --checkpoint DIR --port N [--threads 1] [--device cpu]``.
"""

from __future__ import annotations

import argparse
import logging
from typing import Any

import torch
from openpi_client.base_policy import BasePolicy
from openpi_server.websocket_policy_server import WebsocketPolicyServer

from geco.policy import GeCOPolicy, PolicyRequest
from geco_server.runtime.metadata import ModelMetadata
from geco_server.runtime.warmup import warm_up


class OpenpiGeCOPolicy(BasePolicy):
    """openpi's policy interface over a ``GeCOPolicy``: the observation in, the chunk out."""

    def __init__(self, policy: GeCOPolicy) -> None:
        self.policy = policy

    def infer(self, obs: dict) -> dict:
        seed = obs.get("seed")
        request = PolicyRequest(obs, seed=None if seed is None else int(seed))
        out = self.policy.infer([request])[0]
        response: dict[str, Any] = {"actions": out.actions, "nfe": out.nfe}
        response["ood_score"], response["converged"] = out.ood_score, out.converged
        return response


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    policy = GeCOPolicy.from_checkpoint(args.checkpoint, args.device)
    warm_up(policy)
    metadata = ModelMetadata.of(policy.cfg.name, policy).wire()
    server = WebsocketPolicyServer(OpenpiGeCOPolicy(policy), "127.0.0.1", args.port, metadata)
    server.serve_forever()


if __name__ == "__main__":
    main()
