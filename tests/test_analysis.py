"""Analysis package: scores, segments, upsampling, embeddings, viz, and the analyze CLI (no network)."""

import dataclasses
import os

os.environ["HF_HUB_OFFLINE"] = "1"

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth import viz
from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.analyzer_config import AnalyzerConfig
from anomsynth.analysis.embed import joint_embedding
from anomsynth.analysis.registry import load_features
from anomsynth.analysis.score import cosine_distance_map, orthonormal_span, rgb_difference, ssim_map
from anomsynth.analysis.segments import disjoint_masks, partition_ids, segment_mean, superpixel_labels, superpixel_masks
from anomsynth.analysis.upsample import JBUStack, bilinear, jbu_from_featup_state_dict, stage_sizes, upsample
from anomsynth.cli import main
from anomsynth.errors import AnomsynthError

# ----------------------------------------------------------------------------- scores


def test_cosine_distance_identical_zero_opposite_two_orthogonal_one():
    f = torch.randn(2, 16, 5, 7)
    assert torch.allclose(cosine_distance_map(f, f), torch.zeros(2, 5, 7), atol=1e-6)
    assert torch.allclose(cosine_distance_map(f, -f), torch.full((2, 5, 7), 2.0), atol=1e-6)
    a = torch.zeros(1, 2, 1, 1)
    a[0, 0] = 3.0
    b = torch.zeros(1, 2, 1, 1)
    b[0, 1] = 0.5
    assert cosine_distance_map(a, b).item() == pytest.approx(1.0)
    assert cosine_distance_map(f, 5 * f).abs().max() < 1e-6  # scale-free


def test_rgb_difference_and_ssim():
    a = torch.rand(1, 3, 20, 24)
    b = a.clone()
    b[:, :, 5, 6] = 1 - b[:, :, 5, 6]
    d = rgb_difference(a, b)
    assert d.shape == (1, 20, 24) and d[0, 0, 0] == 0
    assert d[0, 5, 6] == pytest.approx(((2 * a[0, :, 5, 6] - 1) ** 2).sum().sqrt().item() / 3 ** 0.5, rel=1e-5)
    assert ssim_map(a, a).abs().max() < 1e-6
    smooth = torch.linspace(0.2, 0.8, 24).expand(1, 3, 20, 24).contiguous()
    changed = smooth.clone()
    changed[:, :, 4:7, 5:8] = 1.0
    s = ssim_map(smooth, changed)
    assert s.shape == (1, 20, 24) and s[0, 5, 6] > 0.3 and s[0, 15, 20] < 1e-6


# ----------------------------------------------------------------------------- segments


def _box(r0, r1, c0, c1, shape=(6, 6)):
    m = np.zeros(shape, bool)
    m[r0:r1, c0:c1] = True
    return m


def test_disjoint_masks_largest_first_tiny_dropped_uncovered():
    a = _box(0, 4, 0, 4)  # 16 px
    b = _box(2, 6, 3, 6)  # 12 px, overlaps a at rows 2-3, col 3
    c = _box(0, 2, 4, 6)  # 4 px
    d = _box(5, 6, 0, 1)  # 1 px: tiny
    ids = disjoint_masks(np.stack([c, b, d, a]), min_area=2)  # not in area order
    expected = np.full((6, 6), -1)
    expected[0:4, 0:4] = 0
    expected[2:6, 4:6] = 1
    expected[4:6, 3] = 1
    expected[0:2, 4:6] = 2
    np.testing.assert_array_equal(ids, expected)
    assert ids.dtype == np.int64
    assert (disjoint_masks(np.zeros((0, 3, 4), bool)) == -1).all()


def test_segment_mean_exact_and_uncovered_keep_raw():
    a, b, c, d = _box(0, 4, 0, 4), _box(2, 6, 3, 6), _box(0, 2, 4, 6), _box(5, 6, 0, 1)
    ids = disjoint_masks(np.stack([c, b, d, a]), min_area=2)
    score = np.arange(36, dtype=np.float32).reshape(6, 6)
    out = segment_mean(score, ids)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out[0:4, 0:4], 10.5)
    np.testing.assert_allclose(out[0:2, 4:6], 7.5)
    np.testing.assert_allclose(out[ids == 1], 26.4, rtol=1e-6)
    np.testing.assert_array_equal(out[4:6, 0:3], score[4:6, 0:3])
    t = segment_mean(torch.from_numpy(score), torch.from_numpy(ids))
    assert isinstance(t, torch.Tensor) and torch.allclose(t, torch.from_numpy(out))


def test_segment_mean_over_levels_is_the_mean_of_each_levels_mean():
    score = np.arange(24, dtype=np.float32).reshape(4, 6)
    halves = np.repeat([[0, 0, 0, 1, 1, 1]], 4, axis=0)  # left / right
    rows = np.repeat([[0], [0], [1], [-1]], 6, axis=1)  # top two rows / third row / last row uncovered
    both = segment_mean(score, np.stack([halves, rows]))
    np.testing.assert_allclose(both, (segment_mean(score, halves) + segment_mean(score, rows)) / 2, rtol=1e-6)
    np.testing.assert_allclose(both[0, 0], (10.0 + 5.5) / 2)  # left half mean 10, top rows mean 5.5
    np.testing.assert_allclose(both[3, 5], (13.0 + 23.0) / 2)  # right half 13; uncovered keeps 23
    with pytest.raises(ValueError, match="differ in shape"):
        segment_mean(score, np.stack([halves, rows])[:, :3])


def test_multiscale_superpixels_pool_over_levels_and_show_scale_one():
    img = torch.zeros(3, 40, 48)
    img[:, :, 24:] = 1.0
    img[0, 10:20, 5:15] = 1.0
    analyzer = Analyzer(AnalyzerConfig(superpixels=20, embedding="none"))
    assert analyzer.config.superpixel_scales == (0.5, 1.0, 2.0, 4.0)
    levels = analyzer.segment_levels(img)
    assert levels.shape == (4, 40, 48)
    counts = [len(np.unique(level[level >= 0])) for level in levels]
    assert counts[0] < counts[1] < counts[2] < counts[3]  # coarser to finer
    single = Analyzer(AnalyzerConfig(superpixels=20, superpixel_scales=(1.0,), embedding="none"))
    np.testing.assert_array_equal(single.segment_levels(img)[0], levels[1])  # the same SLIC run at scale 1
    edit = img.clone()
    edit[0, 10:20, 5:15] = 0.0
    result = analyzer(img, edit)
    assert result.segment_levels.shape == (4, 40, 48)
    np.testing.assert_array_equal(result.segment_ids, levels[1])  # the level shown
    np.testing.assert_allclose(result.anomaly, segment_mean(result.raw_score, levels), rtol=1e-5, atol=1e-6)
    with pytest.raises(AnomsynthError, match="superpixel_scales"):
        Analyzer(AnalyzerConfig(superpixel_scales=()))
    from anomsynth.eval.method_names import resolve

    assert resolve("ours[superpixel_scales=1+2]").analysis["superpixel_scales"] == (1.0, 2.0)
    with pytest.raises(AnomsynthError, match="joined by"):
        resolve("ours[superpixel_scales=a+b]")


def test_superpixel_compactness_reaches_slic_and_is_checked():
    rng = np.random.default_rng(0)
    img = torch.from_numpy(rng.random((3, 40, 48), dtype=np.float32))
    img[:, 8:30, 6:20] = torch.tensor([0.9, 0.1, 0.1])[:, None, None]
    loose, default = (Analyzer(AnalyzerConfig(superpixels=20, superpixel_scales=(1.0,), superpixel_compactness=c,
                                              embedding="none")).segment_levels(img)[0] for c in (0.5, 10.0))
    assert not np.array_equal(loose, default)
    expected = partition_ids(superpixel_labels(img, n_segments=20, compactness=0.5), max(4, 40 * 48 // 2500))
    np.testing.assert_array_equal(loose, expected)
    with pytest.raises(AnomsynthError, match="superpixel_compactness"):
        Analyzer(AnalyzerConfig(superpixel_compactness=0))


def test_superpixels_tile_a_structured_image():
    img = torch.zeros(3, 40, 48)
    img[:, :, 24:] = 1.0
    img[0, 10:20, 5:15] = 1.0
    masks = superpixel_masks(img, n_segments=20)
    assert masks.shape[1:] == (40, 48) and len(masks) >= 3
    assert (masks.sum(0) == 1).all()  # a partition
    ids = disjoint_masks(masks)
    np.testing.assert_array_equal(partition_ids(superpixel_labels(img, n_segments=20)), ids)  # the fast path
    np.testing.assert_array_equal(partition_ids(superpixel_labels(img, n_segments=20), min_area=60),
                                  disjoint_masks(masks, min_area=60))
    # no segment straddles the vertical edge at column 24
    for k in np.unique(ids):
        cols = np.nonzero(ids == k)[1]
        assert cols.max() < 24 or cols.min() >= 24


# ----------------------------------------------------------------------------- upsampling


def test_stage_sizes():
    assert stage_sizes((14, 14), (224, 224), 4) == [(28, 28), (56, 56), (112, 112), (224, 224)]
    sizes = stage_sizes((14, 14), (550, 688))
    prev = (14, 14)
    for s in sizes:
        assert s[0] / prev[0] <= 2.0 + 1e-6 and s[1] / prev[1] <= 2.0 + 1e-6
        prev = s
    assert sizes[-1] == (550, 688)


def test_jbu_keeps_constant_features_constant():
    torch.manual_seed(0)
    feats = torch.full((2, 5, 7, 9), 0.7) * torch.arange(1, 6).view(1, 5, 1, 1)
    guide = torch.rand(2, 3, 50, 61)
    out = upsample(feats, guide, "bilateral")
    assert out.shape == (2, 5, 50, 61)
    assert (out - feats[:, :, :1, :1]).abs().max() < 1e-5


def _edge_case():
    guide = torch.full((1, 3, 64, 64), 0.1)
    guide[..., 32:] = 0.9
    feats = torch.zeros(1, 2, 8, 8)
    feats[:, 0, :, 4:] = 1.0
    feats[:, 1] = 1 - feats[:, 0]
    ideal = torch.zeros(1, 2, 64, 64)
    ideal[:, 0, :, 32:] = 1.0
    ideal[:, 1] = 1 - ideal[:, 0]
    return feats, guide, ideal


def test_jbu_keeps_guide_edge_sharp_where_bilinear_blurs():
    feats, guide, ideal = _edge_case()
    jbu = upsample(feats, guide, "bilateral")
    lin = upsample(feats, guide, "bilinear")
    row_j, row_l = jbu[0, 0, 32], lin[0, 0, 32]
    width_j = ((row_j > 0.1) & (row_j < 0.9)).sum().item()
    width_l = ((row_l > 0.1) & (row_l < 0.9)).sum().item()
    assert width_l >= 5 and width_j <= 1
    band = slice(26, 38)
    err_j = (jbu - ideal)[..., band].abs().mean()
    err_l = (lin - ideal)[..., band].abs().mean()
    assert err_j < 0.4 * err_l
    assert (jbu - ideal).abs().max() < 0.1 and (lin - ideal).abs().max() > 0.4
    assert torch.equal(bilinear(feats, (64, 64)), lin)


def _featup_state_dict(feat_dim, seed=0):
    """Names and shapes of FeatUp's JBUStack (4 JBULearnedRange stages, key_dim 32, radius 3),
    written out by hand, with the 'upsampler.' prefix of its hub checkpoints and a backbone key."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: 0.1 * torch.randn(*s, generator=g)
    sd = {"model.some_backbone.weight": r(4, 4)}
    for i in range(1, 5):
        p = f"upsampler.up{i}."
        sd[p + "range_temp"] = torch.tensor(0.5)
        sd[p + "range_proj.0.weight"], sd[p + "range_proj.0.bias"] = r(32, 3, 1, 1), r(32)
        sd[p + "range_proj.3.weight"], sd[p + "range_proj.3.bias"] = r(32, 32, 1, 1), r(32)
        sd[p + "fixup_proj.0.weight"], sd[p + "fixup_proj.0.bias"] = r(49, 52, 1, 1), r(49)
        sd[p + "fixup_proj.3.weight"], sd[p + "fixup_proj.3.bias"] = r(49, 49, 1, 1), r(49)
        sd[p + "sigma_spatial"] = torch.tensor(1.0)
    sd["upsampler.fixup_proj.1.weight"], sd["upsampler.fixup_proj.1.bias"] = r(feat_dim, feat_dim, 1, 1), r(feat_dim)
    return sd


@pytest.mark.slow
def test_jbu_loads_featup_state_dict_strictly_and_uses_it(tmp_path):
    sd = _featup_state_dict(6)
    stack = jbu_from_featup_state_dict(sd)
    assert stack.learned and stack.n_stages == 4
    loaded = stack.state_dict()
    assert set(loaded) == {k[len("upsampler."):] for k in sd if k.startswith("upsampler.")}
    assert torch.equal(loaded["up3.range_proj.3.weight"], sd["upsampler.up3.range_proj.3.weight"])
    feats, guide = torch.rand(1, 6, 4, 4), torch.rand(1, 3, 64, 64)
    out = upsample(feats, guide, "jbu", upsampler=stack)
    assert out.shape == (1, 6, 64, 64) and torch.isfinite(out).all()
    # the final fixup is used: out = x + 0.1 * (W x + b); shifting b shifts out by 0.1 * delta
    sd2 = dict(sd)
    sd2["upsampler.fixup_proj.1.bias"] = sd["upsampler.fixup_proj.1.bias"] + 1.0
    out2 = upsample(feats, guide, "jbu", upsampler=jbu_from_featup_state_dict(sd2))
    assert torch.allclose(out2 - out, torch.full_like(out, 0.1), atol=1e-5)
    # the learned range kernel is used: other range_proj weights give other features
    sd3 = dict(sd)
    sd3["upsampler.up4.range_proj.3.weight"] = 5 * sd["upsampler.up4.range_proj.3.weight"]
    out3 = upsample(feats, guide, "jbu", upsampler=jbu_from_featup_state_dict(sd3))
    assert (out3 - out).abs().max() > 1e-3
    # from a file, as the analyzer does
    torch.save(sd, tmp_path / "jbu.pth")
    from anomsynth.analysis.upsample import load_featup_jbu
    assert torch.allclose(upsample(feats, guide, "jbu", upsampler=load_featup_jbu(tmp_path / "jbu.pth")), out)
    with pytest.raises(RuntimeError):  # strict: a wrong shape does not load
        bad = JBUStack(learned=True, feat_dim=5)
        bad.load_state_dict(stack.state_dict(), strict=True)


def test_chunked_score_equals_full_cosine():
    """150 channels > 2*h*w = 96: the score goes through the orthonormal span (exact) and chunks."""
    torch.manual_seed(1)
    feats, guide = torch.randn(2, 150, 6, 8), torch.rand(3, 30, 40)
    assert orthonormal_span(feats).shape[1] == 96
    for method in ("bilinear", "bilateral"):
        analyzer = Analyzer(
            AnalyzerConfig(features="rgb", upsample=method, channel_chunk=16), extractor=load_features("rgb")
        )
        got = analyzer.score(feats, guide)
        up = upsample(feats, guide[None].expand(2, -1, -1, -1), method)
        assert torch.allclose(got, cosine_distance_map(up[:1], up[1:])[0], atol=1e-5)


# ----------------------------------------------------------------------------- embeddings, viz


@pytest.mark.parametrize("method", ["pca", "tsne"])
def test_joint_embedding_shapes_and_shared_scale(method):
    torch.manual_seed(0)
    a = torch.randn(8, 6, 7)
    b = a.clone()
    b[:, :3] += 3.0
    ea, eb = joint_embedding(a, b, method=method, max_points=60)
    assert ea.shape == (6, 7, 3) and eb.shape == (6, 7, 3) and ea.dtype == np.float32
    both = np.concatenate([ea.reshape(-1, 3), eb.reshape(-1, 3)])
    np.testing.assert_allclose(both.min(0), 0.0, atol=1e-6)
    np.testing.assert_allclose(both.max(0), 1.0, atol=1e-6)
    # unchanged pixels (rows 3+) have similar colours in both images; changed ones do not
    same = np.abs(ea[3:] - eb[3:]).mean()
    changed = np.abs(ea[:3] - eb[:3]).mean()
    assert changed > 2 * same


def test_viz_helpers():
    v = np.linspace(0, 1, 12).reshape(3, 4)
    h = viz.heatmap(v)
    assert h.shape == (3, 4, 3) and h.dtype == np.uint8
    assert h[0, 0].sum() < h[-1, -1].sum()  # inferno: dark low, bright high
    img = torch.zeros(3, 3, 4)
    o = viz.overlay(img, h, alpha=0.5)
    np.testing.assert_array_equal(o, np.round(0.5 * h.astype(np.float32)).astype(np.uint8))
    ids = np.zeros((3, 4), int)
    ids[:, 2:] = 1
    ids[0, 0] = -1
    s = viz.segment_boundaries(torch.ones(3, 3, 4), ids)
    assert tuple(s[1, 1]) == (255, 255, 0) and tuple(s[2, 2]) == (255, 255, 0)
    assert tuple(s[2, 0]) == (255, 255, 255) and tuple(s[0, 0]) == (102, 102, 102)
    p = viz.side_by_side(h, np.zeros((5, 2, 3), np.uint8), gap=1)
    assert p.shape == (5, 7, 3)


# ----------------------------------------------------------------------------- CLI


def _scene(h, w, seed=0):
    rng = np.random.default_rng(seed)
    a = np.zeros((h, w, 3), np.uint8)
    a[:] = (60, 120, 40)
    a[: h // 3] = (120, 170, 230)
    a = np.clip(a + rng.integers(-10, 10, a.shape), 0, 255).astype(np.uint8)
    return a


def test_analyze_cli_writes_all_outputs(tmp_path):
    inp = _scene(40, 48)
    edited = inp.copy()
    edited[20:32, 10:22] = (200, 30, 30)  # an "anomaly" the edit changed
    Image.fromarray(inp).save(tmp_path / "in.png")
    Image.fromarray(edited).resize((24, 20)).save(tmp_path / "ed.png")  # edit at a smaller size
    out = tmp_path / "out"
    rc = main(["analyze", str(tmp_path / "in.png"), str(tmp_path / "ed.png"), "-o", str(out), "--features", "rgb",
               "--embedding", "pca"])  # PCA: the same picture file; t-SNE is tested by test_joint_embedding_...
    assert rc == 0
    for name in ("anomaly.npy", "anomaly.png", "overlay.png", "tsne.png", "segments.png", "rgbdiff.png"):
        assert (out / name).is_file(), name
    anomaly = np.load(out / "anomaly.npy")
    assert anomaly.shape == (40, 48) and anomaly.dtype == np.float32
    assert anomaly[22:30, 12:20].mean() > 3 * anomaly[:, 30:].mean()
    for name in ("anomaly.png", "overlay.png", "segments.png", "rgbdiff.png"):
        assert Image.open(out / name).size == (48, 40), name
    tw, th = Image.open(out / "tsne.png").size
    assert th == 40 and tw > 2 * 48


def test_analyze_cli_bad_input_exit_2_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_text("this is not an image\n")
    Image.fromarray(_scene(16, 16)).save(tmp_path / "ok.png")
    rc = main(["analyze", str(bad), str(tmp_path / "ok.png"), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error:") and err.count("\n") == 1 and "bad.png" in err
    assert not (tmp_path / "o" / "anomaly.npy").exists()
    with pytest.raises(SystemExit) as exit_:  # argparse refuses it, naming the option and the value
        main(["analyze", str(tmp_path / "ok.png"), str(tmp_path / "ok.png"), "-o", str(tmp_path / "o"),
              "--superpixel-scales", "1,x"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "argument --superpixel-scales: cannot read '1,x'" in err


def test_analyze_cli_missing_weights_exit_2(tmp_path, capsys):
    Image.fromarray(_scene(16, 16)).save(tmp_path / "ok.png")
    missing = tmp_path / "nope.safetensors"
    rc = main(["analyze", str(tmp_path / "ok.png"), str(tmp_path / "ok.png"), "-o", str(tmp_path / "o"),
               "--features", "maskclip", "--weights", str(missing)])
    err = capsys.readouterr().err
    assert rc == 2 and str(missing) in err and err.count("\n") == 1


def test_upsample_rank_truncation_is_close_to_exact_for_low_rank_features():
    torch.manual_seed(2)
    basis = torch.randn(3, 40)  # features of rank 3 in 40 channels, plus tiny noise
    coeff = torch.randn(2, 6, 8, 3)
    feats = (coeff @ basis).permute(0, 3, 1, 2) + 1e-4 * torch.randn(2, 40, 6, 8)
    guide = torch.rand(3, 24, 32)
    rgb = load_features("rgb")
    exact = Analyzer(AnalyzerConfig(features="rgb", upsample="bilateral"), extractor=rgb).score(feats, guide)
    approx = Analyzer(AnalyzerConfig(features="rgb", upsample="bilateral", upsample_rank=3), extractor=rgb).score(
        feats, guide
    )
    assert (exact - approx).abs().max() < 1e-3
    assert (
        Analyzer(AnalyzerConfig(features="rgb", upsample="bilateral", upsample_rank=1), extractor=rgb).score(
            feats, guide
        )
        - exact
    ).abs().max() > 1e-2


def test_hottest_segment_share_counts_the_segment_where_the_map_peaks():
    from anomsynth.analysis.score import hottest_segment_share

    ids = np.repeat(np.arange(4), 4).reshape(4, 4)  # four rows, one segment each
    ids[0, 0] = -1  # a pixel in no segment, hotter than all: ignored
    anomaly = np.zeros((4, 4), np.float32)
    anomaly[0, 0], anomaly[2, 1] = 9.0, 1.0
    mask = np.zeros((4, 4), bool)
    mask[2, :3] = True
    assert hottest_segment_share(anomaly, ids, mask) == pytest.approx(0.75)  # row 2: 3 of its 4 pixels
    assert hottest_segment_share(anomaly, np.full((4, 4), -1), mask) == 0.0  # no segments: the hottest pixel
    assert hottest_segment_share(anomaly * 0 + mask, np.full((4, 4), -1), mask) == 1.0


def _calibrated_analyzer(**changes) -> Analyzer:
    """The default analysis with the built-in model's calibration (its content null included)."""
    from anomsynth.analysis.fusion import CALIBRATION_FILE
    from anomsynth.diffusion.loaders import DEFAULT_MODEL_DIR

    return Analyzer(AnalyzerConfig(calibration=str(DEFAULT_MODEL_DIR / CALIBRATION_FILE), embedding="none",
                                   **changes))


def _scene_and_edits(n=3, size=(40, 48), edit_size=(20, 24)):
    from anomsynth.world import render_scene

    image = torch.from_numpy(render_scene(7, size=size, n_anomalies=1).image).permute(2, 0, 1).float() / 255
    small = torch.nn.functional.interpolate(image[None], size=edit_size, mode="bilinear", align_corners=False)[0]
    noise = torch.Generator().manual_seed(0)
    return image, [(small + 0.1 * torch.randn(small.shape, generator=noise)).clamp(0, 1) for _ in range(n)]


@pytest.mark.parametrize("rule", ["mean", "median"])
def test_analyze_edits_is_each_edit_analysed_then_combined_exactly(rule):
    """prepare once + analyze_edits = every edit analysed alone (``analyzer(image, edit)``) and
    combined by the config's sample rule, bit for bit; every edit's own map kept."""
    from anomsynth.analysis.results import combine_analyses

    analyzer = _calibrated_analyzer(sample_rule=rule)
    image, edits = _scene_and_edits()
    prepared = analyzer.prepare(image, tuple(edits[0].shape[-2:]))
    combined = analyzer.analyze_edits(prepared, torch.stack(edits))
    alone = [analyzer(image, e) for e in edits]
    by_hand = combine_analyses(alone, rule)
    np.testing.assert_array_equal(combined.anomaly, by_hand.anomaly)
    np.testing.assert_array_equal(combined.raw_score, by_hand.raw_score)
    np.testing.assert_array_equal(combined.sample_maps, np.stack([a.anomaly for a in alone]))
    for space in analyzer.spaces:
        np.testing.assert_array_equal(combined.space_scores[space], by_hand.space_scores[space])
    assert combined.anomaly.shape == (40, 48) and combined.sample_maps.shape == (3, 40, 48)
    assert combined.anomaly.std() > 1e-3  # a map with something in it
    assert {"segments", "content null", "align"} <= set(combined.timings)


def test_prepare_holds_what_depends_on_the_input_and_computes_it_once(monkeypatch):
    analyzer = _calibrated_analyzer()
    image, edits = _scene_and_edits()
    content = analyzer._calibration.content
    calls = []
    original = content.expected_and_spread

    def counted(*args, **kwargs):  # the real content null, its calls counted
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(content, "expected_and_spread", counted)  # undone after the test: the null is shared
    prepared = analyzer.prepare(image, (20, 24))
    assert len(calls) == 1
    assert prepared.edit_size == (20, 24) and tuple(prepared.guide.shape) == (3, 20, 24)
    assert set(prepared.expected) == set(analyzer.spaces)
    assert all(v.shape == (20, 24) for v in prepared.expected.values())
    assert prepared.segment_levels.shape == (len(analyzer.config.superpixel_scales), 40, 48)
    np.testing.assert_array_equal(prepared.segment_ids, analyzer.shown_level(prepared.segment_levels))
    analyzer.analyze_edits(prepared, edits)
    analyzer.analyze_edits(prepared, edits[:1])
    assert len(calls) == 1  # no more content-null queries for more edits of the same input
    one_segment = np.zeros((40, 48), dtype=np.int64)  # known segments are used as given
    flat = analyzer.analyze_edits(analyzer.prepare(image, (20, 24), segment_levels=one_segment), edits[:1])
    assert np.ptp(flat.anomaly) == 0 and flat.segment_levels.shape == (1, 40, 48)
    with pytest.raises(AnomsynthError, match="prepared for 20x24 edits"):
        analyzer.analyze_edits(prepared, [torch.rand(3, 30, 36)])
    with pytest.raises(AnomsynthError, match="at least one edit"):
        analyzer.analyze_edits(prepared, [])
    with pytest.raises(AnomsynthError, match=r"input image must be \(3, H, W\)"):
        analyzer.prepare(torch.rand(1, 40, 48))


def test_the_package_has_no_import_cycle():
    """Every module's imports of anomsynth modules (top level, TYPE_CHECKING blocks included) form
    no cycle: dependencies run one way. (Importing a submodule initialises its parent package
    first, which Python allows; a name taken from a package's ``__init__`` counts as a dependency
    on it.)"""
    import ast
    from pathlib import Path

    import anomsynth

    root = Path(anomsynth.__file__).parent
    modules = {".".join(("anomsynth", *p.relative_to(root).with_suffix("").parts)).removesuffix(".__init__"): p
               for p in root.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        found = set()
        for node in ast.parse(path.read_text()).body:  # module level only: imports inside functions are lazy
            blocks = node.body if isinstance(node, ast.If) else [node]
            for child in blocks:
                if isinstance(child, ast.Import):
                    found |= {a.name for a in child.names}
                elif isinstance(child, ast.ImportFrom):
                    base = child.module or ""
                    if child.level:
                        parts = package.split(".")
                        base = ".".join(parts[: len(parts) - child.level + 1] + [base]).strip(".")
                    # a submodule where the name is one, else a name the module (or package) defines
                    found |= {f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in child.names}
        graph[name] = sorted(m for m in found if m in modules and m != name)
    assert len(graph) > 50 and "anomsynth.analysis.results" in graph["anomsynth.analysis.analyze"]
    state, cycles = {}, []

    def visit(node, trail):
        state[node] = "open"
        for nxt in graph[node]:
            if state.get(nxt) == "open":
                cycles.append(trail[trail.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_flag_threshold_is_half_the_maximum_also_for_calibrated_maps_with_negative_scores():
    from anomsynth.analysis.score import flag_threshold

    anomaly = np.array([[-0.4, 0.1], [0.9, 0.3]], dtype=np.float32)
    assert flag_threshold(anomaly) == pytest.approx(0.45)
    assert (anomaly >= flag_threshold(anomaly)).sum() == 1


def test_sample_rules_combine_the_raw_scores_of_several_edits():
    from anomsynth.analysis.results import combine_analyses

    img = torch.zeros(3, 40, 48)
    img[:, :, 24:] = 1.0
    img[1, 10:20, 5:15] = 1.0
    edits = [img.clone() for _ in range(3)]
    edits[0][1, 10:20, 5:15] = 0.0  # the square changed in two of three edits, the band in one
    edits[1][1, 10:20, 5:15] = 0.0
    edits[2][:, 30:36, 30:44] = 0.5
    analyzer = Analyzer(AnalyzerConfig(superpixels=20, embedding="none"))
    results = [analyzer(img, e) for e in edits]
    raws = np.stack([r.raw_score for r in results])
    mean = combine_analyses(results, "mean")
    np.testing.assert_allclose(mean.raw_score, raws.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(mean.anomaly, np.mean([r.anomaly for r in results], 0), rtol=1e-5, atol=1e-6)
    median = combine_analyses(results, "median")
    np.testing.assert_allclose(median.raw_score, np.median(raws, 0), rtol=1e-6)
    np.testing.assert_allclose(
        median.anomaly, segment_mean(median.raw_score, results[0].segment_levels), rtol=1e-5, atol=1e-6
    )
    lowest = combine_analyses(results, "min")
    np.testing.assert_allclose(lowest.raw_score, raws.min(0), rtol=1e-6)
    assert median.raw_score[15, 10] > median.raw_score[33, 37]  # kept where most edits agree
    assert mean.raw_score[33, 37] > median.raw_score[33, 37]
    np.testing.assert_allclose(combine_analyses(results, "trimmed").raw_score, np.sort(raws, 0)[1], rtol=1e-6)
    np.testing.assert_allclose(
        combine_analyses(results, "lcb").raw_score, raws.mean(0) - raws.std(0), rtol=1e-5, atol=1e-6
    )
    with pytest.raises(AnomsynthError, match="sample rule"):
        combine_analyses(results, "mode")
    with pytest.raises(AnomsynthError, match="unknown sample_rule 'mode'; choose one of mean, median"):
        Analyzer(AnalyzerConfig(sample_rule="mode"))


@pytest.mark.parametrize("bad, message", [
    (dict(segments="sam2"), "unknown segments"), (dict(upsample="nearest"), "unknown upsample"),
    (dict(compare_at="model"), "unknown compare_at 'model'; choose one of edit, input"),
    (dict(null="local"), "unknown null 'local'; choose one of content, content-spread, global"),
    (dict(superpixel_compactness=0), "superpixel_compactness"), (dict(superpixel_scales=(0,)), "superpixel_scales"),
    (dict(sample_rule="mode"), "unknown sample_rule"),
    (dict(fusion_rule="sum"), "unknown fusion_rule 'sum'; choose one of mean, max"),
    (dict(fusion=()), "fused features need"),
])
def test_analyzer_config_validates_itself(bad, message):
    with pytest.raises(AnomsynthError, match=message):
        AnalyzerConfig(**bad)
    with pytest.raises(AnomsynthError, match=message):
        dataclasses.replace(AnalyzerConfig(), **bad)


def test_learned_jbu_weights_are_checked_by_the_analyzer():
    config = AnalyzerConfig(upsample="jbu")  # the weights may be handed to the Analyzer itself
    with pytest.raises(AnomsynthError, match="jbu-checkpoint"):
        Analyzer(config)
