"""App soak: many runs from several clients; does the server's memory stay flat, is the perfect edit fast?

    OMP_NUM_THREADS=1 python benchmarks/bench_app_soak.py [--runs 50] [--clients 10] [--model default]

The app runs in its own process (``python app.py``, as in real use, one thread per operation
with ``OMP_NUM_THREADS=1``) and ``--clients`` gradio_client clients (one session each) share
``--runs`` runs of the bundled examples with the page's defaults. After each run its client
downloads the zip (twice, at once: the stress that once cut a response short) and presses
*Compare with a perfect edit*, timed from the request to the picture. The server's resident set
size (``/proc``) is read when it is ready, after the warm-up (each client's first run: models,
caches, imports; the server computes the examples' perfect edits in the background meanwhile) and
at the end; growth is end against warm-up. ``--samples`` / ``--steps`` lighten each run on a busy
machine (default: the page's). The last line is
``runs N, rss start A MB, end B MB, growth C %, perfect-edit P s`` (P: the slowest perfect edit
after the warm-up; the warm-up's are in the JSON above it).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))



def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def start_server(model: str) -> tuple[subprocess.Popen, str]:
    from anomsynth.ui.server import free_port

    port = free_port()
    env = dict(os.environ, GRADIO_SERVER_PORT=str(port), ANOMSYNTH_MODEL=model)
    server = subprocess.Popen([sys.executable, str(ROOT / "app.py")], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=open(ROOT / "test-artifacts" / "soak-server.log", "w"))
    url = f"http://127.0.0.1:{port}/"
    for _ in range(1800):
        try:
            urllib.request.urlopen(url, timeout=1)
            return server, url
        except OSError:
            if server.poll() is not None:
                raise SystemExit("the app exited during start-up (test-artifacts/soak-server.log)") from None
            time.sleep(0.1)
    raise SystemExit("the app did not start in 3 minutes")


def fetch(url: str) -> int:
    """GET ``url`` in full; its length (a response cut short raises)."""
    with urllib.request.urlopen(url, timeout=120) as response:
        body = response.read()
        declared = response.headers.get("Content-Length")
        if declared is not None and int(declared) != len(body):
            raise RuntimeError(f"{url}: {len(body)} bytes of {declared}")
        return len(body)


class Soak:
    def __init__(self, url: str, examples: list[Path], overrides: dict):
        self.url, self.examples, self.overrides = url, examples, overrides
        self.lock = threading.Lock()
        self.runs, self.perfect_s, self.run_s, self.errors = 0, [], [], []

    def one_run(self, client, k: int) -> None:
        from gradio_client import handle_file

        import app
        from anomsynth.ui.controls import default_values
        from anomsynth.ui.model_pool import model_defaults

        image = self.examples[k % len(self.examples)]
        values = dict(default_values(), compare=[], record=False, image=handle_file(str(image)), **model_defaults())
        values.update(self.overrides)
        started = time.perf_counter()
        out = dict(zip(app.API_OUTPUT_NAMES, client.predict(*[values[n] for n in app.INPUT_NAMES],
                                                            api_name="/detect")))
        run_s = time.perf_counter() - started
        if not str(out["status"]).startswith("**done**"):
            raise RuntimeError(f"run failed: {out['status']}")
        zip_url = out["download"].get("url") if isinstance(out["download"], dict) else None
        if zip_url:  # two downloads of the zip at once
            threads = [threading.Thread(target=self._download, args=(zip_url,)) for _ in range(2)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        started = time.perf_counter()
        picture, status = client.predict(api_name="/perfect_edit")
        if isinstance(picture, dict) and picture.get("url"):
            fetch(picture["url"])  # what the browser does: fetch the picture
        perfect_s = time.perf_counter() - started
        if "given the twin" not in str(status):
            raise RuntimeError(f"perfect edit failed: {status}")
        with self.lock:
            self.runs += 1
            self.run_s.append(run_s)
            self.perfect_s.append(perfect_s)
            print(f"run {self.runs}: {image.name} {run_s:.1f} s, perfect edit {perfect_s:.2f} s", flush=True)

    def _download(self, url: str) -> None:
        try:
            fetch(url)
        except Exception as error:
            with self.lock:
                self.errors.append(f"zip download: {type(error).__name__}: {error}")

    def client_loop(self, runs: int, offset: int) -> None:
        from gradio_client import Client

        client = Client(self.url, verbose=False, download_files=False, httpx_kwargs={"timeout": 1800})
        for k in range(runs):
            try:
                self.one_run(client, offset + k)
            except Exception as error:
                with self.lock:
                    self.errors.append(f"{type(error).__name__}: {str(error)[:300]}")


def run_clients(soak: Soak, clients: int, runs_each: list[int]) -> None:
    threads = [threading.Thread(target=soak.client_loop, args=(runs_each[c], c)) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--samples", type=int, default=None, help="samples per run (default: the page's)")
    parser.add_argument("--steps", type=int, default=None, help="steps per sample (default: the page's)")
    parser.add_argument("--json", default=None, help="write the numbers here")
    args = parser.parse_args()
    (ROOT / "test-artifacts").mkdir(exist_ok=True)
    from anomsynth.ui.examples import load_examples

    examples = [e.image_path for e in load_examples(ROOT / "assets" / "examples") if e.twin_path is not None]
    t0 = time.perf_counter()
    server, url = start_server(args.model)
    try:
        ready_mb = rss_mb(server.pid)
        overrides = {k: v for k, v in (("samples", args.samples), ("steps", args.steps)) if v is not None}
        soak = Soak(url, examples, overrides)
        run_clients(soak, args.clients, [1] * args.clients)  # warm-up: each client's first run
        start_mb = rss_mb(server.pid)
        warm_up_perfect = list(soak.perfect_s)
        soak.perfect_s = []
        rest = args.runs - args.clients
        run_clients(soak, args.clients, [rest // args.clients + (c < rest % args.clients) for c in range(args.clients)])
        end_mb = rss_mb(server.pid)
    finally:
        server.terminate()
        server.wait(30)
    worst = max(soak.perfect_s, default=float("nan"))
    report = {"model": args.model, "clients": args.clients, "runs": soak.runs, "overrides": overrides,
              "errors": soak.errors, "perfect_edit_s_warm_up": [round(t, 2) for t in warm_up_perfect],
              "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count(),
              "load_average": os.getloadavg(), "wall_s": round(time.perf_counter() - t0, 1),
              "rss_ready_mb": round(ready_mb), "rss_start_mb": round(start_mb), "rss_end_mb": round(end_mb),
              "run_s_median": round(statistics.median(soak.run_s), 2) if soak.run_s else None,
              "perfect_edit_s_median": round(statistics.median(soak.perfect_s), 3) if soak.perfect_s else None,
              "perfect_edit_s_max": round(worst, 3)}
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    growth = 100 * (end_mb - start_mb) / start_mb
    print(f"runs {soak.runs}, rss start {start_mb:.0f} MB, end {end_mb:.0f} MB, growth {growth:.1f} %, "
          f"perfect-edit {worst:.2f} s")
    return 1 if soak.errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
