"""The built-in model's domain check: real photos out, the world's scenes in (large anomalies too),
the statistic's pure functions, the ``domain`` command and the files ``detect`` writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.cli import main
from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR, load_model
from anomsynth.domain import (
    DomainCalibration,
    DomainReport,
    blur_denoise,
    check_domain,
    feature_count,
    foreign_logit,
    gray_share,
    image_features,
    image_measures,
    load_domain_calibration,
    model_directory,
    patch_colours,
    patch_scores,
    ratio_moments,
)
from anomsynth.domain_net import (
    DETAIL_AREA,
    DETAIL_NAME,
    DETAIL_STRIDES,
    NET_NAME,
    DomainNet,
    DomainNets,
    detail_input,
    load_domain_net,
    save_domain_net,
)
from anomsynth.errors import AnomsynthError
from anomsynth.imageio import load_image, resize
from anomsynth.pipeline import Detector, DetectorConfig
from anomsynth.viz import mark

EXAMPLES = sorted(p for p in (Path(__file__).parents[1] / "assets" / "examples").glob("world-*.png")
                  if not p.stem.endswith(("_mask", "_twin")))
KEYS = {"in_domain", "score", "threshold", "unlike", "gray", "features_logit", "net_logit", "detail_logit", "model",
        "message"}


@pytest.fixture(scope="module")
def builtin():
    return load_model("default"), load_domain_calibration(DEFAULT_MODEL_DIR)


def photo(name: str) -> torch.Tensor:
    """A photo scikit-image ships, as (3, H, W) in [0, 1]."""
    import skimage.data

    array = getattr(skimage.data, name)()
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    return torch.from_numpy(array[..., :3].astype(np.float32) / 255).permute(2, 0, 1)


def save_png(image: torch.Tensor, path: Path) -> Path:
    Image.fromarray((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)
    return path


def test_the_builtin_model_ships_a_calibration(builtin):
    denoiser, calibration = builtin
    assert isinstance(calibration, DomainCalibration) and calibration.applies_to(denoiser)
    assert calibration.image_size == (64, 80) and calibration.patch == 8 and calibration.patch_limit > 0
    assert calibration.ratio_mean.shape == calibration.ratio_std.shape == (len(calibration.timesteps),)
    n = feature_count(len(calibration.timesteps))
    assert calibration.weights.shape == calibration.feature_centre.shape == calibration.feature_scale.shape == (n,)
    assert np.abs(calibration.weights).sum() > 0 and (calibration.feature_scale > 0).all()
    assert isinstance(calibration.net, DomainNets) and calibration.net_file == NET_NAME
    assert calibration.net_weight > 0 and calibration.feature_weight > 0
    assert isinstance(calibration.detail, DomainNets) and calibration.detail_file == DETAIL_NAME
    assert calibration.detail.strides == DETAIL_STRIDES and calibration.detail_weight > 0
    assert "experiments/domain_calibration.py" in calibration.info["made_by"]


@pytest.mark.parametrize("name", ["chelsea", "astronaut", "grass", "coffee", "rocket"])
def test_real_photos_are_out_of_domain(builtin, name):
    report = check_domain(photo(name), *builtin)
    assert isinstance(report, DomainReport)
    assert report.in_domain is False and report.score > report.threshold and 0 <= report.unlike <= 1
    assert "synthetic 64x80 off-road world" in report.message and "Try one of the examples" in report.message
    assert set(report.to_dict()) == KEYS and report.to_dict()["model"] == "default"
    assert report.patch_scores.shape == (8, 10)
    calibration = builtin[1]  # the score weighs the logistic model's, the nets' and the detail nets' log-odds
    assert report.score == pytest.approx(calibration.score(report.features_logit, report.net_logit,
                                                           report.detail_logit), abs=1e-3)
    assert report.detail_logit > 0  # the detail nets alone say "not the world" too


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_every_bundled_example_is_in_domain(builtin, path):
    report = check_domain(load_image(path), *builtin)  # 256x320 world scenes with anomalies
    assert report.in_domain is True and report.score <= report.threshold, report
    assert report.message.startswith("In the default model's domain")


def test_the_score_is_deterministic_and_the_verdict_does_not_depend_on_the_input_size(builtin):
    """The same image twice gives the same report; resized (down to the model's size, up twice), an
    example stays in. The detail nets read the resampled texture, so the score moves with the size,
    by less than the example's margin."""
    image = load_image(EXAMPLES[0])
    first, again = check_domain(image, *builtin), check_domain(image, *builtin)
    assert first == again
    for size in ((64, 80), (128, 160), (384, 480), (512, 640)):
        other = check_domain(resize(image, size), *builtin)
        margin = first.threshold - first.score  # how far inside the world the example is
        assert other.in_domain and abs(other.score - first.score) < 0.7 * margin, (size, other.score, first.score)


def test_a_minority_of_foreign_content_passes_a_majority_does_not(builtin):
    """A photo pasted over a world scene: over a quarter of the image (a large anomaly) it stays in
    the world, over the lower 84 % of it (a strip of the world's sky above) it is out."""
    scene = resize(load_image(EXAMPLES[1]), (256, 320))
    for name in ("chelsea", "coffee", "astronaut"):
        picture = resize(photo(name), (256, 320))
        quarter, most = scene.clone(), scene.clone()
        quarter[:, 128:, 80:240] = picture[:, 128:, 80:240]  # half the height, half the width: 25 % of the pixels
        most[:, 40:, :] = picture[:, 40:, :]
        assert check_domain(quarter, *builtin).in_domain is True, name
        assert check_domain(most, *builtin).in_domain is False, name


def test_patch_statistics_by_hand():
    """The ratios' moments per timestep, a patch's score, an image's summary and the logistic
    log-odds, on arrays worked by hand."""
    rng = np.random.default_rng(0)
    ratios = rng.normal(size=(500, 2, 4, 5)) * np.array([1.0, 2.0])[:, None, None] + np.array([0.0, 3.0])[:, None, None]
    mean, std = ratio_moments(ratios)  # per timestep over every image and patch
    np.testing.assert_allclose(mean, [0.0, 3.0], atol=0.05)
    np.testing.assert_allclose(std, [1.0, 2.0], rtol=0.03)
    one = np.zeros((2, 4, 5))
    one[0, 1, 2], one[1, 1, 2] = 2.0, 3.0 + 4.0  # 2 spreads above on both timesteps
    scores = patch_scores(one, np.array([0.0, 3.0]), np.array([1.0, 2.0]))
    assert scores.shape == (4, 5) and scores[1, 2] == pytest.approx(2.0) and scores[0, 0] == pytest.approx(-0.75)
    ratios = np.stack([np.arange(20.0).reshape(4, 5), np.zeros((4, 5))])  # timestep 0: 0..19, timestep 1: 0
    colours = np.zeros((6, 4, 5))
    colours[0] = np.arange(20.0).reshape(4, 5)  # L 0..19, the rest 0
    features = image_features(ratios, colours, 0.25, np.array([0.0, 0.0]), np.array([1.0, 2.0]))
    assert features.shape == (feature_count(2),) == (2 * 4 + 4 + 12 + 6 + 1,)
    np.testing.assert_allclose(features[:4], [1.9, 4.75, 9.5, 14.25])  # quantiles 0.1 .. 0.75 of 0..19
    np.testing.assert_allclose(features[4:8], 0.0)  # timestep 1
    np.testing.assert_allclose(features[8:12], [0.95, 2.375, 4.75, 7.125])  # of the patch scores (mean over t)
    assert features[12] == pytest.approx(9.5) and features[18] == pytest.approx(np.arange(20.0).std())
    np.testing.assert_allclose(features[24:30], [0.95, 0, 0, 18.05, 0, 0])  # L, a, b at 5 % then at 95 %
    assert features[-1] == 0.25
    centre, scale, weights = np.array([1.0, 2.0]), np.array([2.0, 4.0]), np.array([1.0, -1.0])
    assert foreign_logit(np.array([5.0, 2.0]), centre, scale, weights, 0.5) == pytest.approx(2.5)
    np.testing.assert_allclose(foreign_logit(np.array([[1.0, 6.0], [3.0, 2.0]]), centre, scale, weights, 0.0),
                               [-1.0, 1.0])


def test_patch_colours_of_flat_and_noisy_patches():
    red = torch.zeros(3, 16, 24)
    red[0] = 1.0
    colours = patch_colours(red, 8)
    assert colours.shape == (6, 2, 3)
    np.testing.assert_allclose(colours[:3, 0, 0], [53.24, 80.09, 67.20], atol=0.01)  # CIELAB of sRGB red
    np.testing.assert_allclose(colours[3:], np.log(0.5), atol=1e-4)  # no spread (up to rounding)
    noisy = torch.rand(3, 16, 24)
    assert (patch_colours(noisy, 8)[3] > np.log(5.0)).all()  # L spreads by far more than 5

def test_the_generic_denoiser_and_the_gray_share():
    x = torch.rand(2, 3, 16, 20) * 2 - 1
    same = blur_denoise(x, torch.ones(2), 0.01)  # no noise, no blur: the image itself
    torch.testing.assert_close(same, x.clamp(-1, 1))
    flat = blur_denoise(torch.full((1, 3, 16, 20), 0.25), torch.tensor([0.25]), 2.0)
    torch.testing.assert_close(flat, torch.full((1, 3, 16, 20), 0.5))  # x_t / sqrt(alpha_bar), blurred
    gray = torch.rand(1, 16, 20).repeat(3, 1, 1)
    assert gray_share(gray) == 1.0 and gray_share(torch.rand(3, 16, 20)) < 0.05


def test_image_measures_shape(builtin):
    denoiser, calibration = builtin
    ratios, colours, gray, small = image_measures(photo("coffee"), denoiser, calibration)
    assert ratios.shape == (len(calibration.timesteps), 8, 10) and np.isfinite(ratios).all() and gray < 0.1
    assert small.shape == (3, 64, 80) and 0 <= float(small.min()) and float(small.max()) <= 1
    assert colours.shape == (6, 8, 10) and np.isfinite(colours).all()
    with pytest.raises(AnomsynthError, match=r"one \(3, H, W\) image"):
        image_measures(torch.rand(1, 3, 64, 80), denoiser)


def test_a_grayscale_image_is_out_and_says_why(builtin):
    report = check_domain(photo("camera"), *builtin)
    assert report.in_domain is False and report.gray == 1.0


def test_a_model_without_calibration_gets_no_report(tiny_model_dir):
    assert model_directory(tiny_model_dir) == Path(tiny_model_dir)
    assert load_domain_calibration(tiny_model_dir) is None
    assert Detector(DetectorConfig(model=str(tiny_model_dir))).check_domain(torch.rand(3, 40, 50)) is None


def test_a_detector_made_without_the_check_gives_no_verdict(builtin):
    denoiser, _ = builtin
    image = photo("astronaut")
    assert Detector(denoiser=denoiser).check_domain(image).in_domain is False
    assert Detector(denoiser=denoiser, domain_check=False).check_domain(image) is None


def test_a_broken_or_old_calibration_is_one_clear_error(tmp_path):
    (tmp_path / "domain.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(AnomsynthError, match="not a domain calibration"):
        load_domain_calibration(tmp_path)
    (tmp_path / "domain.json").write_text(json.dumps({"format": "anomsynth-domain", "version": 2}))
    with pytest.raises(AnomsynthError, match="version 2 domain calibration; this anomsynth reads versions 4 and 5"):
        load_domain_calibration(tmp_path)
    with pytest.raises(AnomsynthError, match="needs 39 weights"):
        DomainCalibration((49, 99, 199, 399), np.zeros(4), np.ones(4), 0.0, weights=np.zeros(5))


def test_calibration_round_trip(builtin, tmp_path):
    calibration = builtin[1]
    tmp_path = tmp_path / "new-model"  # save makes the folder
    again = load_domain_calibration(calibration.save(tmp_path / "domain.json"))
    assert again.threshold == calibration.threshold and np.allclose(again.ratio_std, calibration.ratio_std)
    assert again.timesteps == calibration.timesteps and again.image_size == calibration.image_size
    assert again.sigmas == calibration.sigmas and again.bias == calibration.bias
    assert again.patch_limit == calibration.patch_limit and np.array_equal(again.weights, calibration.weights)
    assert np.array_equal(again.feature_centre, calibration.feature_centre)
    assert np.array_equal(again.feature_scale, calibration.feature_scale)
    assert (again.net_weight, again.feature_weight) == (calibration.net_weight, calibration.feature_weight)
    assert again.detail_weight == calibration.detail_weight
    assert (tmp_path / NET_NAME).is_file() and (tmp_path / DETAIL_NAME).is_file()
    image = photo("coffee")[:, :64, :80]
    assert again.net_logit(image) == calibration.net_logit(image) != 0
    assert again.detail_logit(photo("coffee")) == calibration.detail_logit(photo("coffee")) != 0
    (tmp_path / DETAIL_NAME).unlink()
    with pytest.raises(AnomsynthError, match=f"names a net {DETAIL_NAME} that is not in"):
        load_domain_calibration(tmp_path)
    (tmp_path / NET_NAME).unlink()
    with pytest.raises(AnomsynthError, match=f"names a net {NET_NAME} that is not in"):
        load_domain_calibration(tmp_path)


def test_a_version_4_calibration_without_detail_nets_still_reads(builtin, tmp_path):
    """domain.json version 4 (before the detail nets): read, scored by its two cues alone."""
    data = builtin[1].to_json()
    data["version"] = 4
    del data["detail"]
    (tmp_path / "domain.json").write_text(json.dumps(data))
    save_domain_net(builtin[1].net, tmp_path / NET_NAME)
    old = load_domain_calibration(tmp_path)
    assert old.detail is None and old.detail_file is None and old.detail_weight == 0
    assert old.detail_logit(photo("coffee")) == 0.0
    report = check_domain(photo("coffee"), builtin[0], old)
    assert report.detail_logit == 0 and report.score == pytest.approx(
        old.feature_weight * report.features_logit + old.net_weight * report.net_logit, abs=1e-3)


def test_the_detail_nets_read_the_image_at_its_own_size_within_an_area():
    """detail_input: an image up to DETAIL_AREA pixels as it is, a larger one scaled down to that
    many (aspect kept), a side under 48 padded by repeating the edge."""
    image = torch.rand(3, 256, 320)
    assert torch.equal(detail_input(image), image)
    big = detail_input(torch.rand(3, 1200, 1600))
    assert big.shape == (3, 496, 661) and abs(big.shape[1] * big.shape[2] - DETAIL_AREA) < 1000
    assert 0 <= big.min() and big.max() <= 1
    small = torch.arange(20 * 30, dtype=torch.float32).reshape(1, 20, 30).expand(3, -1, -1) / 600
    padded = detail_input(small)
    assert padded.shape == (3, 48, 48) and torch.equal(padded[:, :20, :30], small)
    assert torch.equal(padded[:, 30, :30], small[:, 19])  # the last row repeated below
    assert torch.equal(padded[:, :20, 40], small[:, :, 29])  # the last column to the right


def test_a_net_keeps_its_lowest_location_log_odds_and_nets_average(tmp_path):
    torch.manual_seed(0)
    first, second = DomainNet(keep=0.25).eval(), DomainNet(keep=0.25).eval()
    x = torch.rand(2, 3, 64, 80) * 2 - 1
    with torch.no_grad():
        locations = first.location_logits(x)  # (2, 8, 10)
        assert locations.shape == (2, 8, 10)
        lowest = locations.flatten(1).sort(dim=1).values[:, :20].mean(dim=1)
        torch.testing.assert_close(first(x), lowest)
        nets = DomainNets([first, second]).eval()
        torch.testing.assert_close(nets(x), (first(x) + second(x)) / 2)
    again = load_domain_net(save_domain_net(nets, tmp_path / "net.safetensors"))
    assert again.keep == 0.25 and again.channels == first.channels and len(again.members) == 2
    with torch.no_grad():
        torch.testing.assert_close(again(x), nets(x))
    detail = DomainNets([DomainNet((8, 8, 16, 16), 0.75, DETAIL_STRIDES)]).eval()  # a grid of a quarter of the side
    with torch.no_grad():
        assert detail.members[0].location_logits(x).shape == (2, 16, 20)
    again = load_domain_net(save_domain_net(detail, tmp_path / "detail.safetensors"))
    assert again.strides == DETAIL_STRIDES and again.channels == (8, 8, 16, 16) and again.keep == 0.75
    with torch.no_grad():
        torch.testing.assert_close(again(x), detail(x))
    with pytest.raises(AnomsynthError, match="keep share"):
        DomainNet(keep=0.0)
    with pytest.raises(AnomsynthError, match="one or more nets of one shape"):
        DomainNets([first, DomainNet(keep=0.5)])


def test_a_broken_net_file_is_one_clear_error(tmp_path):
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(AnomsynthError, match="cannot read domain net"):
        load_domain_net(tmp_path / "bad.safetensors")
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(AnomsynthError, match="is not an anomsynth domain net"):
        load_domain_net(tmp_path / "other.safetensors")


def test_the_mark_is_burned_into_a_picture_of_any_size():
    for h, w in ((64, 80), (256, 320), (40, 30)):
        picture = np.full((h, w, 3), 90, np.uint8)
        marked = mark(picture)
        assert marked.shape == (h, w, 3) and marked.dtype == np.uint8
        band = marked[: max(7, min(h // 10, 28)) + 4]
        assert (band == [214, 39, 40]).all(-1).mean() > 0.5 and (band > 200).all(-1).any()  # red, light text
        assert (marked[h // 2:] == 90).all()  # the picture below the band is untouched
    assert (picture == 90).all()  # the input is not changed


def test_domain_command_many_files_json_and_a_bad_file(tmp_path, capsys):
    cat = save_png(photo("chelsea"), tmp_path / "chelsea.png")
    bad = tmp_path / "notes.png"
    bad.write_text("not an image\n")
    files = [str(cat), str(bad), str(EXAMPLES[0])]
    assert main(["domain", *files, "--json"]) == 0
    captured = capsys.readouterr()
    verdicts = json.loads(captured.out)
    assert [v["path"] for v in verdicts] == files
    assert set(verdicts[0]) == KEYS | {"path"} and verdicts[0]["in_domain"] is False
    assert verdicts[1] == {"path": str(bad), "error": verdicts[1]["error"]} and "notes.png" in verdicts[1]["error"]
    assert verdicts[2]["in_domain"] is True and verdicts[2]["score"] <= verdicts[2]["threshold"]
    assert captured.err.count("\n") == 1 and captured.err.startswith("error: ") and "notes.png" in captured.err
    assert main(["domain", str(cat), str(EXAMPLES[0])]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("OUT") and lines[0].endswith("chelsea.png") and "% unlike" in lines[0]
    assert lines[1].startswith("in ") and lines[1].endswith(EXAMPLES[0].name)
    assert "OUT: not a scene of the default model's world" in lines[2]


def test_domain_command_with_a_model_without_calibration(tiny_model_dir, tmp_path, capsys):
    source = save_png(torch.rand(3, 16, 20), tmp_path / "x.png")
    assert main(["domain", str(source), "--model", str(tiny_model_dir)]) == 2
    assert "has no domain calibration" in capsys.readouterr().err


def detect(source: Path, out: Path, *extra: str) -> int:
    return main(["detect", str(source), "-o", str(out), "--samples", "1", "--steps", "2", "--t-start", "300",
                 "--embedding", "none", *extra])


@pytest.mark.slow
def test_detect_writes_domain_json_and_marks_the_maps_of_a_photo(tmp_path, capsys):
    source = save_png(photo("chelsea"), tmp_path / "chelsea.png")
    assert detect(source, tmp_path / "photo") == 0
    printed = capsys.readouterr().out
    report = json.loads((tmp_path / "photo" / "domain.json").read_text())
    assert set(report) == KEYS and report["in_domain"] is False and report["score"] > report["threshold"]
    assert "*** OUT OF DOMAIN" in printed and "synthetic 64x80 off-road world" in printed
    for name in ("anomaly.png", "overlay.png", "rgbdiff.png"):
        top = np.asarray(Image.open(tmp_path / "photo" / name).convert("RGB"))[1]
        assert (top == [214, 39, 40]).all(-1).mean() > 0.5, name  # the band burned in
    assert detect(EXAMPLES[0], tmp_path / "world") == 0
    assert "OUT OF DOMAIN" not in capsys.readouterr().out
    assert json.loads((tmp_path / "world" / "domain.json").read_text())["in_domain"] is True
    top = np.asarray(Image.open(tmp_path / "world" / "overlay.png").convert("RGB"))[1]
    assert (top == [214, 39, 40]).all(-1).mean() < 0.5


def test_detect_with_a_users_model_writes_no_domain_json(tiny_model_dir, tmp_path):
    source = tmp_path / "scene.png"
    Image.fromarray((np.random.default_rng(0).random((40, 50, 3)) * 255).astype(np.uint8)).save(source)
    assert detect(source, tmp_path / "out", "--model", str(tiny_model_dir), "--features", "unet",
                  "--weights", str(tiny_model_dir)) == 0
    assert (tmp_path / "out" / "anomaly.npy").is_file() and not (tmp_path / "out" / "domain.json").exists()


def test_the_page_banner_at_upload(builtin, tmp_path):
    """What the page shows before Run: the banner for a photo (with the paper switch where the
    server has the weights), none for an example, and a bad file's message without a banner."""
    from anomsynth.ui.feedback import domain_banner, upload_outputs
    from anomsynth.ui.paper_mode import PaperMode

    denoiser, calibration = builtin

    def banner(image):
        return domain_banner(check_domain(image, denoiser, calibration))

    cat = save_png(photo("chelsea"), tmp_path / "chelsea.png")
    shown = upload_outputs(str(cat), banner)
    assert shown["status"].startswith("Ready: press **Run**") and shown["domain_notice"]["visible"] is True
    text = shown["domain_notice"]["value"]
    assert "synthetic 64×80 off-road world" in text and "**Try one of the examples.**" in text
    assert "[What this means](#domain-help)" in text and "Configuration" not in text
    report = check_domain(photo("chelsea"), denoiser, calibration)
    with_paper = domain_banner(report.to_dict(), PaperMode(True, model_spec="authors-rugd:x"))["value"]
    assert "set **Configuration** to the paper's" in with_paper
    assert upload_outputs(str(EXAMPLES[0]), banner)["domain_notice"]["visible"] is False
    bad = tmp_path / "bad.png"
    bad.write_text("no image\n")
    refused = upload_outputs({"path": str(bad), "orig_name": "bad.png"}, banner)
    assert refused["status"].startswith("⚠") and "bad.png" in refused["status"]
    assert refused["domain_notice"]["visible"] is False
