"""Download the real weights into a weights folder: ``python -m anomsynth weights --fetch``.

Each entry of :data:`anomsynth.weights.EXPECTED` with a :class:`~anomsynth.weights.Download` goes
to ``DIR/<its first name>`` (the layout :func:`anomsynth.weights.find_weights` reads) by its route:

* ``http``: urllib; a partial download is kept as ``NAME.part`` and resumed with a Range request;
* ``hub``: ``huggingface_hub.hf_hub_download`` at the pinned revision into ``DIR/.hub`` (its own
  resumable staging), then moved into place;
* ``drive``: ``gdown.download(id=..., resume=True)`` to ``NAME.drive`` (gdown keeps and resumes its
  own ``.part`` files), then moved into place.

Every file is checked before it gets its final name (size where known, sha256 where known; the
rename is atomic), so a final name always holds a complete, checked file; one already there with
the right size is skipped. A mirror (``--mirror URL`` or ``$ANOMSYNTH_WEIGHTS_MIRROR``, for mirrors
and tests) replaces every route by plain HTTP from ``URL/<the same relative name>``.
"""

from __future__ import annotations

import hashlib
import http.client
import os
import shutil
import urllib.error
import urllib.request
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from anomsynth.errors import AnomsynthError
from anomsynth.weights import Expected

MIRROR_ENV = "ANOMSYNTH_WEIGHTS_MIRROR"
CHUNK = 1 << 20
TIMEOUT_S = 30.0


class FetchError(AnomsynthError):
    """One file could not be fetched; the message is one line."""


@dataclass(frozen=True)
class Plan:
    """How one entry is fetched: ``route`` (http, hub or drive), from ``url`` to ``target``."""

    key: str
    route: str
    url: str
    target: Path
    size_bytes: int | None
    sha256: str | None


def plan(spec: Expected, folder: Path, mirror: str | None = None) -> Plan:
    """The route for one entry; with a mirror every route is plain HTTP from ``mirror/<name>``."""
    d = spec.download
    if d is None:
        raise FetchError(f"{spec.key}: not published anywhere")
    name = spec.names[0]
    if mirror:
        return Plan(spec.key, "http", mirror.rstrip("/") + "/" + name, folder / name, d.size_bytes, d.sha256)
    return Plan(spec.key, d.route, d.url, folder / name, d.size_bytes, d.sha256)


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            digest.update(block)
    return digest.hexdigest()


def check_and_place(p: Plan, staged: Path, served_size: int | None = None) -> None:
    """Check ``staged`` (size, sha256) and rename it to ``p.target``; a file that fails is removed."""
    got = staged.stat().st_size
    want = p.size_bytes if p.size_bytes is not None else served_size
    if want is not None and got != want:
        staged.unlink()
        raise FetchError(f"{p.key}: size mismatch: got {got} bytes, expected {want}; nothing kept")
    if p.sha256 is not None:
        digest = file_sha256(staged)
        if digest != p.sha256:
            staged.unlink()
            raise FetchError(f"{p.key}: sha256 mismatch: got {digest}, expected {p.sha256}; nothing kept")
    os.replace(staged, p.target)


def http_fetch(p: Plan, progress: Callable[[int, int | None], None] | None = None) -> str:
    """Plain HTTP with resume: bytes go to ``TARGET.part``, continued by a Range request."""
    part = p.target.with_name(p.target.name + ".part")
    have = part.stat().st_size if part.exists() else 0
    if p.size_bytes is not None and have > p.size_bytes:
        part.unlink()
        have = 0
    host = urlsplit(p.url).netloc or p.url
    total = None
    if p.size_bytes is None or have < p.size_bytes:
        headers = {"User-Agent": "anomsynth-weights"} | ({"Range": f"bytes={have}-"} if have else {})
        try:
            response = urllib.request.urlopen(urllib.request.Request(p.url, headers=headers), timeout=TIMEOUT_S)
        except urllib.error.HTTPError as error:
            if error.code != 416 or not have:  # 416: the .part already holds every byte
                raise FetchError(f"{p.key}: HTTP {error.code} {error.reason} from {p.url}") from None
            response = None
        except (OSError, http.client.HTTPException) as error:  # URLError is an OSError
            reason = getattr(error, "reason", error)
            raise FetchError(f"{p.key}: cannot reach {host} ({reason})") from None
        if response is not None:
            with response:
                resumed = response.status == 206
                length = response.headers.get("Content-Length")
                if resumed:  # Content-Range: bytes START-END/TOTAL
                    span, _, whole = response.headers.get("Content-Range", "").partition("/")
                    if not span.replace("bytes ", "").startswith(f"{have}-"):
                        raise FetchError(f"{p.key}: {host} answered the resume with {span!r}, not from byte {have}")
                    total = int(whole) if whole.isdigit() else None
                else:
                    have = 0
                    total = int(length) if length and length.isdigit() else None
                if p.size_bytes is not None and total is not None and total != p.size_bytes:
                    part.unlink(missing_ok=True)
                    raise FetchError(f"{p.key}: size mismatch: {host} has {total} bytes, expected {p.size_bytes}; "
                                     "nothing kept")
                try:
                    with open(part, "ab" if resumed else "wb") as out:
                        done = have
                        while block := response.read(CHUNK):
                            out.write(block)
                            done += len(block)
                            if progress:
                                progress(done, total or p.size_bytes)
                except (OSError, http.client.HTTPException) as error:  # timeouts, resets, short reads
                    raise FetchError(f"{p.key}: the download from {host} broke off ({error}); run again to "
                                     "resume") from None
    got = part.stat().st_size
    want = p.size_bytes if p.size_bytes is not None else total
    if want is not None and got < want:
        raise FetchError(f"{p.key}: {host} sent {got} of {want} bytes; run again to resume")
    check_and_place(p, part, total)
    return "resumed" if have else "downloaded"


def first_line(error: Exception) -> str:
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0]}" if text else type(error).__name__


def hub_fetch(p: Plan, spec: Expected, endpoint: str | None = None) -> str:
    """huggingface_hub into ``DIR/.hub`` (resumable there), then checked and moved into place.
    ``endpoint``: another hub than huggingface_hub's default (``$HF_ENDPOINT``, else huggingface.co)."""
    from huggingface_hub import hf_hub_download

    d = spec.download
    staging = p.target.parent / ".hub"
    try:
        path = hf_hub_download(d.hub_repo, d.hub_file, revision=d.hub_revision, local_dir=staging, endpoint=endpoint)
    except Exception as error:  # huggingface_hub's offline, HTTP and network errors alike: one line
        if staging.is_dir() and not any(staging.rglob("*.incomplete")):
            shutil.rmtree(staging, ignore_errors=True)  # nothing worth resuming
        hint = " (HF_HUB_OFFLINE is set: unset it while fetching)" if os.environ.get("HF_HUB_OFFLINE") else ""
        raise FetchError(f"{p.key}: huggingface_hub could not fetch {d.hub_repo}/{d.hub_file}: "
                         f"{first_line(error)}{hint}") from None
    check_and_place(p, Path(path))
    shutil.rmtree(staging, ignore_errors=True)
    return "downloaded"


def drive_fetch(p: Plan, spec: Expected, url: str | None = None) -> str:
    """gdown (it handles Drive's confirmation page and resumes its own ``.part``), then checked.
    ``url``: a plain link for gdown instead of the Drive id (tests use a local server)."""
    import gdown

    staged = p.target.with_name(p.target.name + ".drive")
    source = {"url": url} if url else {"id": spec.download.drive_id}
    try:
        out = gdown.download(output=str(staged), quiet=False, resume=True, retries=2, **source)
    except Exception as error:  # gdown's retrieval, HTTP and network errors alike: one line
        raise FetchError(f"{p.key}: gdown could not fetch Drive file {spec.download.drive_id}: "
                         f"{first_line(error)}") from None
    if not out or not staged.is_file():
        raise FetchError(f"{p.key}: gdown returned no file for Drive id {spec.download.drive_id}")
    check_and_place(p, staged)
    return "downloaded"


def complete(p: Plan) -> bool:
    """The target exists with the expected size (any size where none is published)."""
    return p.target.is_file() and (p.size_bytes is None or p.target.stat().st_size == p.size_bytes)


@dataclass
class Outcome:
    key: str
    target: str
    status: str  # "downloaded", "resumed", "present" or "failed"
    message: str = ""


def fetch(specs: Sequence[Expected], folder: str | os.PathLike, mirror: str | None = None,
          log: Callable[[str], None] = print, error_log: Callable[[str], None] | None = None) -> list[Outcome]:
    """Fetch each entry into ``folder``; a failure is logged as one ``error: ...`` line and the rest go on."""
    from tqdm.auto import tqdm

    folder = Path(folder).expanduser()
    outcomes = []
    for spec in specs:
        p = plan(spec, folder, mirror)
        if complete(p):
            log(f"{p.key}: present ({p.target}), skipped")
            outcomes.append(Outcome(p.key, str(p.target), "present"))
            continue
        if p.target.exists():
            message = (f"{p.key}: {p.target} exists with {p.target.stat().st_size} bytes, not the {p.size_bytes} "
                       "published; move it away to fetch it again")
            (error_log or log)(f"error: {message}")
            outcomes.append(Outcome(p.key, str(p.target), "failed", message))
            continue
        size = f"{p.size_bytes:,} bytes" if p.size_bytes is not None else "size not published"
        log(f"{p.key}: fetching {p.url} ({size}, {p.route}) -> {p.target}")
        p.target.parent.mkdir(parents=True, exist_ok=True)
        try:
            if p.route == "hub":
                status = hub_fetch(p, spec)
            elif p.route == "drive":
                status = drive_fetch(p, spec)
            else:
                with tqdm(total=p.size_bytes, unit="B", unit_scale=True, desc=p.key, disable=None, leave=False) as bar:
                    def progress(done, total, bar=bar):
                        bar.total = total
                        bar.update(done - bar.n)
                    status = http_fetch(p, progress)
        except FetchError as error:
            (error_log or log)(f"error: {error}")
            outcomes.append(Outcome(p.key, str(p.target), "failed", str(error)))
            continue
        checked = "size and sha256 checked" if p.sha256 else "size checked" if p.size_bytes else "complete"
        log(f"{p.key}: {status}, {p.target.stat().st_size:,} bytes, {checked}")
        outcomes.append(Outcome(p.key, str(p.target), status))
    return outcomes
