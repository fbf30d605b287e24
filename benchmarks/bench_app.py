"""App speed: time from "Run" to the anomaly map with the app's defaults, against the library.

    OMP_NUM_THREADS=1 python benchmarks/bench_app.py [--model default] [--runs 3]

The app runs in its own process (as in real use) and is driven through its API (gradio_client,
localhost); "click-to-map" is the time from the request to the update that carries the anomaly
map, plus fetching that map's image as a browser does (the client downloads no other file: a page
fetches each streamed frame while the sampler runs, not in the way of the map). "library" is
``Detector.detect`` with the same settings in this process, the map only (the app draws the
t-SNE feature view after the map, so the library run skips it too). Runs alternate between the
two; the first of each (warm-up: caches, imports) is not counted. Each pair starts once the
server is quiet (its CPU time still for a second): what the app computes between runs in the
background (the bundled examples' perfect edits, after start-up and after a run of an example)
is not a run's cost; its CPU seconds are reported on their own (``server_background_cpu_s``).

Three figures, in three lines:

- ``click-to-map A s, library B s, overhead C %``: C is the median of the paired ratios (each app
  run against the library run just before it, so that both meet the same load), with its
  distribution-free 95 % interval from 6 runs on; the ratio of the medians beside it.
- ``within each app run``: click-to-map against the ``Detector.detect`` inside that same run (its
  own timings, read from the run's zip): the page's own share, from one run, which a machine
  whose speed drifts between runs does not move.
- (Linux) ``CPU to the map``: the app server's process (every thread: the run, the streamed
  frames, the encoding) against the library's ``Detector.detect`` in this process.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import statistics
import subprocess
import sys
import time
import urllib.request
import zipfile
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))



def process_cpu(pid: int) -> float | None:
    """CPU seconds (user + system, every thread) the process ``pid`` has used; None off Linux."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def median_interval(values: list[float], confidence: float = 0.95) -> tuple[float, float] | None:
    """A distribution-free interval for the median: the order statistics (k-th smallest, k-th
    largest) with the largest k whose binomial coverage is still >= ``confidence``; None when
    even the smallest and the largest cover less (fewer than 6 values at 95 %)."""
    n, ordered = len(values), sorted(values)
    best = None
    for k in range(1, n // 2 + 1):
        coverage = 1 - 2 * sum(math.comb(n, i) for i in range(k)) / 2 ** n
        if coverage < confidence:
            break
        best = (ordered[k - 1], ordered[n - k])
    return best


def wait_until_quiet(pid: int | None, still_s: float = 1.0, timeout_s: float = 300.0) -> float:
    """Wait until the process ``pid`` has used under 0.05 CPU s in ``still_s`` seconds (its
    background work done); the CPU seconds it used meanwhile (0 off Linux)."""
    if pid is None or process_cpu(pid) is None:
        return 0.0
    start = last = process_cpu(pid)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(still_s)
        now = process_cpu(pid)
        if now - last < 0.05:
            break
        last = now
    return process_cpu(pid) - start


LIBRARY_TIMINGS = ("load_model", "edit", "analysis", "domain")  # Detector.detect's own work, as it records it


def app_run(client, image, server_pid: int | None = None) -> dict:
    """One request with the app's defaults: ``first_frame`` (s), ``to_map`` (click-to-map s),
    ``total`` (all outputs s), ``cpu_to_map`` (the server's CPU s to the map, None off Linux) and
    ``detect`` (s of ``Detector.detect`` inside the run, from the timings in the run's zip)."""
    from gradio_client import handle_file

    import app
    from anomsynth.ui.controls import default_values
    from anomsynth.ui.model_pool import model_defaults

    values = dict(default_values(), compare=[], record=False, image=handle_file(str(image)), **model_defaults())
    anomaly = app.API_OUTPUT_NAMES.index("anomaly")
    x_t = app.API_OUTPUT_NAMES.index("x_t")
    cpu_start = process_cpu(server_pid) if server_pid else None
    started = time.perf_counter()
    job = client.submit(*[values[name] for name in app.INPUT_NAMES], api_name="/detect")
    first = to_map = cpu_to_map = None
    while not job.done():
        for outputs in job.outputs():
            if first is None and outputs[x_t] not in (None, {}):
                first = time.perf_counter() - started
            if to_map is None and _picture_url(outputs[anomaly]):
                fetch(_picture_url(outputs[anomaly]))  # what a browser does on the update: fetch the one image
                to_map = time.perf_counter() - started
                if cpu_start is not None:
                    cpu_to_map = process_cpu(server_pid) - cpu_start
        time.sleep(0.02)
    result = job.result()
    total = time.perf_counter() - started
    if not _picture_url(result[anomaly]):
        raise SystemExit(f"no anomaly map; status: {result[0]}")
    with zipfile.ZipFile(io.BytesIO(fetch(_picture_url(result[app.API_OUTPUT_NAMES.index("download")])))) as archive:
        timings = json.loads(archive.read("settings.json"))["timings_s"]
    return {"first_frame": first or total, "to_map": to_map or total, "total": total, "cpu_to_map": cpu_to_map,
            "detect": sum(float(timings.get(name, 0.0)) for name in LIBRARY_TIMINGS)}


def _picture_url(value) -> str | None:
    """The URL of an image output (the client is told not to download files: a browser fetches
    only what it shows, when it shows it)."""
    return value.get("url") if isinstance(value, dict) else None


def fetch(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=30) as response:
        return response.read()


def library_run(detector, image) -> tuple[float, float]:
    """``(wall s, CPU s of this process)`` of one ``Detector.detect``."""
    started, cpu = time.perf_counter(), time.process_time()
    detector.detect(image)
    return time.perf_counter() - started, time.process_time() - cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--image", default=str(ROOT / "assets" / "examples" / "world-011-park.png"))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--json", default=None, help="write the numbers here")
    args = parser.parse_args()

    from gradio_client import Client

    from anomsynth.imageio import load_image
    from anomsynth.pipeline import Detector
    from anomsynth.ui.controls import default_values, detector_config
    from anomsynth.ui.server import free_port

    config = detector_config(default_values(), model=args.model)
    config.analysis.embedding = "none"
    detector = Detector(config)
    image = load_image(args.image)

    port = free_port()
    env = dict(os.environ, GRADIO_SERVER_PORT=str(port), ANOMSYNTH_MODEL=args.model)
    t0 = time.perf_counter()
    server = subprocess.Popen([sys.executable, str(ROOT / "app.py")], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    try:
        for _ in range(900):
            try:
                urllib.request.urlopen(url, timeout=1)
                break
            except OSError:
                if server.poll() is not None:
                    raise SystemExit("the app exited during start-up") from None
                time.sleep(0.1)
        start_s = time.perf_counter() - t0
        client = Client(url, verbose=False, download_files=False)
        library_run(detector, image)  # warm-up
        app_run(client, args.image)
        library, library_cpu, firsts, maps, totals, app_cpu, background, inside = [], [], [], [], [], [], [], []
        for _ in range(args.runs):
            background.append(wait_until_quiet(server.pid))
            wall, cpu = library_run(detector, image)
            library.append(wall)
            library_cpu.append(cpu)
            run = app_run(client, args.image, server.pid)
            firsts.append(run["first_frame"])
            maps.append(run["to_map"])
            totals.append(run["total"])
            app_cpu.append(run["cpu_to_map"])
            inside.append(run["detect"])
    finally:
        server.terminate()
        server.wait(10)
    a, b = statistics.median(maps), statistics.median(library)
    ratios = [app / lib for app, lib in zip(maps, library)]
    paired, interval = statistics.median(ratios), median_interval(ratios)
    report = {"model": args.model, "image": Path(args.image).name, "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
              "cpus": os.cpu_count(), "load_average": os.getloadavg(), "app_start_s": round(start_s, 2),
              "first_frame_s": round(statistics.median(firsts), 2), "click_to_map_s": [round(t, 2) for t in maps],
              "all_outputs_s": [round(t, 2) for t in totals], "library_s": [round(t, 2) for t in library],
              "app_cpu_to_map_s": [None if t is None else round(t, 2) for t in app_cpu],
              "library_cpu_s": [round(t, 2) for t in library_cpu],
              "server_background_cpu_s": [round(t, 2) for t in background],
              "detect_in_app_s": [round(t, 2) for t in inside],
              "app_own_pct": [round(100 * (m / d - 1), 1) for m, d in zip(maps, inside)],
              "paired_overhead_pct": [round(100 * (app / lib - 1), 1) for app, lib in zip(maps, library)]}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    spread = ("95 % interval of the median {:.1f} to {:.1f} %".format(*(100 * (r - 1) for r in interval))
              if interval else "too few runs for a 95 % interval: --runs 6 or more")
    print(f"click-to-map {a:.2f} s, library {b:.2f} s, overhead {100 * (paired - 1):.1f} % "
          f"(median of the paired runs, {spread}; ratio of the medians {100 * (a - b) / b:.1f} %)")
    own = statistics.median(m / d for m, d in zip(maps, inside))
    print(f"within each app run: click-to-map {a:.2f} s, its Detector.detect "
          f"{statistics.median(inside):.2f} s, the page's own time {100 * (own - 1):.1f} % of it (median)")
    if None not in app_cpu:
        a, b = statistics.median(app_cpu), statistics.median(library_cpu)
        paired = statistics.median(app / lib for app, lib in zip(app_cpu, library_cpu))
        print(f"CPU to the map: app server {a:.2f} s, library {b:.2f} s, overhead {100 * (paired - 1):.1f} % "
              f"(ratio of the medians {100 * (a - b) / b:.1f} %); the server's background work between "
              f"runs {sum(background):.2f} CPU s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
