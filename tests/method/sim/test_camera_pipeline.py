"""The camera pipeline: frames rendered every K steps, proprioception only, chunks starting at
rendered frames, frames rendered at planning calls only, JPEG round trips, and the
``python -m benchmarks.metaworld.camera --quick`` run end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from geco.sim.camera import offscreen

offscreen()  # before this process imports mujoco

from geco.checkpoint import load_config  # noqa: E402
from geco.config import EncoderConfig, MLPConfig  # noqa: E402
from geco.data import EpisodeDataset  # noqa: E402
from geco.recipe import config_for_dataset  # noqa: E402
from geco.sim.camera import jpeg_roundtrip  # noqa: E402
from geco.sim.collect import collect  # noqa: E402
from geco.sim.envs import PROPRIO_DIM, STATE_KEY  # noqa: E402
from geco.sim.frames import RenderedSteps, jpeg_artefacts, random_shift  # noqa: E402
from geco.training import TrainConfig, Trainer  # noqa: E402

pytestmark = pytest.mark.timeout(240)
ROOT = Path(__file__).resolve().parents[3]
TASKS = ("reach-v3", "push-v3")
IMAGE = "observation/images/corner3"
EVERY = 4


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> EpisodeDataset:
    out = tmp_path_factory.mktemp("camera") / "data"
    collect(
        TASKS, 2, out, progress=False, cameras=("corner3",), image_size=24,
        render_every=EVERY, proprio=True,
    )  # fmt: skip
    return EpisodeDataset(out)


def test_collect_renders_every_kth_step_and_keeps_proprioception(
    dataset: EpisodeDataset,
) -> None:
    shapes = {f.key: f.shape for f in dataset.meta.features}
    assert shapes[STATE_KEY] == (PROPRIO_DIM,) and shapes[IMAGE] == (24, 24, 3)
    assert dataset.meta.info["render_every"] == EVERY
    images = dataset.columns[IMAGE]
    for start, end in dataset.episode_bounds():
        for step in range(start, end):  # held between renders, new at each rendered step
            anchor = start + (step - start) // EVERY * EVERY
            assert torch.equal(images[step], images[anchor])
        assert not torch.equal(images[start], images[start + EVERY])


def test_training_rows_are_the_rendered_steps(dataset: EpisodeDataset) -> None:
    rows = RenderedSteps(dataset)
    bounds = dataset.episode_bounds()
    assert len(rows) == sum(-(-(end - start) // EVERY) for start, end in bounds)
    index = torch.arange(len(rows))
    starts = rows.rows
    assert all((s - next(a for a, b in bounds if a <= s < b)) % EVERY == 0 for s in starts.tolist())
    assert torch.equal(rows.chunks(index, 16), dataset.chunks(starts, 16))
    assert torch.equal(rows.observations(index)[IMAGE], dataset.observations(starts)[IMAGE])


def test_random_shift_moves_each_image_within_its_pad_reproducibly() -> None:
    pixels = torch.arange(2 * 8 * 8 * 3, dtype=torch.int64).reshape(2, 8, 8, 3).to(torch.uint8)
    a = random_shift(pixels, 2, torch.Generator().manual_seed(1))
    b = random_shift(pixels, 2, torch.Generator().manual_seed(1))
    assert torch.equal(a, b) and a.shape == pixels.shape
    assert torch.equal(random_shift(pixels, 0, torch.Generator()), pixels)


def test_jpeg_roundtrip_keeps_the_shape_and_most_of_the_image() -> None:
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    frame[8:24, 8:24] = (200, 40, 40)
    out = jpeg_roundtrip(frame, 80)
    assert out.shape == frame.shape and out.dtype == np.uint8
    assert np.abs(out.astype(int) - frame).mean() < 8


def test_jpeg_roundtrip_is_what_the_wire_does() -> None:
    """The evaluation's round trip equals the robot's encoder and the server's decoder."""
    from geco_client.images import encode_jpeg
    from geco_server.codec.images import ImageSpec, decode_image

    frame = np.random.default_rng(0).integers(0, 256, (24, 24, 3), dtype=np.uint8)
    served = decode_image(ImageSpec("observation/images/corner3", (24, 24, 3)), encode_jpeg(frame))
    np.testing.assert_array_equal(jpeg_roundtrip(frame, 90), served)


def test_jpeg_artefacts_reach_a_share_of_the_frames_reproducibly() -> None:
    frames = torch.from_numpy(
        np.random.default_rng(1).integers(0, 256, (64, 16, 16, 3), dtype=np.uint8)
    )
    a = jpeg_artefacts(frames, (50, 95), 0.5, torch.Generator().manual_seed(3))
    b = jpeg_artefacts(frames, (50, 95), 0.5, torch.Generator().manual_seed(3))
    assert torch.equal(a, b) and a.shape == frames.shape and a.dtype == torch.uint8
    changed = (a != frames).flatten(1).any(1)
    assert 16 <= int(changed.sum()) <= 48  # about half, and the rest untouched
    assert torch.equal(jpeg_artefacts(frames, (50, 95), 0.0, torch.Generator()), frames)


def test_training_rows_put_jpeg_artefacts_in_the_frames(dataset: EpisodeDataset) -> None:
    plain, lossy = RenderedSteps(dataset), RenderedSteps(dataset, jpeg=(50, 60), jpeg_share=1.0)
    index = torch.arange(len(plain))
    assert torch.equal(lossy.chunks(index, 16), plain.chunks(index, 16))
    a, b = plain.observations(index)[IMAGE], lossy.observations(index)[IMAGE]
    assert (a != b).flatten(1).any(1).all()  # every frame, at q ≤ 60
    assert (a.float() - b.float()).abs().mean() < 12  # still the same scenes
    again = lossy.observations(index)[IMAGE]
    assert torch.equal(b, again)  # a training step stays a function of its batch
    for bad in ({"jpeg": (95, 50)}, {"jpeg": (0, 50)}, {"jpeg": (50, 90), "jpeg_share": 1.5}):
        with pytest.raises(ValueError, match=r"JPEG qualities|jpeg_share"):
            RenderedSteps(dataset, **bad)  # type: ignore[arg-type]


#: Run in a fresh interpreter: MuJoCo picks its GL backend at import, and this test process
#: may have imported it (through another test module) before ``offscreen()``.
COUNT_RENDERS = """
import json, sys
from geco.sim.camera import offscreen
offscreen()
from geco_client.sim import views
from geco.sim.planner import LocalPlanner
from geco.sim.rollout import EvalSettings, episode_specs, rollout
rendered = []
real = views.render
def counting(env, camera, size):
    rendered.append([camera, size])
    return real(env, camera, size)
views.render = counting
tasks = ("reach-v3", "push-v3")
settings = EvalSettings(tasks=tasks, episodes=1, episode_steps=24, progress=False, jpeg_quality=80)
results = rollout(LocalPlanner(sys.argv[1]), episode_specs(tasks, 1), settings)
print(json.dumps({"rendered": rendered, "calls": [len(r.nfe) for r in results],
                  "steps": [r.steps for r in results]}))
"""


def test_evaluation_renders_at_planning_calls_only(dataset: EpisodeDataset, tmp_path: Path) -> None:
    cfg = config_for_dataset(
        dataset, network=MLPConfig(hidden_dim=32, depth=1),
        encoder=EncoderConfig(embed_dim=16, image_channels=(8,)),
    )  # fmt: skip
    train = TrainConfig(steps=5, batch_size=16, progress=False)
    checkpoint = Trainer(cfg, train, RenderedSteps(dataset, shift=2), tmp_path / "ckpt").run()
    command = [sys.executable, "-c", COUNT_RENDERS, str(checkpoint)]
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads(run.stdout.strip().splitlines()[-1])
    calls = sum(report["calls"])
    assert calls == sum(-(-steps // 8) for steps in report["steps"])
    assert report["rendered"] == [["corner3", 24]] * calls


@pytest.mark.bench_smoke
@pytest.mark.timeout(480)  # every stage of the benchmark: 1 to 4 minutes on 2 busy cores
def test_camera_benchmark_quick_runs_every_stage(tmp_path: Path) -> None:
    out, page = tmp_path / "run", tmp_path / "CAMERA.md"
    command = [sys.executable, "-m", "benchmarks.metaworld.camera", "--quick", "--out", str(out),
               "--md", str(page)]  # fmt: skip
    run = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=420)
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((out / "results.json").read_text())
    policies = {f"{p}-{v}" for p in ("camera", "tuned") for v in ("raw", "jpeg90")}
    assert set(report["evals"]) == policies | {"state"}
    for summary in report["evals"].values():
        assert set(summary["per_task"]) == set(TASKS)
    assert report["train"]["rows"] < report["train"]["dataset_steps"]
    assert report["finetune"]["steps"] == 20
    assert report["finetune"]["rows"] == report["train"]["rows"]
    assert report["paired"]["tuned-jpeg90"]["against"] == "tuned-raw"
    assert report["paired"]["tuned-raw"]["against"] == "camera-raw"
    # The fine-tuned policy serves the OOD calibration geco ood --write made for it.
    served = load_config(out / "checkpoints" / "tuned")
    assert served.ood.contrast is not None and served.ood.episode is not None
    assert served.sampler.warm_start.ood_score == "contrast"
    assert served.provenance["steps"] == 20 and "base_steps" in served.provenance
    text = page.read_text()
    assert "| **mean** |" in text and "## OOD, as the bundled policy serves it" in text


def test_the_lighting_shift_changes_only_the_lights_and_is_undone() -> None:
    from geco.sim.envs import TaskEnv
    from geco.sim.shifts import LIGHT_SCALE, reset

    env = TaskEnv("reach-v3")
    model = env.env.model
    own = model.light_diffuse.copy(), model.vis.headlight.ambient.copy()
    plain = reset(env, 7, "none")
    shifted = reset(env, 7, "lighting")
    np.testing.assert_array_equal(shifted, plain)  # the state (and the scene) are the same
    np.testing.assert_allclose(model.light_diffuse, own[0] * LIGHT_SCALE)
    assert not np.allclose(model.vis.headlight.ambient, own[1])
    reset(env, 7, "none")
    np.testing.assert_array_equal(model.light_diffuse, own[0])
    np.testing.assert_array_equal(model.vis.headlight.ambient, own[1])


def test_geco_train_starts_chunks_at_rendered_frames(
    dataset: EpisodeDataset,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from geco import training
    from geco.checkpoint import load_config
    from geco.cli import main

    seen: list[EpisodeDataset] = []
    real = training.Trainer.__init__

    def spy(self: training.Trainer, cfg: object, train: object, data: EpisodeDataset,
            *args: object, **kwargs: object) -> None:  # fmt: skip
        seen.append(data)
        real(self, cfg, train, data, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(training.Trainer, "__init__", spy)
    out = tmp_path / "ckpt"
    args = ["train", "--data", str(dataset.path), "--output", str(out), "--steps", "2",
            "--batch-size", "8", "--no-progress", "--image-channels", "8,8", "--image-shift", "2",
            "--network-config", '{"hidden_dim": 16, "depth": 1}']  # fmt: skip
    assert main(args) == 0
    assert [len(d) for d in seen] == [len(RenderedSteps(dataset))]
    assert load_config(out).encoder.image_channels == (8, 8)
    assert main([*args[:-2], "--chunk-starts", "all", "--output", str(tmp_path / "all")]) == 0
    assert len(seen[-1]) == len(dataset)
    # --image-jpeg: the rows carry the artefacts, in training and in a fine-tune of it.
    assert main([*args, "--image-jpeg", "50,95", "--output", str(tmp_path / "jpeg")]) == 0
    tune = ["finetune", "--from", str(out), "--data", str(dataset.path), "--output",
            str(tmp_path / "tuned"), "--steps", "2", "--batch-size", "8", "--no-progress",
            "--warm-fraction", "0", "--image-shift", "2", "--image-jpeg", "60,90"]  # fmt: skip
    assert main(tune) == 0
    assert [(d.jpeg, d.shift) for d in seen[-2:] if isinstance(d, RenderedSteps)] == [
        ((50, 95), 2), ((60, 90), 2)
    ]  # fmt: skip
    # One quality is refused by name, with the usage error's exit status.
    assert main([*args, "--image-jpeg", "95"]) == 2
    assert "--image-jpeg must be two numbers LO,HI" in capsys.readouterr().err
