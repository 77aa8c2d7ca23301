"""The ``geco`` command: help texts, every subcommand end to end, and its error paths."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from geco import cli
from geco.checkpoint import load_config, load_state_dict
from geco.cli import main
from geco.data import EpisodeDataset
from geco.toy import IMAGE_KEY, PROMPT_KEY, STATE_KEY
from geco.training import STATE_DIR

ROOT = Path(__file__).resolve().parents[2]
SUBCOMMANDS = ["train", "finetune", "calibrate", "infer", "toy-data"]
#: The server's console script, installed beside this interpreter (``pip install -e .``).
GECO_SERVE = Path(sys.executable).with_name("geco-serve")
#: Flags of the server that its help must list, under either name.
SERVER_FLAGS = ["--model-repository", "--http-port", "--grpc-port", "--device", "--batching"]

#: A model and a run small enough to take well under a second.
TINY = [
    "--steps", "3",
    "--batch-size", "16",
    "--horizon", "4",
    "--network-config", '{"hidden_dim": 32, "depth": 1}',
    "--embed-dim", "16",
    "--no-progress",
]  # fmt: skip


def _env() -> dict[str, str]:
    paths = [str(ROOT), str(ROOT / "server"), str(ROOT / "client")]
    if os.environ.get("PYTHONPATH"):
        paths.append(os.environ["PYTHONPATH"])
    return {**os.environ, "PYTHONPATH": os.pathsep.join(paths)}


def _train(data: Path, output: Path, *extra: str) -> int:
    return main(["train", "--data", str(data), "--output", str(output), *TINY, *extra])


# --- help ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def help_runs() -> dict[str, subprocess.CompletedProcess[str]]:
    """``python -m geco.cli [SUB] --help`` for the top level, each subcommand and ``serve``, and
    ``geco-serve --help``, started together (each process pays the torch import once; in
    parallel they cost about one)."""
    geco = [sys.executable, "-m", "geco.cli"]
    commands = {"": geco, **{sub: [*geco, sub] for sub in [*SUBCOMMANDS, "serve"]}}
    if GECO_SERVE.is_file():
        commands["geco-serve"] = [str(GECO_SERVE)]
    procs = {
        name: subprocess.Popen(
            [*args, "--help"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(),
            cwd=ROOT,
        )
        for name, args in commands.items()
    }
    runs = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=120)
        runs[name] = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
    return runs


def test_top_level_help(help_runs: dict[str, subprocess.CompletedProcess[str]]) -> None:
    run = help_runs[""]
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("usage: geco")
    for sub in SUBCOMMANDS:
        assert sub in run.stdout


@pytest.mark.parametrize("sub", SUBCOMMANDS)
def test_subcommand_help(sub: str, help_runs: dict[str, subprocess.CompletedProcess[str]]) -> None:
    run = help_runs[sub]
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith(f"usage: geco {sub}")
    assert run.stderr == ""


def test_serve_help_is_the_servers(
    help_runs: dict[str, subprocess.CompletedProcess[str]],
) -> None:
    """``geco serve`` is an alias of the server's ``geco-serve``: the same help, flags and all."""
    if "geco-serve" not in help_runs:
        pytest.skip(f"no {GECO_SERVE} (the project is not installed in this environment)")
    alias, script = help_runs["serve"], help_runs["geco-serve"]
    for run in (alias, script):
        assert run.returncode == 0, run.stderr
        assert run.stdout.startswith("usage: geco-serve"), run.stdout[:200]
        for flag in SERVER_FLAGS:
            assert flag in run.stdout
    assert alias.stdout == script.stdout
    assert "serve" in help_runs[""].stdout and "geco-serve" in help_runs[""].stdout


class _EntryPoint:
    def __init__(self, target: object) -> None:
        self.target = target

    def load(self) -> object:
        return self.target


def test_serve_passes_the_arguments_and_the_exit_code_through(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    calls: list[list[str]] = []

    def server_main(argv: list[str]) -> int:
        calls.append(argv)
        return 3

    def entry_points(**select: str) -> list[_EntryPoint]:
        assert select == {"group": "console_scripts", "name": "geco-serve"}
        return [_EntryPoint(server_main)]

    monkeypatch.setattr(cli, "entry_points", entry_points)
    assert main(["serve", "--model-repository", "m", "--http-port", "0"]) == 3
    assert calls == [["--model-repository", "m", "--http-port", "0"]]
    # The server's own console script returns None for success (sys.exit semantics).
    monkeypatch.setattr(cli, "entry_points", lambda **_: [_EntryPoint(lambda argv: None)])
    assert main(["serve"]) == 0


def test_serve_without_the_server_installed(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli, "entry_points", lambda **_: [])
    assert main(["serve", "--help"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("geco serve: error: ") and "geco-serve" in err and "install" in err


def test_missing_required_argument_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["train", "--output", "x"])
    assert info.value.code == 2
    assert "--data" in capsys.readouterr().err


# --- end to end, in process ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def cli_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "toy"
    assert main(["toy-data", "--output", str(path), "--episodes-per-label", "16", "--prompt"]) == 0
    return path


@pytest.fixture(scope="module")
def cli_checkpoint(tmp_path_factory: pytest.TempPathFactory, cli_data: Path) -> Path:
    """A GeCO checkpoint trained by ``geco train``; copy it before changing it."""
    output = tmp_path_factory.mktemp("cli") / "geco"
    assert _train(cli_data, output) == 0
    return output


@pytest.fixture(scope="module")
def cli_rf_checkpoint(tmp_path_factory: pytest.TempPathFactory, cli_data: Path) -> Path:
    output = tmp_path_factory.mktemp("cli") / "rf"
    assert _train(cli_data, output, "--objective", "rf") == 0
    return output


def test_toy_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "toy"
    args = ["toy-data", "--output", str(out), "--episodes-per-label", "2", "--prompt", "--image"]
    assert main(args) == 0
    assert f"toy dataset written to {out}" in capsys.readouterr().out
    ds = EpisodeDataset(out)
    assert len(ds) == 3 * 2 * 4
    assert [f.key for f in ds.meta.features] == [STATE_KEY, IMAGE_KEY, PROMPT_KEY]
    assert ds.columns[IMAGE_KEY].dtype == torch.uint8


def test_train_writes_the_requested_model(cli_checkpoint: Path, cli_data: Path) -> None:
    cfg = load_config(cli_checkpoint)
    assert cfg.network.kind == "mlp"
    assert (cfg.network.hidden_dim, cfg.network.depth) == (32, 1)
    assert cfg.network.time_conditioning is False
    assert cfg.objective.kind == "geco" and cfg.objective.fixed_time is None
    assert (cfg.objective.scale, cfg.objective.alpha) == (4.0, 0.8)
    assert cfg.encoder.embed_dim == 16
    assert cfg.action.horizon == 4 and cfg.action.steps_per_call == 4  # capped at the horizon
    assert cfg.observation.prompts == tuple(f"go to target {i}" for i in range(3))
    assert cfg.provenance["steps"] == 3
    assert cfg.provenance["data"] == str(cli_data)
    assert cfg.ood.score_threshold is None
    assert (cli_checkpoint / STATE_DIR / "state.json").is_file()
    assert (cli_checkpoint / "README.md").is_file()


def test_train_prints_where_it_wrote(
    tmp_path: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ckpt"
    assert _train(cli_data, out, "--steps", "1", "--name", "my-policy") == 0
    assert f"checkpoint written to {out}" in capsys.readouterr().out
    assert load_config(out).name == "my-policy"


def test_infer(cli_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["infer", str(cli_checkpoint), "--data", str(cli_data), "--calls", "4"]
    assert main([*args, "--max-steps", "5"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split()[:4] == ["call", "nfe", "converged", "ood_score"]
    rows = lines[1:-1]
    assert [row.split()[0] for row in rows] == ["0", "1", "2", "3"]
    assert all(1 <= int(row.split()[1]) <= 5 for row in rows)
    assert lines[-1].startswith("mean NFE") and "(K_max 5)" in lines[-1]


def test_calibrate_sets_the_thresholds(
    tmp_path: Path, cli_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = Path(shutil.copytree(cli_checkpoint, tmp_path / "ckpt"))
    weights = load_state_dict(ckpt)
    args = ["calibrate", str(ckpt), "--data", str(cli_data), "--max-calls", "24"]
    assert main([*args, "--quantile", "0.8"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["calls"] == 24
    cfg = load_config(ckpt)
    assert cfg.ood.score_threshold is not None and cfg.ood.score_threshold > 0
    assert summary["score_threshold"] == pytest.approx(cfg.ood.score_threshold)
    assert cfg.ood.moving_average.threshold is not None
    assert cfg.ood.leaky_bucket.capacity is not None
    assert cfg.ood.calibration["data"] == str(cli_data)
    assert cfg.ood.calibration["quantile"] == 0.8
    # Only the config changed: same weights, same everything else.
    restored = load_state_dict(ckpt)
    assert all(torch.equal(restored[k], v) for k, v in weights.items())
    assert cfg.model_copy(update={"ood": load_config(cli_checkpoint).ood}) == load_config(
        cli_checkpoint
    )
    # And the calibrated checkpoint still serves.
    assert main(["infer", str(ckpt), "--data", str(cli_data), "--calls", "2"]) == 0


def test_rf_train_then_finetune_plug_and_play(
    tmp_path: Path, cli_rf_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rf = load_config(cli_rf_checkpoint)
    assert rf.objective.kind == "rf" and rf.network.time_conditioning is True

    out = tmp_path / "pnp"
    args = ["finetune", "--from", str(cli_rf_checkpoint), "--data", str(cli_data)]
    args += ["--output", str(out), "--steps", "2", "--batch-size", "16", "--no-progress"]
    assert main(args) == 0
    assert f"GeCO checkpoint written to {out}" in capsys.readouterr().out
    cfg = load_config(out)
    assert cfg.objective.kind == "geco"
    assert cfg.objective.fixed_time == 0.0
    assert cfg.network.time_conditioning is True
    assert cfg.network == rf.network and cfg.action == rf.action
    assert cfg.name == f"{rf.name}-geco"
    assert cfg.provenance["finetuned_from"] == rf.name
    assert cfg.provenance["steps"] == 2
    assert main(["infer", str(out), "--data", str(cli_data), "--calls", "2"]) == 0


def test_rf_checkpoint_infers_and_calibrates(
    tmp_path: Path, cli_rf_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = Path(shutil.copytree(cli_rf_checkpoint, tmp_path / "rf"))
    assert main(["infer", str(ckpt), "--data", str(cli_data), "--calls", "3"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert all(row.split()[1] == "10" for row in lines[1:-1])  # rf_steps Euler steps
    assert main(["calibrate", str(ckpt), "--data", str(cli_data), "--max-calls", "8"]) == 0
    assert load_config(ckpt).ood.score_threshold is not None


def test_train_resume_continues_exactly(tmp_path: Path, cli_data: Path) -> None:
    resumed, straight = tmp_path / "resumed", tmp_path / "straight"
    assert _train(cli_data, resumed) == 0
    assert json.loads((resumed / STATE_DIR / "state.json").read_text())["step"] == 3
    assert _train(cli_data, resumed, "--steps", "5", "--resume") == 0
    assert json.loads((resumed / STATE_DIR / "state.json").read_text())["step"] == 5
    assert load_config(resumed).provenance["steps"] == 5

    # Every step is a pure function of (seed, step) and the warm-up covers all 5 steps, so the
    # resumed run ends exactly where an uninterrupted one does.
    assert _train(cli_data, straight, "--steps", "5") == 0
    a, b = load_state_dict(resumed), load_state_dict(straight)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


# --- error paths --------------------------------------------------------------------------------


def _error(capsys: pytest.CaptureFixture[str], command: str) -> str:
    captured = capsys.readouterr()
    assert captured.err.startswith(f"geco {command}: error: "), captured.err
    return captured.err


def test_train_on_a_missing_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "no-data"
    assert _train(missing, tmp_path / "out") == 2
    err = _error(capsys, "train")
    assert str(missing / "dataset.json") in err and "missing" in err
    assert not (tmp_path / "out").exists()


def test_calibrate_a_missing_checkpoint(
    tmp_path: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "no-ckpt"
    assert main(["calibrate", str(missing), "--data", str(cli_data)]) == 2
    err = _error(capsys, "calibrate")
    assert str(missing) in err and "no such directory" in err


def test_infer_a_damaged_checkpoint(
    tmp_path: Path, cli_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ckpt = Path(shutil.copytree(cli_checkpoint, tmp_path / "ckpt"))
    (ckpt / "config.json").write_text("[]")
    assert main(["infer", str(ckpt), "--data", str(cli_data)]) == 2
    err = _error(capsys, "infer")
    assert "config.json" in err and "JSON object" in err


@pytest.mark.parametrize(
    ("network_config", "problem"),
    [
        ("[1, 2]", "--network-config must be a JSON object"),
        ('"mlp"', "--network-config must be a JSON object"),
        ('{"hiden_dim": 32}', "hiden_dim"),
        ('{"hidden_dim": 0}', "hidden_dim"),
        ("{", "Expecting property name"),
    ],
)
def test_bad_network_config(
    network_config: str,
    problem: str,
    tmp_path: Path,
    cli_data: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["--network-config", network_config]
    assert _train(cli_data, tmp_path / "out", *args) == 2
    assert problem in _error(capsys, "train")
    assert not (tmp_path / "out").exists()


def test_network_config_may_not_set_time_conditioning(
    tmp_path: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--network-config", '{"time_conditioning": true}']
    assert _train(cli_data, tmp_path / "out", *args) == 2
    assert "time_conditioning" in _error(capsys, "train")


def test_finetune_from_a_geco_checkpoint_trains_warm_iterates(
    tmp_path: Path, cli_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["finetune", "--from", str(cli_checkpoint), "--data", str(cli_data)]
    run = [*args, "--steps", "1", "--no-progress", "--warm-noise", "0.02,0.3"]
    assert main([*run, "--output", str(tmp_path / "out")]) == 0
    cfg = load_config(tmp_path / "out")
    assert cfg.objective.kind == "geco" and cfg.objective.warm_fraction == 0.5  # the default
    assert cfg.objective.warm_noise == (0.02, 0.3)
    assert cfg.sampler == load_config(cli_checkpoint).sampler
    assert cfg.provenance["finetuned_from"] == str(cli_checkpoint)
    assert main([*args, "--output", str(tmp_path / "bad"), "--warm-noise", "0.1"]) == 2
    assert "--warm-noise must be two numbers" in _error(capsys, "finetune")
    assert not (tmp_path / "bad").exists()


def test_resume_without_training_state(
    tmp_path: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _train(cli_data, tmp_path / "fresh", "--resume") == 2
    err = _error(capsys, "train")
    assert str(tmp_path / "fresh" / STATE_DIR) in err and "no training state" in err


def test_resume_with_a_different_model(
    tmp_path: Path, cli_checkpoint: Path, cli_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = Path(shutil.copytree(cli_checkpoint, tmp_path / "ckpt"))
    assert _train(cli_data, out, "--steps", "5", "--resume", "--embed-dim", "8") == 2
    assert "different model config" in _error(capsys, "train")
