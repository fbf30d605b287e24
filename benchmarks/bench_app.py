"""App speed: time from "Run" to the anomaly map with the app's defaults, and to the first
streamed x_t frame, measured through the app's own API (gradio_client, localhost).

    OMP_NUM_THREADS=1 python benchmarks/bench_app.py [--model default] [--runs 3]

The model defaults to the built-in one (assets/default-model); with --model give another folder.
Defaults of the app: DDIM 50 steps, reverse guidance, strength 1e4, unet features, JBU,
superpixel segments, t-SNE view, Rerun off. The first run (warm-up: caches, t-SNE import) is
reported separately.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("GRADIO_ANALYTICS_ENABLED", "False")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULTS = dict(strength=4.0, steps=50, guidance="reverse", sampler="ddim", t_start=0, seed=0, features="unet",
                upsample="jbu", segments=True, record=False, eta=0.0, evaluate_at="mean", embedding="tsne",
                source="built-in default", model_path="", ddpm_dim=64, ddpm_mults="1,2,4,8", ddpm_objective="pred_v",
                ddpm_schedule="sigmoid", ddpm_timesteps=1000, ddpm_size="152x240")


def one_run(client, image, record=False):
    from gradio_client import handle_file

    values = dict(DEFAULTS, record=record)
    started = time.perf_counter()
    job = client.submit(handle_file(str(image)), *values.values(), api_name="/detect")
    first = None
    while not job.done():
        outputs = job.outputs()
        if first is None and any(o[1] not in (None, {}) and "__type__" not in str(o[1])[:20] for o in outputs if o):
            first = time.perf_counter() - started
        time.sleep(0.05)
    result = job.result()
    total = time.perf_counter() - started
    if first is None:
        first = total
    assert Path(result[10]).is_file(), "no anomaly map"
    return first, total, result[0]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="default")
    parser.add_argument("--image", default=str(ROOT / "assets" / "examples" / "world-011-park.png"))
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--json", default=None, help="write the numbers here")
    args = parser.parse_args()

    import subprocess
    import urllib.request

    import torch
    from gradio_client import Client

    from anomsynth.ui.server import free_port

    # the server runs in its own process, as in real use (a client in the same process competes
    # for the GIL with the sampler's Python loop and slows it down)
    port = free_port()
    env = dict(os.environ, GRADIO_SERVER_PORT=str(port), ANOMSYNTH_MODEL=args.model)
    t0 = time.perf_counter()
    server = subprocess.Popen([sys.executable, str(ROOT / "app.py")], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}/"
    try:
        for _ in range(600):
            try:
                urllib.request.urlopen(url, timeout=1)
                break
            except OSError:
                if server.poll() is not None:
                    raise SystemExit("the app exited during start-up")
                time.sleep(0.1)
        start_s = time.perf_counter() - t0
        client = Client(url, verbose=False)
        warm_first, warm_total, _ = one_run(client, args.image)
        firsts, totals, status = [], [], ""
        for _ in range(args.runs):
            first, total, status = one_run(client, args.image)
            firsts.append(first)
            totals.append(total)
        rec_first, rec_total, _ = one_run(client, args.image, record=True)
    finally:
        server.terminate()
        server.wait(10)
    report = {
        "model": args.model, "image": Path(args.image).name, "device": "cuda" if torch.cuda.is_available() else "cpu",
        "omp_num_threads": os.environ.get("OMP_NUM_THREADS"), "cpus": os.cpu_count(), "app_start_s": round(start_s, 2),
        "warmup": {"first_frame_s": round(warm_first, 2), "anomaly_map_s": round(warm_total, 2)},
        "first_frame_s": round(statistics.median(firsts), 2), "anomaly_map_s": round(statistics.median(totals), 2),
        "runs": args.runs, "all_anomaly_map_s": [round(t, 2) for t in totals],
        "with_rerun": {"first_frame_s": round(rec_first, 2), "anomaly_map_s": round(rec_total, 2)},
        "last_status": status,
    }
    print(json.dumps(report, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
