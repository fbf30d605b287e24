"""App speed: time from "Run" to the anomaly map with the app's defaults, against the library.

    OMP_NUM_THREADS=1 python benchmarks/bench_app.py [--model default] [--runs 3]

The app runs in its own process (as in real use) and is driven through its API (gradio_client,
localhost); "click-to-map" is the time from the request to the update that carries the anomaly
map, plus fetching that map's image as a browser does (the client downloads no other file: a page
fetches each streamed frame while the sampler runs, not in the way of the map). "library" is
``Detector.detect`` with the same settings in this process, the map only (the app
draws the t-SNE feature view after the map, so the library run skips it too). Runs alternate
between the two so that the load of a shared machine hits both alike; medians are reported. The
first run of each (warm-up: caches, imports) is not counted. The last line is
``click-to-map A s, library B s, overhead C %``, then (Linux) the same in CPU seconds: the app
server's process from the request to the map (every thread: the run, the streamed frames, the
encoding, any background work) against the library's ``Detector.detect`` in this process. On a
shared machine the wall-clock ratio follows the others' load; the CPU ratio does not.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
import urllib.request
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


def app_run(client, image, server_pid: int | None = None) -> tuple[float, float, float, float | None]:
    """``(first frame s, click-to-map s, all outputs s, the server's CPU s to the map)`` of one
    request with the app's defaults."""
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
    return first or total, to_map or total, total, cpu_to_map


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
        library, library_cpu, firsts, maps, totals, app_cpu = [], [], [], [], [], []
        for _ in range(args.runs):
            wall, cpu = library_run(detector, image)
            library.append(wall)
            library_cpu.append(cpu)
            first, to_map, total, server_cpu = app_run(client, args.image, server.pid)
            firsts.append(first)
            maps.append(to_map)
            totals.append(total)
            app_cpu.append(server_cpu)
    finally:
        server.terminate()
        server.wait(10)
    a, b = statistics.median(maps), statistics.median(library)
    report = {"model": args.model, "image": Path(args.image).name, "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
              "cpus": os.cpu_count(), "load_average": os.getloadavg(), "app_start_s": round(start_s, 2),
              "first_frame_s": round(statistics.median(firsts), 2), "click_to_map_s": [round(t, 2) for t in maps],
              "all_outputs_s": [round(t, 2) for t in totals], "library_s": [round(t, 2) for t in library],
              "app_cpu_to_map_s": [None if t is None else round(t, 2) for t in app_cpu],
              "library_cpu_s": [round(t, 2) for t in library_cpu]}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    print(f"click-to-map {a:.2f} s, library {b:.2f} s, overhead {100 * (a - b) / b:.1f} %")
    if None not in app_cpu:
        a, b = statistics.median(app_cpu), statistics.median(library_cpu)
        print(f"CPU to the map: app server {a:.2f} s, library {b:.2f} s, overhead {100 * (a - b) / b:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
