"""The committed generated code in ``client/geco_client/proto`` matches ``protos/``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _generator():
    spec = importlib.util.spec_from_file_location("generate_protos", ROOT / "protos/generate.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_generated_code_is_fresh(tmp_path: Path) -> None:
    generator = _generator()
    written = generator.generate(tmp_path)
    assert written, "nothing generated"
    stale = []
    for path in written:
        relative = path.relative_to(tmp_path)
        committed = ROOT / "client" / relative
        if not committed.exists() or committed.read_bytes() != path.read_bytes():
            stale.append(str(relative))
    assert not stale, f"generated code is stale, run `make proto`: {stale}"


def test_generated_packages_are_listed_in_the_client_distribution() -> None:
    text = (ROOT / "client/pyproject.toml").read_text()
    for package in sorted({str(Path(p).parent) for p in _generator().GENERATED}):
        dotted = package.replace("/", ".")
        assert f'"{dotted}"' in text, f"{dotted} missing from client/pyproject.toml packages"
        assert (ROOT / "client" / package / "__init__.py").exists()
