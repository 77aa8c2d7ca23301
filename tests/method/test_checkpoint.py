"""Checkpoint folders: the save/load round trip and every refusal ``load_model`` promises."""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from geco.checkpoint import (
    CARD_FILE,
    CONFIG_FILE,
    WEIGHTS_FILE,
    load_config,
    load_model,
    load_state_dict,
    save_checkpoint,
)
from geco.config import GeCOConfig
from geco.errors import CheckpointError, GeCOError
from geco.model import GeCOModel

# --- helpers ----------------------------------------------------------------------------------


def _perturbed_model(cfg: GeCOConfig, seed: int = 3) -> GeCOModel:
    """A model whose every weight is off its initial value (zero-initialised layers included)."""
    torch.manual_seed(seed)
    model = GeCOModel(cfg)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.1 * torch.randn(p.shape, generator=g))
    return model.eval()


def _batch(cfg: GeCOConfig, size: int = 5, seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    batch: dict[str, torch.Tensor] = {}
    for feature in cfg.observation.features:
        if feature.kind == "state":
            batch[feature.key] = torch.randn(size, *feature.shape, generator=g)
        elif feature.kind == "image":
            batch[feature.key] = torch.randint(0, 256, (size, *feature.shape), generator=g).to(
                torch.uint8
            )
        else:
            count = len(cfg.observation.prompts) + 1  # index 0 is the null prompt
            batch[feature.key] = torch.randint(0, count, (size,), generator=g)
    return batch


def _field(model: GeCOModel, cfg: GeCOConfig, seed: int = 2) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(5, cfg.action.horizon, cfg.action.dim, generator=g)
    with torch.no_grad():
        return model.geco_field(x, model.encode(_batch(cfg)))


# --- the round trip ---------------------------------------------------------------------------


def test_round_trip_gives_identical_tensors_config_and_outputs(
    tmp_path: Path, tiny_config: GeCOConfig
) -> None:
    model = _perturbed_model(tiny_config)
    folder = save_checkpoint(tmp_path / "ckpt", tiny_config, model.state_dict())
    assert folder == tmp_path / "ckpt"
    assert {p.name for p in folder.iterdir()} == {CONFIG_FILE, WEIGHTS_FILE, CARD_FILE}

    cfg, loaded = load_model(folder)
    assert cfg == tiny_config
    assert load_config(folder) == tiny_config
    assert not loaded.training, "load_model returns the model in eval mode"

    original, restored = model.state_dict(), loaded.state_dict()
    assert restored.keys() == original.keys()
    for key, tensor in original.items():
        assert restored[key].dtype == tensor.dtype, key
        assert torch.equal(restored[key], tensor), key
    assert torch.equal(_field(loaded, cfg), _field(model, tiny_config))


def test_round_trip_of_a_trained_checkpoint(tmp_path: Path, tiny_checkpoint: Path) -> None:
    cfg, model = load_model(tiny_checkpoint)
    assert cfg.provenance["steps"] == 5
    copy = save_checkpoint(tmp_path / "again", cfg, model.state_dict())
    cfg2, model2 = load_model(copy)
    assert cfg2 == cfg
    saved = load_state_dict(tiny_checkpoint)
    for key, tensor in model2.state_dict().items():
        assert torch.equal(tensor, saved[key]), key
    assert torch.equal(_field(model2, cfg2), _field(model, cfg))


def test_save_keeps_other_files_and_replaces_its_own(
    tmp_path: Path, tiny_checkpoint: Path, tiny_config: GeCOConfig
) -> None:
    folder = tmp_path / "ckpt"
    shutil.copytree(tiny_checkpoint, folder)
    assert (folder / "train_state").is_dir()
    model = _perturbed_model(tiny_config, seed=7)
    save_checkpoint(folder, tiny_config, model.state_dict(), card="# custom card\n")
    assert (folder / "train_state" / "state.json").is_file()
    assert (folder / CARD_FILE).read_text() == "# custom card\n"
    _, loaded = load_model(folder)
    assert torch.equal(_field(loaded, tiny_config), _field(model, tiny_config))
    # Staging folders are cleaned up.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]


def test_model_card_describes_the_checkpoint(tiny_checkpoint: Path) -> None:
    card = (tiny_checkpoint / CARD_FILE).read_text()
    assert "`mlp` field network" in card
    assert "observation/state" in card and "prompt" in card
    assert "float32 [4, 2]" in card


# --- refusals ---------------------------------------------------------------------------------


def _edit_config(folder: Path, edit: Callable[[dict], object]) -> None:
    file = folder / CONFIG_FILE
    raw = json.loads(file.read_text())
    edit(raw)
    file.write_text(json.dumps(raw))


def _read_weights(file: Path) -> dict[str, torch.Tensor]:
    # load_file maps the file into memory: copy before the file is rewritten under the tensors.
    return {k: v.clone() for k, v in load_file(str(file)).items()}


def _edit_weights(folder: Path, edit: Callable[[dict[str, torch.Tensor]], object]) -> None:
    file = folder / WEIGHTS_FILE
    tensors = _read_weights(file)
    edit(tensors)
    save_file(tensors, str(file))


def _set(path: str, value: object) -> Callable[[dict], None]:
    def edit(raw: dict) -> None:
        *parents, last = path.split(".")
        node = raw
        for name in parents:
            node = node[name]
        node[last] = value

    return edit


def _truncate(folder: Path) -> None:
    file = folder / WEIGHTS_FILE
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])


def _garble_header(folder: Path) -> None:
    # Bytes 0-7 are the header length; the JSON header follows.
    file = folder / WEIGHTS_FILE
    data = bytearray(file.read_bytes())
    data[8:48] = b"\xff\xfe garbage \x00\x01" * 2 + b"\xff" * 16
    file.write_bytes(bytes(data))


def _garble_length(folder: Path) -> None:
    file = folder / WEIGHTS_FILE
    data = bytearray(file.read_bytes())
    data[0:8] = b"\xff" * 8
    file.write_bytes(bytes(data))


def _resize(tensors: dict[str, torch.Tensor]) -> None:
    key = "network.input.weight"
    tensors[key] = torch.zeros(tensors[key].shape[0] + 1, *tensors[key].shape[1:])


def _nan(tensors: dict[str, torch.Tensor]) -> None:
    tensors["network.output.1.weight"] = tensors["network.output.1.weight"].clone()
    tensors["network.output.1.weight"].view(-1)[0] = float("nan")


def _inf(tensors: dict[str, torch.Tensor]) -> None:
    tensors["encoder.feature_embedding"] = torch.full_like(
        tensors["encoder.feature_embedding"], float("inf")
    )


# (damage, file named in the message, regex the message must match)
REFUSALS: dict[str, tuple[Callable[[Path], object], str, str]] = {
    "config.json missing": (lambda f: (f / CONFIG_FILE).unlink(), CONFIG_FILE, "missing"),
    "model.safetensors missing": (lambda f: (f / WEIGHTS_FILE).unlink(), WEIGHTS_FILE, "missing"),
    "config.json not JSON": (
        lambda f: (f / CONFIG_FILE).write_text('{"format": "geco-checkpoint",'),
        CONFIG_FILE,
        "not valid JSON",
    ),
    "config.json not UTF-8": (
        lambda f: (f / CONFIG_FILE).write_bytes(b"\xff\xfe{}"),
        CONFIG_FILE,
        "not valid JSON",
    ),
    "config.json a JSON list": (
        lambda f: (f / CONFIG_FILE).write_text("[1, 2, 3]"),
        CONFIG_FILE,
        "JSON object",
    ),
    "unknown top-level field": (
        lambda f: _edit_config(f, _set("nmae", "typo")),
        CONFIG_FILE,
        r"nmae.*(Extra inputs|not permitted)",
    ),
    "unknown nested field": (
        lambda f: _edit_config(f, _set("network.hiden_dim", 32)),
        CONFIG_FILE,
        r"network\..*hiden_dim.*(Extra inputs|not permitted)",
    ),
    "unknown format_version": (
        lambda f: _edit_config(f, _set("format_version", 99)),
        CONFIG_FILE,
        r"format_version.*99.*version",
    ),
    "unknown format": (
        lambda f: _edit_config(f, _set("format", "other-format")),
        CONFIG_FILE,
        r"format: Input should be 'geco-checkpoint'",
    ),
    "missing required field": (
        lambda f: _edit_config(f, lambda raw: raw.pop("action")),
        CONFIG_FILE,
        r"action.*required",
    ),
    "action.horizon zero": (
        lambda f: _edit_config(f, _set("action.horizon", 0)),
        CONFIG_FILE,
        r"action\.horizon.*greater than 0",
    ),
    "dit1d heads do not divide d_model": (
        lambda f: _edit_config(
            f, _set("network", {"kind": "dit1d", "d_model": 30, "n_heads": 4, "depth": 1})
        ),
        CONFIG_FILE,
        r"network.*d_model \(30\) must be divisible by n_heads \(4\)",
    ),
    "unknown network kind": (
        lambda f: _edit_config(f, _set("network.kind", "lstm")),
        CONFIG_FILE,
        r"network.*lstm|network.*tag",
    ),
    "time conditioning contradicts objective": (
        lambda f: _edit_config(f, _set("objective.kind", "rf")),
        CONFIG_FILE,
        r"time_conditioning",
    ),
    "truncated weights": (_truncate, WEIGHTS_FILE, "truncated or corrupted"),
    "empty weights": (
        lambda f: (f / WEIGHTS_FILE).write_bytes(b""),
        WEIGHTS_FILE,
        "truncated or corrupted",
    ),
    "corrupted header": (_garble_header, WEIGHTS_FILE, "truncated or corrupted"),
    "corrupted header length": (_garble_length, WEIGHTS_FILE, "truncated or corrupted"),
    "tensor of the wrong shape": (
        lambda f: _edit_weights(f, _resize),
        WEIGHTS_FILE,
        r"'network\.input\.weight' has shape \[\d+, \d+\].*needs \[\d+, \d+\]",
    ),
    "missing tensor": (
        lambda f: _edit_weights(f, lambda t: t.pop("network.output.0.bias")),
        WEIGHTS_FILE,
        r"missing \['network\.output\.0\.bias'\]",
    ),
    "unexpected tensor": (
        lambda f: _edit_weights(f, lambda t: t.update({"network.extra.weight": torch.zeros(3)})),
        WEIGHTS_FILE,
        r"unexpected \['network\.extra\.weight'\]",
    ),
    "tensor of the wrong dtype": (
        lambda f: _edit_weights(
            f, lambda t: t.update({"network.input.bias": t["network.input.bias"].double()})
        ),
        WEIGHTS_FILE,
        r"'network\.input\.bias' has dtype torch\.float64, expected torch\.float32",
    ),
    "NaN in weights": (
        lambda f: _edit_weights(f, _nan),
        WEIGHTS_FILE,
        r"'network\.output\.1\.weight' contains NaN",
    ),
    "Inf in weights": (
        lambda f: _edit_weights(f, _inf),
        WEIGHTS_FILE,
        r"'encoder\.feature_embedding' contains NaN or Inf",
    ),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_damaged_checkpoint_is_refused_naming_file_and_problem(
    case: str, tmp_path: Path, tiny_checkpoint: Path
) -> None:
    damage, file_name, problem = REFUSALS[case]
    folder = Path(shutil.copytree(tiny_checkpoint, tmp_path / "ckpt"))
    damage(folder)
    with pytest.raises(CheckpointError) as info:
        load_model(folder)
    error = info.value
    message = str(error)
    assert error.path == str(folder / file_name)
    assert message.startswith(str(folder / file_name) + ": ")
    assert re.search(problem, message), message
    assert isinstance(error, GeCOError)


def test_missing_folder_is_refused(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-checkpoint"
    for load in (load_model, load_config, load_state_dict):
        with pytest.raises(CheckpointError, match="no such directory") as info:
            load(missing)
        assert info.value.path == str(missing)
        assert str(missing) in str(info.value)


def test_a_file_instead_of_a_folder_is_refused(tmp_path: Path) -> None:
    file = tmp_path / "model.safetensors"
    file.write_bytes(b"not a folder")
    with pytest.raises(CheckpointError, match="not a checkpoint folder"):
        load_model(file)


def test_config_refusals_also_come_from_load_config(tmp_path: Path, tiny_checkpoint: Path) -> None:
    folder = Path(shutil.copytree(tiny_checkpoint, tmp_path / "ckpt"))
    _edit_config(folder, _set("sampler.step_sizes", [0.1, -0.2]))
    with pytest.raises(CheckpointError, match=r"config\.json: invalid config: sampler\.step_sizes"):
        load_config(folder)


class _Payload:
    """Unpickling this would create ``path``: the proof that a loader ran pickle."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return os.mkdir, (str(self.path),)


def test_the_pickle_payload_is_live(tmp_path: Path) -> None:
    """The probe below means something: unpickling ``_Payload`` does run code."""
    sentinel = tmp_path / "ran"
    pickle.loads(pickle.dumps(_Payload(sentinel)))
    assert sentinel.is_dir()


@pytest.mark.parametrize("writer", ["torch.save", "torch.save legacy", "pickle"])
def test_pickled_weights_are_refused_not_unpickled(
    writer: str, tmp_path: Path, tiny_checkpoint: Path
) -> None:
    folder = Path(shutil.copytree(tiny_checkpoint, tmp_path / "ckpt"))
    sentinel = tmp_path / "unpickled"
    file = folder / WEIGHTS_FILE
    payload = {**_read_weights(file), "payload": _Payload(sentinel)}
    if writer == "torch.save":
        torch.save(payload, file)
    elif writer == "torch.save legacy":
        torch.save(payload, file, _use_new_zipfile_serialization=False)
    else:
        file.write_bytes(pickle.dumps(payload))
    assert not sentinel.exists()
    with pytest.raises(CheckpointError, match="truncated or corrupted") as info:
        load_model(folder)
    assert info.value.path == str(file)
    assert not sentinel.exists(), "the checkpoint loader unpickled the weights file"
