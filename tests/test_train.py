"""Training: a few steps of a tiny model, exact resume, export, and the train command."""

import json

import pytest
import torch
from conftest import TINY
from safetensors.torch import load_file

from anomsynth.cli import main
from anomsynth.diffusion.loaders import load_model
from anomsynth.diffusion.sampler import sample_unguided
from anomsynth.diffusion.train import TrainConfig, Trainer, find_images
from anomsynth.errors import AnomsynthError
from anomsynth.world.dataset import write_world_dataset


def images(n=12):
    g = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, (n, 3, *TINY.image_size), generator=g, dtype=torch.uint8)


def test_resume_gives_exactly_the_uninterrupted_result(tmp_path):
    data = images()
    straight = Trainer(TINY, data, tmp_path / "straight")
    straight.run(save_every=0, progress=False)

    config_half = TINY.__class__(**{**TINY.__dict__, "steps": 2})
    first = Trainer(config_half, data, tmp_path / "resumed")
    first.run(save_every=0, progress=False)
    # as a new process would: a fresh Trainer with the full number of steps resumes from the checkpoint
    second = Trainer(TINY, data, tmp_path / "resumed")
    assert second.load_checkpoint() and second.step == 2
    second.run(save_every=0, progress=False)

    assert second.step == straight.step == TINY.steps
    for (name, a), (_, b) in zip(straight.ema.network.state_dict().items(), second.ema.network.state_dict().items()):
        assert torch.equal(a, b), name
    assert second.last_loss == straight.last_loss
    stored = load_file(str(tmp_path / "straight" / "checkpoint.safetensors"))
    assert any(k.startswith("opt.") for k in stored) and "rng" in stored


def test_train_command_on_a_world_dataset_exports_a_loadable_model(tmp_path):
    root = tmp_path / "world"
    write_world_dataset(root, n_train=6, n_test=1, size=(32, 40), seed=0, workers=1, progress=False)
    files = find_images(root)
    assert len(files) == 6 and all("world-train" in str(f) for f in files)
    run_dir = tmp_path / "run"
    code = main(["train", str(root), "-o", str(run_dir), "--size", "16x20", "--channels", "16,32", "--attention", "0,1",
                 "--steps", "3", "--batch-size", "2", "--save-every", "2"])
    assert code == 0
    model = load_model(run_dir / "model")
    assert model.image_size == (16, 20) and model.prediction == "v"
    samples = sample_unguided(model, 2, steps=3)
    assert samples.shape == (2, 3, 16, 20) and 0 <= float(samples.min()) and float(samples.max()) <= 1
    assert (run_dir / "samples-final.png").is_file()
    # running the same command again resumes (already at the last step) instead of starting over
    assert main(["train", str(root), "-o", str(run_dir), "--size", "16x20", "--channels", "16,32", "--attention", "0,1",
                 "--steps", "3", "--batch-size", "2"]) == 0
    assert json.loads((run_dir / "checkpoint.json").read_text())["step"] == 3
    assert main(["train", str(root), "-o", str(run_dir), "--size", "16x20", "--channels", "16,32", "--attention", "0,1",
                 "--steps", "3", "--batch-size", "4"]) == 2  # other settings: refused, nothing overwritten


def test_min_snr_weights_and_cosine_learning_rate_by_hand():
    import math

    from anomsynth.diffusion.train import learning_rate, loss_weights

    config = TrainConfig(loss_weighting="min-snr", min_snr_gamma=5.0, prediction="v")
    alpha_bar = torch.tensor([0.5, 0.99, 0.01])  # SNR 1, 99, 1/99
    expected = torch.tensor([1 / 2, 5 / 100, (1 / 99) / (1 / 99 + 1)])
    assert torch.allclose(loss_weights(config, alpha_bar), expected, rtol=1e-5)
    eps_config = TrainConfig(loss_weighting="min-snr", prediction="epsilon")
    assert torch.allclose(loss_weights(eps_config, alpha_bar), torch.tensor([1.0, 5 / 99, 1.0]), rtol=1e-5)
    assert torch.equal(loss_weights(TrainConfig(), alpha_bar), torch.ones(3))
    cosine = TrainConfig(lr=1e-3, lr_min=1e-5, warmup_steps=10, steps=110, lr_schedule="cosine")
    assert learning_rate(cosine, 4) == pytest.approx(5e-4)  # warm-up
    assert learning_rate(cosine, 10) == pytest.approx(1e-3)
    assert learning_rate(cosine, 60) == pytest.approx(1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi / 2)))
    assert learning_rate(cosine, 110) == pytest.approx(1e-5)
    with pytest.raises(AnomsynthError, match="loss_weighting"):
        TrainConfig(loss_weighting="snr")


def test_warm_start_copies_the_exported_weights(tiny_model_dir, tmp_path):
    from anomsynth.diffusion.loaders import load_model
    from anomsynth.diffusion.train import Trainer

    config = TrainConfig(**{**TINY.__dict__, "init_from": str(tiny_model_dir)})
    trainer = Trainer(config, torch.zeros(2, 3, 16, 20, dtype=torch.uint8), tmp_path / "run")
    source = load_model(tiny_model_dir).network.state_dict()
    for name, value in trainer.model.network.state_dict().items():
        assert torch.equal(value, source[name]), name
    for name, value in trainer.ema.network.state_dict().items():
        assert torch.equal(value, source[name]), name


@pytest.mark.slow
def test_device_training_script_runs_tiny_on_cpu(tmp_path):
    import json
    import os
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "OUT": str(tmp_path / "out"), "TINY": "1", "TQDM_DISABLE": "1"}
    subprocess.run(["bash", str(root / "scripts" / "train_on_device.sh")], env=env, check=True, cwd=root,
                   capture_output=True, timeout=600)
    figures = json.loads((tmp_path / "out" / "figures.json").read_text())
    assert figures["steps"] == 2 and figures["image_size"] == [16, 20]
    assert (tmp_path / "out" / "model" / "model.safetensors").is_file()
    assert (tmp_path / "out" / "samples.png").stat().st_size > 100


def test_channels_last_trains_the_same_run_and_resumes_into_a_plain_one(tmp_path):
    """A speed option only: the same losses up to float rounding, and checkpoints that resume either way."""
    data = images()
    plain = Trainer(TINY, data, tmp_path / "plain")
    plain.run(save_every=0, progress=False)
    fast = Trainer(TINY, data, tmp_path / "fast", channels_last=True)
    conv = next(p for p in fast.model.network.parameters() if p.ndim == 4)
    assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
    fast.run(save_every=0, progress=False)
    assert fast.last_loss == pytest.approx(plain.last_loss, rel=1e-4)
    for (name, a), (_, b) in zip(plain.ema.network.state_dict().items(), fast.ema.network.state_dict().items()):
        assert torch.allclose(a, b, atol=5 * TINY.lr), name  # Adam moves a near-zero gradient's weight by ~lr
    resumed = Trainer(TINY, data, tmp_path / "fast")  # a channels-last checkpoint read by a plain trainer
    assert resumed.load_checkpoint() and resumed.step == TINY.steps


def test_train_command_speed_options_reach_the_trainer(tmp_path):
    root = tmp_path / "world"
    write_world_dataset(root, n_train=4, n_test=1, size=(32, 40), seed=0, workers=1, progress=False)
    run_dir = tmp_path / "run"
    assert main(["train", str(root), "-o", str(run_dir), "--size", "16x20", "--channels", "16,32", "--attention", "0,1",
                 "--steps", "2", "--batch-size", "2", "--channels-last"]) == 0
    assert load_model(run_dir / "model").image_size == (16, 20)


@pytest.mark.slow
def test_compiled_training_step_matches_the_eager_one(tmp_path):
    """torch.compile (inductor on CPU) of the training forward: same losses, state dict keys unchanged."""
    data = images()
    eager = Trainer(TINY, data, tmp_path / "eager")
    compiled = Trainer(TINY, data, tmp_path / "compiled", compile=True)
    losses = [(eager.train_step(), compiled.train_step()) for _ in range(3)]
    for a, b in losses:
        assert b == pytest.approx(a, rel=1e-4)
    assert list(compiled.model.state_dict()) == list(eager.model.state_dict())
    compiled.save_checkpoint()
    assert Trainer(TINY, data, tmp_path / "compiled").load_checkpoint()
