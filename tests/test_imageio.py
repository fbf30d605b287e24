"""Bad and unusual input files: a clear one-line error, or correct handling."""

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, save_image


def test_modes_are_converted_to_rgb(tmp_path):
    gray = np.full((20, 30), 128, np.uint8)
    Image.fromarray(gray).save(tmp_path / "gray.jpg")
    out = load_image(tmp_path / "gray.jpg")
    assert out.shape == (3, 20, 30) and out.dtype == torch.float32
    assert torch.allclose(out[0], out[1]) and abs(float(out.mean()) - 128 / 255) < 0.02

    rgba = np.zeros((10, 12, 4), np.uint8)
    rgba[..., 0] = 255
    rgba[:, :6, 3] = 255  # left half opaque red, right half transparent -> white
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    out = load_image(tmp_path / "rgba.png")
    assert out.shape == (3, 10, 12)
    assert torch.allclose(out[:, :, :6], torch.tensor([1.0, 0, 0]).view(3, 1, 1).expand(3, 10, 6))
    assert torch.allclose(out[:, :, 6:], torch.ones(3, 10, 6))

    deep = (np.arange(16 * 16, dtype=np.uint16).reshape(16, 16) * 256)
    Image.fromarray(deep).save(tmp_path / "deep.png")
    out = load_image(tmp_path / "deep.png")
    assert out.shape == (3, 16, 16)
    assert float(out.max()) == pytest.approx(255 * 256 / 65535, abs=1e-3) and float(out.min()) == 0.0

    Image.fromarray(np.zeros((9, 9, 3), np.uint8)).convert("P").save(tmp_path / "pal.gif")
    assert load_image(tmp_path / "pal.gif").shape == (3, 9, 9)


def test_bad_files_give_one_line_errors(tmp_path):
    text = tmp_path / "notes.png"
    text.write_text("not an image at all")
    with pytest.raises(AnomsynthError, match="is not an image file") as info:
        load_image(text)
    assert "\n" not in str(info.value)

    Image.fromarray(np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)).save(tmp_path / "full.png")
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(AnomsynthError, match="damaged or truncated"):
        load_image(tmp_path / "cut.png")

    with pytest.raises(AnomsynthError, match="no such image file"):
        load_image(tmp_path / "missing.png")

    Image.new("RGB", (1, 1)).save(tmp_path / "dot.png")
    with pytest.raises(AnomsynthError, match="at least 8 px"):
        load_image(tmp_path / "dot.png")


def test_arrays_and_round_trip(tmp_path):
    array = np.random.default_rng(1).integers(0, 256, (12, 14, 3), dtype=np.uint8)
    tensor = load_image(array)
    path = save_image(tensor, tmp_path / "x.png")
    assert np.array_equal(np.asarray(Image.open(path)), array)
    with pytest.raises(AnomsynthError, match="NaN or inf"):
        load_image(np.full((10, 10, 3), np.nan, np.float32))
