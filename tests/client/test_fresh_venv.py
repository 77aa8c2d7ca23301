"""The client installed alone into a fresh virtual environment (no torch there) talks to the
real server, started from the project's environment, on every transport."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from integration.support import ROOT, ServerProcess

import geco_client

from .support import API_KEY, mt10_observation, urls

ROBOT_SCRIPT = """
import json, sys
import numpy as np
try:
    import torch  # noqa: F401
    sys.exit("torch is importable in the client's environment")
except ImportError:
    pass
import geco_client
out = {"file": geco_client.__file__}
for name, url in json.loads(sys.argv[1]).items():
    with geco_client.connect(url, sys.argv[2], timeout=30) as policy:
        obs = {"observation/state": np.asarray(json.loads(sys.argv[3]), np.float32),
               "prompt": "close the drawer", "seed": 7}
        reply = policy.infer(obs)
        out[name] = {"keys": sorted(reply), "actions": reply["actions"].tolist(),
                     "nfe": reply["nfe"]}
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv without system site packages holding only ``geco-client[grpc]``."""
    root = tmp_path_factory.mktemp("venv")
    source = root / "client-src"  # build from a copy: leave the checkout untouched
    shutil.copytree(ROOT / "client", source, ignore=shutil.ignore_patterns("*.egg-info", "build"))
    venv = root / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
         f"{source}[grpc]"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if install.returncode:
        pytest.fail(f"pip install of the client failed:\n{install.stdout}\n{install.stderr}")
    return python


@pytest.mark.timeout(600)  # its own bounds: venv 120 s + pip install 300 s + the run 120 s
@pytest.mark.fresh_venv
def test_the_client_alone_talks_to_the_server_on_every_transport(
    client_venv: Path, shared_server: ServerProcess, tmp_path: Path
) -> None:
    obs = mt10_observation(3)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    done = subprocess.run(
        [str(client_venv), "-c", ROBOT_SCRIPT, json.dumps(urls(shared_server)), API_KEY,
         json.dumps(obs["observation/state"].tolist())],
        capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert str(client_venv.parent.parent) in out["file"]  # the venv's copy, not the checkout
    with geco_client.connect(urls(shared_server)["ws"], API_KEY) as policy:
        expected = policy.infer({**obs, "seed": 7})
    for name in ("ws", "http", "grpc"):
        assert out[name]["keys"] == sorted(expected), name
        assert out[name]["nfe"] == expected["nfe"]
        np.testing.assert_allclose(out[name]["actions"], expected["actions"], rtol=0, atol=0)
