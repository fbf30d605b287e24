"""The pure parts of the research scripts: the frontier's table and Pareto set, the probe's power law, the domain
check's composites, threshold and photo sets."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(method, ap, f1):
    return {"method": method, "weighted": {"ap": ap, "f1_star": f1, "ci95": {"ap": [ap - 0.1, ap + 0.1],
                                                                         "f1_star": [f1 - 0.1, f1 + 0.1]}}}


def test_frontier_rows_pair_each_point_with_the_default_and_sort_by_time():
    frontier = _script("frontier")
    results = {"methods": [_row("ours", 0.50, 0.20), _row("ours[samples=1,steps=8]", 0.40, 0.15),
                           _row("ours[samples=12,steps=8]", 0.55, 0.22), _row("ours[samples=6,steps=4]", 0.45, 0.2)],
               # eval's comparisons are ours minus the other method
               "comparisons": [{"method": "ours[samples=1,steps=8]", "weighted.ap": {"difference": 0.10,
                                                                                    "ci95": [0.05, 0.15]}},
                               {"method": "ours[samples=12,steps=8]", "weighted.ap": {"difference": -0.05,
                                                                                     "ci95": [-0.08, 0.01]}}]}
    timings = {"methods": {"ours": {"cpu_s": 6.0, "samples": 6, "steps": 8},
                           "ours[samples=1,steps=8]": {"cpu_s": 2.0, "samples": 1, "steps": 8},
                           "ours[samples=12,steps=8]": {"cpu_s": 11.0, "samples": 12, "steps": 8},
                           "ours[samples=6,steps=4]": {"cpu_s": 4.0, "samples": 6, "steps": 4}}}
    rows = frontier.frontier_rows(results, timings)
    assert [r["method"] for r in rows] == ["ours[samples=1,steps=8]", "ours[samples=6,steps=4]", "ours",
                                           "ours[samples=12,steps=8]"]
    one, twelve = rows[0], rows[-1]
    assert one["ap_vs_default"] == pytest.approx(-0.10) and one["ap_vs_default_ci"] == pytest.approx([-0.15, -0.05])
    assert twelve["ap_vs_default"] == pytest.approx(0.05) and twelve["ap_vs_default_ci"] == pytest.approx([-0.01, 0.08])
    assert rows[2]["ap_vs_default"] is None  # the default itself
    assert [r["method"] for r in frontier.pareto(rows)] == ["ours[samples=1,steps=8]", "ours[samples=6,steps=4]",
                                                            "ours", "ours[samples=12,steps=8]"]
    rows[1]["ap"] = 0.30  # now slower and worse than 1 x 8: off the frontier
    assert "ours[samples=6,steps=4]" not in [r["method"] for r in frontier.pareto(rows)]
    table = frontier.markdown("world-val", rows)
    assert "| 6 × 8 (default) | 6.00 | 0.500 [0.40, 0.60] | 0.200 [0.10, 0.30] | – |" in table
    assert "| 12 × 8 | 11.00 | 0.550 [0.45, 0.65] | 0.220 [0.12, 0.32] | +0.050 [-0.010, +0.080] |" in table


def test_power_fit_recovers_a_power_law():
    probe = _script("scaling_probe")
    cpu = [1.0, 2.0, 4.0, 8.0, 16.0]
    a, k = probe.power_fit(cpu, [0.3 * c ** -0.4 for c in cpu])
    assert a == pytest.approx(0.3, rel=1e-4) and k == pytest.approx(0.4, rel=1e-4)
    # where that law reaches an error: 0.3 * c^-0.4 = 0.075 at c = 4^(1/0.4) = 32
    assert probe.cpu_minutes_to(a, k, 0.075) == pytest.approx(32.0, rel=1e-3)
    assert probe.cpu_minutes_to(0.3, 0.0, 0.075) == float("inf")  # a flat curve never gets there


def test_domain_composites_and_their_cell_labels():
    """The domain nets' composites: each image is the photo where its mask is 1 and the scene where
    it is 0; the cell loss labels only the cells that are mostly one or the other."""
    import sys

    import torch

    sys.path.insert(0, str(ROOT / "experiments"))  # domain_calibration's own imports
    calibration = _script("domain_calibration")
    from anomsynth.domain_net import DomainNet

    world, photos = torch.zeros(5, 3, 64, 80), torch.ones(4, 3, 64, 80)
    images, mask = calibration.composites(world, photos, 32, torch.Generator().manual_seed(0))
    assert images.shape == (32, 3, 64, 80) and mask.shape == (32, 1, 64, 80)
    assert torch.equal(images, mask.expand_as(images))  # photo (1) where the mask is 1, scene (0) elsewhere
    shares = mask.mean(dim=(1, 2, 3))
    assert shares.min() > 0 and shares.max() < 1 and (shares > 0.5).any() and (shares < 0.5).any()
    net = DomainNet()
    loss = calibration.cell_loss(net, images, mask)
    assert loss.ndim == 0 and torch.isfinite(loss)
    with torch.no_grad():  # a net that reads the cells right has a small loss, one that reads them wrong a large one
        for p in net.parameters():
            p.zero_()
        net.head.bias.fill_(-20.0)  # "world" everywhere
        wrong = calibration.cell_loss(net, images, mask)
        only_world = torch.zeros_like(mask)
        right = calibration.cell_loss(net, torch.zeros_like(images), only_world)
    assert right < 1e-6 < 1.0 < wrong


def test_domain_threshold_is_the_clean_quantile_or_the_higher_of_it_and_the_world_rate():
    """Worked by hand: ten clean scenes scoring 0..9 and ten anomalous ones scoring 10..19."""
    import sys

    import numpy as np

    sys.path.insert(0, str(ROOT / "experiments"))
    calibration = _script("domain_calibration")
    scores = np.arange(20.0)
    clean = np.arange(20) < 10
    world = np.ones(20, bool)
    # the clean quantile 0.5 is 4.5; 10 % of all twenty (two) lie above 17.1, the 0.9 quantile
    assert calibration.threshold_of(scores, clean, world, 0.5, 0.1) == pytest.approx(17.1)
    # a world rate of a half: the median of all (9.5) binds, above the clean quantiles 0.5 (4.5) and 1.0 (9.0)
    assert calibration.threshold_of(scores, clean, world, 0.5, 0.5) == pytest.approx(9.5)
    assert calibration.threshold_of(scores, clean, world, 1.0, 0.5) == pytest.approx(9.5)
    # only the clean quantile binds where the world rate is loose
    assert calibration.threshold_of(scores, clean, world, 1.0, 1.0) == pytest.approx(9.0)
    # without a world rate, the clean quantile alone
    assert calibration.threshold_of(scores, clean, world, 0.5) == pytest.approx(4.5)
    # photos among the items do not count as world
    world[15:] = False
    assert calibration.threshold_of(scores, clean, world, 0.5, 0.2) == pytest.approx(np.quantile(np.arange(15.0), 0.8))


def test_the_fifth_photo_set_flattens_cut_outs_and_converts_bitmaps(tmp_path, monkeypatch):
    """gather_fifth on a stand-in source archive: a JPEG is copied as it is, a BMP becomes PNG and
    a cut-out with transparency is flattened on white, as anomsynth reads it."""
    import io
    import tarfile

    import numpy as np
    from PIL import Image

    photos = _script("domain_photos")

    def encoded(image: Image.Image, kind: str) -> bytes:
        buffer = io.BytesIO()
        image.save(buffer, kind)
        return buffer.getvalue()

    cut_out = np.zeros((12, 10, 4), np.uint8)
    cut_out[..., 0] = 200
    cut_out[:6, :, 3] = 255  # the top half opaque red, the bottom half transparent
    files = {"inputs/a.jpg": encoded(Image.new("RGB", (10, 12), (10, 200, 30)), "JPEG"),
             "inputs/b.bmp": encoded(Image.new("RGB", (10, 12), (40, 50, 60)), "BMP"),
             "inputs/c-alpha.png": encoded(Image.fromarray(cut_out, "RGBA"), "PNG")}
    archives = tmp_path / "archives"
    archives.mkdir()
    with tarfile.open(archives / "thing-1.0.tar.gz", "w:gz") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(f"thing-1.0/{name}")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    monkeypatch.setattr(photos, "FIFTH", {"thing": ("thing-*.tar.gz", "inputs/", ("a.jpg", "b.bmp", "c-alpha.png"))})
    written = {}
    photos.gather_fifth(archives, lambda name, data: written.__setitem__(name, data))
    assert sorted(written) == ["thing-a.jpg", "thing-b.png", "thing-c-alpha.png"]
    assert written["thing-a.jpg"] == files["inputs/a.jpg"]
    bitmap = np.asarray(Image.open(io.BytesIO(written["thing-b.png"])))
    assert bitmap.shape == (12, 10, 3) and (bitmap == (40, 50, 60)).all()
    flat = Image.open(io.BytesIO(written["thing-c-alpha.png"]))
    assert flat.mode == "RGB"
    flat = np.asarray(flat)
    assert (flat[:6] == (200, 0, 0)).all() and (flat[6:] == 255).all()  # transparent: white, not black


def test_the_sixth_photo_set_reads_the_landscapes_on_white_and_names_a_missing_one(tmp_path, monkeypatch):
    import io

    import numpy as np
    from PIL import Image

    photos = _script("domain_photos")
    tile = np.zeros((10, 16, 4), np.uint8)
    tile[5:, :, 1] = 180
    tile[5:, :, 3] = 255  # the ground opaque green, the sky above it cut out
    (tmp_path / "landscapes" / "meadow").mkdir(parents=True)
    Image.fromarray(tile, "RGBA").save(tmp_path / "landscapes" / "meadow" / "meadow1.png")
    monkeypatch.setattr(photos, "SIXTH", ("meadow/meadow1.png",))
    written = {}
    photos.gather_sixth(tmp_path, lambda name, data: written.__setitem__(name, data))
    assert list(written) == ["stellarium-meadow1.png"]
    flat = np.asarray(Image.open(io.BytesIO(written["stellarium-meadow1.png"])))
    assert flat.shape == (10, 16, 3) and (flat[:5] == 255).all() and (flat[5:] == (0, 180, 0)).all()
    monkeypatch.setattr(photos, "SIXTH", ("meadow/meadow2.png",))
    with pytest.raises(SystemExit, match="meadow2.png .*apt-get install --no-install-recommends stellarium-data"):
        photos.gather_sixth(tmp_path, lambda name, data: None)


def test_the_seventh_photo_set_reads_debian_packages_and_qt_resources(tmp_path, monkeypatch):
    """gather_seventh on stand-in Debian packages (ar archives around a data.tar.xz): a JPEG is
    copied as it is, a cut-out flattened on white, and the WebP photos inside a compiled Qt resource
    file (one zlib-compressed, one stored, in a subfolder) become PNG with the same pixels."""
    import io
    import struct
    import tarfile
    import zlib

    import numpy as np
    from PIL import Image

    photos = _script("domain_photos")

    def encoded(image: Image.Image, kind: str, **options) -> bytes:
        buffer = io.BytesIO()
        image.save(buffer, kind, **options)
        return buffer.getvalue()

    def deb(path, files: dict) -> None:
        data = io.BytesIO()
        with tarfile.open(fileobj=data, mode="w:xz") as tar:
            for name, blob in files.items():
                info = tarfile.TarInfo(f"./{name}")
                info.size = len(blob)
                tar.addfile(info, io.BytesIO(blob))
        out = b"!<arch>\n"
        for member, blob in (("debian-binary", b"2.0\n"), ("data.tar.xz", data.getvalue())):
            out += f"{member + '/':<16}{0:<12}{0:<6}{0:<6}{100644:<8}{len(blob):<10}`\n".encode() + blob
            out += b"\n" * (len(blob) % 2)
        path.write_bytes(out)

    def rcc(files: dict) -> bytes:
        """A Qt resource file (version 2) of ``{path: (bytes, compressed)}``; folders breadth first, so
        that each folder's children have consecutive indices."""
        root: dict = {}
        for path, blob in files.items():
            *folders, leaf = path.split("/")
            node = root
            for folder in folders:
                node = node.setdefault(folder, {})
            node[leaf] = blob
        order, tree, names, payloads = [("", root)], b"", b"", b""
        for name, item in order:  # grows while it is read
            name_offset = len(names)
            names += struct.pack(">HI", len(name), 0) + name.encode("utf-16-be")
            if isinstance(item, dict):
                tree += struct.pack(">IHII", name_offset, 2, len(item), len(order)) + bytes(8)
                order += list(item.items())
            else:
                blob, compressed = item
                stored = struct.pack(">I", len(blob)) + zlib.compress(blob) if compressed else blob
                tree += struct.pack(">IHHHI", name_offset, int(compressed), 0, 0, len(payloads)) + bytes(8)
                payloads += struct.pack(">I", len(stored)) + stored
        header = 20
        return (b"qres" + struct.pack(">IIII", 2, header + len(payloads) + len(names), header, header + len(payloads))
                + payloads + names + tree)

    meadow = np.zeros((16, 20, 3), np.uint8)
    meadow[8:, :, 1] = 170  # green below
    meadow[:8, :, 2] = 230  # blue above
    hen = np.full((12, 14, 3), (150, 80, 20), np.uint8)
    cow, hen_webp = encoded(Image.fromarray(meadow), "WEBP", lossless=True), encoded(Image.fromarray(hen), "WEBP",
                                                                                     lossless=True)
    cut_out = np.zeros((10, 8, 4), np.uint8)
    cut_out[..., 2] = 120
    cut_out[:5, :, 3] = 255  # the top half opaque blue, the bottom half transparent
    jpeg = encoded(Image.new("RGB", (10, 12), (10, 200, 30)), "JPEG")
    archives = tmp_path / "archives"
    archives.mkdir()
    deb(archives / "views_1.0_all.deb", {"usr/share/views/field.jpg": jpeg,
                                         "usr/share/views/hills.png": encoded(Image.fromarray(cut_out, "RGBA"), "PNG")})
    deb(archives / "game-data_2.0_all.deb", {
        "usr/share/game/rcc/zoo.rcc": rcc({"res/cow.webp": (cow, True), "res/sub/hen.webp": (hen_webp, False),
                                           "res/logo.svg": (b"<svg/>", True)})})
    monkeypatch.setattr(photos, "SEVENTH", {"views": ("views_*.deb", "usr/share/views/", ("field.jpg", "hills.png"))})
    monkeypatch.setattr(photos, "SEVENTH_ALPHA", ("hills.png",))
    monkeypatch.setattr(photos, "SEVENTH_GCOMPRIS", ("game-data_*.deb", "usr/share/game/rcc/",
                                                     {"zoo": ("res/", ("cow.webp", "sub/hen.webp"))}))
    written = {}
    photos.gather_seventh(archives, lambda name, data: written.__setitem__(name, data))
    assert sorted(written) == ["gcompris-zoo-cow.png", "gcompris-zoo-sub_hen.png", "views-field.jpg",
                               "views-hills.png"]
    assert written["views-field.jpg"] == jpeg
    flat = Image.open(io.BytesIO(written["views-hills.png"]))
    assert flat.mode == "RGB"
    flat = np.asarray(flat)
    assert (flat[:5] == (0, 0, 120)).all() and (flat[5:] == 255).all()  # transparent: white, not black
    for name, pixels in (("gcompris-zoo-cow.png", meadow), ("gcompris-zoo-sub_hen.png", hen)):
        png = Image.open(io.BytesIO(written[name]))
        assert png.format == "PNG" and png.mode == "RGB" and (np.asarray(png) == pixels).all()
    monkeypatch.setattr(photos, "SEVENTH_GCOMPRIS", ("game-data_*.deb", "usr/share/game/rcc/",
                                                     {"zoo": ("res/", ("pig.webp",))}))
    with pytest.raises(SystemExit, match="no res/pig.webp in zoo.rcc"):
        photos.gather_seventh(archives, lambda name, data: None)


def test_domain_cue_weights_give_each_cue_its_share_of_the_spread():
    """Worked by hand: on the clean items the three log-odds spread 2, 4 and 0.5 (population sd)."""
    import sys

    import numpy as np

    sys.path.insert(0, str(ROOT / "experiments"))
    calibration = _script("domain_calibration")
    clean = np.array([True, True, False])
    cues = np.array([[-1.0, 3.0, 50.0], [0.0, 8.0, -9.0], [2.0, 3.0, 7.0]])  # sds over the clean two: 2, 4, 0.5
    # the first two alone: 0.3 / 2 and 0.7 / 4, the detail nets none
    assert calibration.cue_weights(cues, clean, 0.7, 0.0) == pytest.approx([0.15, 0.175, 0.0])
    # their sum spreads |0.15 * 4 + 0.175 * 8| / 2 = 1.0 over the clean two; half of the score to the detail nets
    assert calibration.cue_weights(cues, clean, 0.7, 0.5) == pytest.approx([0.075, 0.0875, 1.0])
    # all of it to the detail nets
    assert calibration.cue_weights(cues, clean, 0.7, 1.0) == pytest.approx([0.0, 0.0, 2.0])


def test_domain_detail_crops_and_a_detail_net_that_learns_them():
    """Crops are square pieces of what the detail nets read, scenes are resized as a user's tool
    might; a detail net fitted on flat "scenes" against noisy "photos" tells the two apart,
    location by location."""
    import sys

    import numpy as np
    import torch

    sys.path.insert(0, str(ROOT / "experiments"))
    calibration = _script("domain_calibration")
    from anomsynth.domain_net import DETAIL_STRIDES

    rng = np.random.default_rng(0)
    image = torch.linspace(0, 1, 60 * 70).reshape(1, 60, 70).expand(3, -1, -1).contiguous()
    crops = calibration.detail_crops(image, 5, rng, side=16)
    assert crops.shape == (5, 3, 16, 16) and crops.dtype == torch.uint8
    whole = (image * 255).round().to(torch.uint8)
    assert all(any(torch.equal(c, whole[:, t:t + 16, x:x + 16]) for t in range(45) for x in range(55)) for c in crops)
    assert calibration.detail_crops(torch.rand(3, 20, 30), 2, rng).shape == (2, 3, 48, 48)  # padded to 48 first
    for _ in range(6):  # a scene resized to a random long side of SIDES, its aspect kept, by either resampler
        resized = calibration.rescaled(image, rng)
        assert max(resized.shape[-2:]) in calibration.SIDES and 0 <= resized.min() and resized.max() <= 1
        assert abs(resized.shape[-1] / resized.shape[-2] - 70 / 60) < 0.05
    generator = torch.Generator().manual_seed(0)
    flat = (torch.rand(64, 3, 1, 1, generator=generator) * 255).expand(-1, -1, 16, 16).to(torch.uint8)
    noisy = (torch.rand(64, 3, 16, 16, generator=generator) * 255).to(torch.uint8)
    net = calibration.train_detail_net(flat, noisy, 5, 0, 0.75, batch=16)
    assert net.strides == DETAIL_STRIDES
    with torch.no_grad():
        world, photo = net(flat[:8].float() / 127.5 - 1), net(noisy[:8].float() / 127.5 - 1)
    assert world.max() < 0 < photo.min()
