"""Rerun recordings: one file per run, read back with rerun's own reader."""

import threading

import numpy as np
import pytest
import torch

from anomsynth.diffusion.edit import edit_images
from anomsynth.diffusion.edit_config import EditConfig
from anomsynth.diffusion.loaders import load_model
from anomsynth.errors import AnomsynthError
from anomsynth.recording import StepRecorder, read_blueprint, read_recording, read_scalars


@pytest.fixture(scope="module")
def tiny(tiny_model_dir):
    return load_model(tiny_model_dir)


def _record(denoiser, path, steps, seed, images=None, application="test"):
    images = images if images is not None else [torch.rand(3, 16, 20, generator=torch.Generator().manual_seed(seed))]
    norms = []
    with StepRecorder(path, application=application) as recorder:
        def on_step(record):
            norms.append(record.grad_norm.tolist())
            recorder.log_step(record)

        result = edit_images(denoiser, images, EditConfig(steps=steps, seed=seed), callback=on_step)
        recorder.log_images(inputs=result.inputs_model, edited=result.edited_model)
    return recorder, norms


def test_recording_holds_every_step(tiny, tmp_path):
    path = tmp_path / "run.rrd"
    recorder, norms = _record(tiny, path, steps=5, seed=1)
    info = read_recording(path)
    assert path.stat().st_size > 1000
    assert info["application_id"] == "test" and info["recording_id"] == recorder.recording_id
    for entity in ("/x_t", "/mu0", "/guidance", "/guidance_norm", "/timestep"):
        assert info["entities"][entity] == 5, entity
    assert info["entities"]["/input"] == 1 and info["entities"]["/edited"] == 1
    assert {"step", "t"} <= info["timelines"]
    logged = read_scalars(path, "guidance_norm")
    assert [s for s, _ in logged] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose([v for _, v in logged], [n[0] for n in norms], rtol=1e-6)
    assert norms[-1][0] > 0  # guided: the gradient is not zero everywhere
    timesteps = [v for _, v in read_scalars(path, "timestep")]
    assert timesteps == sorted(timesteps, reverse=True) and timesteps[0] == EditConfig().t_start


def test_maps_and_batches(tiny, tmp_path):
    path = tmp_path / "batch.rrd"
    images = [torch.rand(3, 16, 20), torch.rand(3, 16, 20)]
    with StepRecorder(path) as recorder:
        edit_images(tiny, images, EditConfig(steps=2), callback=recorder)
        recorder.log_maps(anomaly=np.random.rand(16, 20), rgbdiff=np.random.rand(16, 20),
                          segments=np.zeros((16, 20), int), image=images[0], sample=1, batch=2)
    entities = read_recording(path)["entities"]
    assert entities["/sample_0/x_t"] == 2 and entities["/sample_1/guidance_norm"] == 2
    assert "/x_t" not in entities
    for name in ("anomaly", "anomaly_raw", "rgb_difference", "segments", "input"):
        assert entities[f"/sample_1/maps/{name}"] == 1


def test_concurrent_recordings_stay_apart(tiny, tmp_path):
    """Two runs recorded at the same time, from two threads: each file holds only its own steps."""
    out, errors = {}, []

    def work(name, steps, seed):
        try:
            out[name] = _record(tiny, tmp_path / f"{name}.rrd", steps, seed, application=f"app-{name}")
        except Exception as error:  # pragma: no cover - reported below
            errors.append(error)

    threads = [threading.Thread(target=work, args=("a", 3, 1)), threading.Thread(target=work, args=("b", 7, 2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    a, b = read_recording(tmp_path / "a.rrd"), read_recording(tmp_path / "b.rrd")
    assert a["recordings"] == b["recordings"] == 1
    assert a["recording_id"] != b["recording_id"]
    assert (a["application_id"], b["application_id"]) == ("app-a", "app-b")
    assert a["entities"]["/x_t"] == 3 and b["entities"]["/x_t"] == 7
    for name in ("a", "b"):
        logged = [v for _, v in read_scalars(tmp_path / f"{name}.rrd", "guidance_norm")]
        np.testing.assert_allclose(logged, [n[0] for n in out[name][1]], rtol=1e-6)


def test_bad_path_is_a_user_error(tmp_path):
    with pytest.raises(AnomsynthError, match=r"\.rrd"):
        StepRecorder(tmp_path / "run.txt")
    with pytest.raises(AnomsynthError, match="not a readable Rerun recording"):
        (tmp_path / "empty.rrd").write_bytes(b"")
        read_recording(tmp_path / "empty.rrd")


def test_recordings_carry_a_blueprint(tiny, tmp_path):
    """The layout opens on the step timeline, following to the last step, with the image row,
    the guidance views and the maps; a batch gets one row per sample; modes get subtrees."""
    path = tmp_path / "one.rrd"
    _record(tiny, path, steps=2, seed=1)
    layout = read_blueprint(path)
    assert layout["timeline"] == "step" and layout["play_state"] == "Following"
    views = layout["views"]
    for name, origin in (("input", "/input"), ("x_t", "/x_t"), ("mu0", "/mu0"), ("edited", "/edited"),
                         ("|g| per pixel", "/guidance"), ("timestep t", "/timestep"), ("anomaly map", "/maps/anomaly")):
        assert views[name] == origin, name
    assert read_recording(path)["recordings"] == 1  # the blueprint is its own store, not a second recording

    batch = tmp_path / "batch.rrd"
    with StepRecorder(batch) as recorder:
        edit_images(tiny, [torch.rand(3, 16, 20), torch.rand(3, 16, 20)], EditConfig(steps=2), callback=recorder)
    views = read_blueprint(batch)["views"]
    assert views["x_t [1]"] == "/sample_1/x_t" and views["mu0 [0]"] == "/sample_0/mu0"

    modes = tmp_path / "modes.rrd"
    with StepRecorder(modes, prefixes=["reverse", "none"]) as recorder:
        for mode in ("reverse", "none"):
            edit_images(
                tiny, [torch.rand(3, 16, 20)], EditConfig(guidance=mode, steps=2), callback=recorder.under(mode)
            )
    info, views = read_recording(modes), read_blueprint(modes)["views"]
    assert info["entities"]["/reverse/x_t"] == 2 and info["entities"]["/none/guidance_norm"] == 2
    assert "/x_t" not in info["entities"]
    assert views["reverse: x_t"] == "/reverse/x_t" and views["none: mu0"] == "/none/mu0"
    assert "|g| of every mode" in views
