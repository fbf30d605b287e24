"""``python -m anomsynth weights --fetch`` against a local HTTP server (127.0.0.1, a thread) that
serves stand-in files and honours Range requests; the table's sizes and hashes are those of the
stand-ins. The real hosts (Google Drive, Hugging Face, Meta's and FeatUp's servers) are never
contacted: with a mirror every route is plain HTTP to the local server."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import threading
from functools import partial
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from anomsynth import weights
from anomsynth.cli import main
from anomsynth.fetch import FetchError, drive_fetch, fetch, http_fetch, hub_fetch, plan
from anomsynth.weights import BUNDLES, CLIP_HF_REVISION, fetch_targets

EMPTY_HOME = {"HOME": "/nonexistent-home", "HF_HUB_CACHE": "/nonexistent-hub", "TORCH_HOME": "/nonexistent-torch"}


class RangeHandler(SimpleHTTPRequestHandler):
    """Serves files of ``directory``, honouring ``Range: bytes=N-``; records each request."""

    def do_GET(self):  # noqa: N802 (http.server's name)
        path = Path(self.translate_path(self.path))
        self.server.requests.append((self.path, self.headers.get("Range")))
        if not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        start = 0
        if (spec := self.headers.get("Range")) and spec.startswith("bytes="):
            start = int(spec[6:].split("-")[0])
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data) - start))
        self.end_headers()
        self.server.bytes_sent += len(data) - start  # before the write: the client may return as soon as it has them
        self.wfile.write(data[start:])

    def do_HEAD(self):  # noqa: N802 (what huggingface_hub asks before a download)
        path = Path(self.translate_path(self.path))
        self.server.requests.append((f"HEAD {self.path}", None))
        if not path.is_file():
            self.send_error(404)
            return
        self.send_response(200)
        self.send_header("Content-Length", str(path.stat().st_size))
        self.send_header("ETag", f'"{hashlib.sha256(path.read_bytes()).hexdigest()}"')
        self.send_header("X-Repo-Commit", CLIP_HF_REVISION)  # the hub names the commit it resolved
        self.end_headers()

    def log_message(self, *args):
        pass


@pytest.fixture
def server(tmp_path):
    """A mirror folder with a stand-in for every downloadable entry (random bytes, 2-60 kB, the
    entry's name in the folder layout) served on 127.0.0.1; yields (url, server, stand-in table)."""
    root = tmp_path / "mirror"
    rng = np.random.default_rng(0)
    table = []
    for spec in weights.EXPECTED:
        if spec.download is None:
            table.append(spec)
            continue
        data = rng.integers(0, 256, int(rng.integers(2_000, 60_000)), dtype=np.uint8).tobytes()
        (root / spec.names[0]).parent.mkdir(parents=True, exist_ok=True)
        (root / spec.names[0]).write_bytes(data)
        download = dataclasses.replace(spec.download, size_bytes=len(data), sha256=hashlib.sha256(data).hexdigest())
        table.append(dataclasses.replace(spec, download=download))
    httpd = ThreadingHTTPServer(("127.0.0.1", 0), partial(RangeHandler, directory=str(root)))
    httpd.requests, httpd.bytes_sent = [], 0
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}", httpd, tuple(table), root
    httpd.shutdown()
    httpd.server_close()


def test_routes_without_and_with_a_mirror(tmp_path):
    by_key = {p.key: p for p in (plan(s, tmp_path) for s in fetch_targets("paper"))}
    assert by_key["authors-rugd"].route == "drive" and "1AESshTkt8ezzUwYuOYWObZdGRf4HKNYt" in by_key["authors-rugd"].url
    assert by_key["clip"].route == "hub" and by_key["clip"].url == (
        "https://huggingface.co/timm/vit_base_patch16_clip_224.openai/resolve/"
        "977e3dd0ec55ab8da155f2fbeb6b5f54948b6e3d/open_clip_model.safetensors")
    assert by_key["sam-vit-h"].route == "http" and by_key["sam-vit-h"].url.endswith("/sam_vit_h_4b8939.pth")
    assert by_key["sam-vit-h"].size_bytes == 2_564_550_879 and by_key["clip"].size_bytes == 598_516_980
    assert by_key["authors-rugd"].target == tmp_path / "authors-rugd" / "model-10.pt"
    # a mirror sends the Drive and hub files through plain HTTP, under their names in the folder layout
    mirrored = {p.key: p for p in (plan(s, tmp_path, "http://m.example/w/") for s in fetch_targets("paper"))}
    assert {p.route for p in mirrored.values()} == {"http"}
    assert mirrored["authors-rugd"].url == "http://m.example/w/authors-rugd/model-10.pt"
    assert mirrored["clip"].url == "http://m.example/w/open_clip_model.safetensors"
    assert [s.key for s in fetch_targets("paper-lite")] == list(BUNDLES["paper-lite"])
    assert "sam-vit-b" in BUNDLES["paper-lite"] and "sam-vit-h" not in BUNDLES["paper-lite"]


def test_unknown_bundle_and_unpublished_entry_are_one_line_errors():
    with pytest.raises(weights.AnomsynthError, match="choose one of paper, paper-lite, authors-rugd"):
        fetch_targets("everything")
    with pytest.raises(weights.AnomsynthError, match="'authors-rellis': not published anywhere"):
        fetch_targets("authors-rellis")


def test_full_fetch_writes_the_files_and_a_rerun_skips_them(server, tmp_path, monkeypatch, capsys):
    url, httpd, table, root = server
    monkeypatch.setattr(weights, "EXPECTED", table)
    for key, value in EMPTY_HOME.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "weights"
    assert main(["weights", "--fetch", "paper", "--dir", str(out), "--mirror", url]) == 0
    printed = capsys.readouterr().out
    for key in BUNDLES["paper"]:
        name = weights.BY_KEY[key].names[0]
        assert (out / name).read_bytes() == (root / name).read_bytes(), key
        assert f"{key}: downloaded" in printed
    assert not list(out.rglob("*.part"))
    assert not (out / "sam_vit_b_01ec64.pth").exists()  # not in the bundle
    assert "fetched 4 of 4 files" in printed
    # it ends with the inventory of the folder: each stand-in found there (not a real checkpoint)
    assert f"weights folder: {out}" in printed and f"file     {out}/sam_vit_h_4b8939.pth" in printed
    assert "[WRONG  ] sam-vit-h" in printed
    served = len(httpd.requests)
    assert served == 4
    assert main(["weights", "--fetch", "paper", "--dir", str(out), "--mirror", url]) == 0
    assert "sam-vit-h: present" in capsys.readouterr().out
    assert len(httpd.requests) == served  # nothing asked of the server again


def test_resume_after_a_truncated_part(server, tmp_path):
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "sam-vit-b")
    whole = (root / "sam_vit_b_01ec64.pth").read_bytes()
    out = tmp_path / "w"
    out.mkdir()
    (out / "sam_vit_b_01ec64.pth.part").write_bytes(whole[:1234])
    [outcome] = fetch([spec], out, url, log=lambda line: None)
    assert outcome.status == "resumed"
    assert (out / "sam_vit_b_01ec64.pth").read_bytes() == whole
    assert httpd.requests == [("/sam_vit_b_01ec64.pth", "bytes=1234-")]
    assert httpd.bytes_sent == len(whole) - 1234
    assert not (out / "sam_vit_b_01ec64.pth.part").exists()


def test_a_part_holding_every_byte_is_checked_and_placed(server, tmp_path):
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "featup-maskclip")
    spec = dataclasses.replace(spec, download=dataclasses.replace(spec.download, size_bytes=None))  # unpublished
    whole = (root / spec.names[0]).read_bytes()
    (tmp_path / (spec.names[0] + ".part")).write_bytes(whole)
    [outcome] = fetch([spec], tmp_path, url, log=lambda line: None)
    assert outcome.status == "resumed" and httpd.requests[0][1] == f"bytes={len(whole)}-"  # answered 416
    assert (tmp_path / spec.names[0]).read_bytes() == whole


@pytest.mark.parametrize("wrong", ["size", "sha256"])
def test_a_mismatch_is_a_clear_error_and_leaves_no_file(server, tmp_path, wrong):
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "sam-vit-h")
    d = spec.download
    bad = dataclasses.replace(d, size_bytes=d.size_bytes + 1) if wrong == "size" else \
        dataclasses.replace(d, sha256="0" * 64)
    spec = dataclasses.replace(spec, download=bad)
    errors = []
    out = tmp_path / "w"
    [outcome] = fetch([spec], out, url, log=lambda line: None, error_log=errors.append)
    assert outcome.status == "failed"
    assert len(errors) == 1 and "\n" not in errors[0] and errors[0].startswith("error: sam-vit-h: ")
    assert f"{wrong} mismatch" in errors[0] and "nothing kept" in errors[0]
    if wrong == "size":
        assert f"has {d.size_bytes} bytes, expected {d.size_bytes + 1}" in errors[0]
    else:
        assert f"expected {'0' * 64}" in errors[0]
    assert list(out.iterdir()) == []  # no final file, no .part


def test_unreachable_host_gives_one_line_per_file_and_keeps_the_others(server, tmp_path, monkeypatch, capsys):
    url, httpd, table, root = server
    monkeypatch.setattr(weights, "EXPECTED", table)
    for key, value in EMPTY_HOME.items():
        monkeypatch.setenv(key, value)
    out = tmp_path / "w"
    # the port of a server just closed: nothing listens there
    probe = ThreadingHTTPServer(("127.0.0.1", 0), RangeHandler)
    dead = f"http://127.0.0.1:{probe.server_address[1]}"
    probe.server_close()
    assert main(["weights", "--fetch", "paper-lite", "--dir", str(out), "--mirror", dead]) == 2
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 5  # one per file and the summary
    assert all(f"cannot reach 127.0.0.1:{probe.server_address[1]}" in line for line in lines[:4])
    assert "4 file(s) not fetched: authors-rugd, clip, featup-maskclip, sam-vit-b" in lines[4]
    assert "paper configuration: not ready" in captured.out  # the inventory still printed
    # one file already fetched stays, and the others go on
    (out / "sam_vit_b_01ec64.pth").write_bytes((root / "sam_vit_b_01ec64.pth").read_bytes())
    assert main(["weights", "--fetch", "paper-lite", "--dir", str(out), "--mirror", url]) == 0
    printed = capsys.readouterr().out
    assert "sam-vit-b: present" in printed and "clip: downloaded" in printed


def test_a_foreign_file_under_the_final_name_is_not_overwritten(server, tmp_path):
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "sam-vit-b")
    (tmp_path / "sam_vit_b_01ec64.pth").write_bytes(b"mine")
    errors = []
    [outcome] = fetch([spec], tmp_path, url, log=lambda line: None, error_log=errors.append)
    assert outcome.status == "failed" and "exists with 4 bytes" in errors[0]
    assert (tmp_path / "sam_vit_b_01ec64.pth").read_bytes() == b"mine" and httpd.requests == []


def test_http_error_is_one_line(server, tmp_path):
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "sam-vit-l")
    (root / spec.names[0]).unlink()
    with pytest.raises(FetchError, match=r"^sam-vit-l: HTTP 404 .* from http://127\.0\.0\.1:\d+/sam_vit_l_0b3195\.pth$"):
        http_fetch(plan(spec, tmp_path, url))


def test_hub_route_through_huggingface_hub(server, tmp_path, monkeypatch):
    """The real hf_hub_download at the pinned revision, from a local server laid out as the hub's
    resolve URLs (HEAD for the metadata, then GET), staged in DIR/.hub and checked by sha256."""
    import huggingface_hub.constants

    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "clip")
    d = spec.download
    hub_path = root / d.hub_repo / "resolve" / d.hub_revision / d.hub_file
    hub_path.parent.mkdir(parents=True)
    hub_path.write_bytes((root / d.hub_file).read_bytes())
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)  # only this local "hub" is asked
    out = tmp_path / "w"
    out.mkdir()
    assert hub_fetch(plan(spec, out), spec, endpoint=url) == "downloaded"
    assert (out / "open_clip_model.safetensors").read_bytes() == hub_path.read_bytes()
    assert sorted(p.name for p in out.iterdir()) == ["open_clip_model.safetensors"]  # staging removed
    resolve = f"/{d.hub_repo}/resolve/{d.hub_revision}/{d.hub_file}"
    assert (f"HEAD {resolve}", None) in httpd.requests and any(r[0] == resolve for r in httpd.requests)


def test_hub_route_offline_is_one_line(tmp_path, monkeypatch):
    import huggingface_hub.constants

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    [spec] = fetch_targets("clip")
    with pytest.raises(FetchError, match=r"^clip: huggingface_hub could not fetch .*HF_HUB_OFFLINE is set") as error:
        hub_fetch(plan(spec, tmp_path), spec)
    assert "\n" not in str(error.value) and list(tmp_path.iterdir()) == []


def test_drive_route_through_gdown(server, tmp_path):
    """The real gdown.download, given the local server's link in place of the Drive id."""
    url, httpd, table, root = server
    spec = next(s for s in table if s.key == "authors-rugd")
    out = tmp_path / "w"
    (out / "authors-rugd").mkdir(parents=True)
    assert drive_fetch(plan(spec, out), spec, url=f"{url}/authors-rugd/model-10.pt") == "downloaded"
    assert (out / "authors-rugd/model-10.pt").read_bytes() == (root / "authors-rugd/model-10.pt").read_bytes()
    assert sorted(p.name for p in (out / "authors-rugd").iterdir()) == ["model-10.pt"]


def test_fetch_needs_a_folder(monkeypatch, capsys):
    monkeypatch.delenv(weights.ENV, raising=False)
    assert main(["weights", "--fetch", "paper"]) == 2
    assert "error: --fetch needs a folder: --dir DIR" in capsys.readouterr().err


def test_listing_prints_each_link_and_size(tmp_path, monkeypatch, capsys):
    for key, value in EMPTY_HOME.items():
        monkeypatch.setenv(key, value)
    assert main(["weights", "--dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "https://drive.google.com/file/d/1AESshTkt8ezzUwYuOYWObZdGRf4HKNYt/view?usp=sharing" in out
    assert ("https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth\n"
            "           2.56 GB (2,564,550,879 bytes)") in out
    assert ("https://marhamilresearch4.blob.core.windows.net/feature-upsampling-public/pretrained/no_norm/"
            "maskclip_jbu_stack_cocostuff.ckpt") in out
    assert "Hugging Face timm/vit_base_patch16_clip_224.openai, file open_clip_model.safetensors" in out
    assert f"--fetch paper-lite --dir {tmp_path}" in out
    assert main(["weights", "--dir", str(tmp_path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["downloads"]["sam-vit-b"]["size_bytes"] == 375_042_383
    assert data["bundles"]["paper"] == list(BUNDLES["paper"])
