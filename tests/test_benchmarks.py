"""Every benchmark runs, at a toy size, and every experiment's entry point parses its options.

A benchmark nothing runs breaks silently (a renamed parameter, a moved module); these runs check
that each script gets to its last line, not its figures. Scripts that take ten CPU seconds or
more at their toy size (real architectures, full detections, the app in its own process) are
marked slow.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", GRADIO_ANALYTICS_ENABLED="False", TQDM_DISABLE="1")

# script -> (its arguments at a toy size, what its output must contain). Fast: a few CPU seconds.
FAST = {
    "bench_domain.py": (["--repeats", "1"], "| photo 1200x1804 | OUT |"),
    "bench_eval.py": (["--size", "32x40", "--maps", "100"], "bootstrap (1,000 resamples"),
    "bench_train.py": (["--tiny"], "| 1 | channels_last |"),
}
SLOW = {  # ten CPU seconds or more: real architectures (random weights), full detections, the app in its own process
    "bench_analysis.py": (["--tiny"], "| segments superpixel (SLIC, size-aware default) + disjoint |"),
    "bench_app.py": (["--runs", "1"], "overhead"),
    "bench_app_soak.py": (["--runs", "2", "--clients", "1", "--samples", "1", "--steps", "1"], "growth"),
    "bench_explore.py": (["--tiny"], "preview scoring vs exact on the final edit: correlation 1.000"),
    "bench_feature_stack.py": (["--parts", "maskclip", "--repeats", "1", "--threads", "1"], "maskclip"),
    "bench_guidance.py": (["--tiny"], "whole 3-step DDIM edit with reverse guidance at x_t"),
    "bench_paper_config.py": (["--tiny"], "summary: one map with the authors' Unet"),
    "bench_teaching.py": (["--repeats", "1"], ""),
}


def run_script(path: Path, args: list[str], timeout: float) -> str:
    done = subprocess.run([sys.executable, str(path), *args], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, f"{path.name} {' '.join(args)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    return done.stdout


def test_every_benchmark_script_has_a_toy_run():
    scripts = {p.name for p in (ROOT / "benchmarks").glob("*.py")}
    assert scripts == set(FAST) | set(SLOW), "benchmarks without a toy run here: " + ", ".join(
        sorted(scripts - set(FAST) - set(SLOW)))


@pytest.mark.parametrize("name", sorted(FAST))
def test_benchmark_runs_at_a_toy_size(name):
    args, expected = FAST[name]
    assert expected in run_script(ROOT / "benchmarks" / name, args, timeout=120)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW))
def test_slow_benchmark_runs_at_a_toy_size(name):
    args, expected = SLOW[name]
    assert expected in run_script(ROOT / "benchmarks" / name, args, timeout=900)


HELP_ALL = """
import runpy, sys
for path in sys.argv[1:]:
    sys.argv = [path, "--help"]
    try:
        runpy.run_path(path, run_name="__main__")
    except SystemExit as stop:
        if stop.code not in (0, None):
            raise SystemExit(f"{path} --help exited with {stop.code}")
    else:
        raise SystemExit(f"{path} --help did not stop at its options (no argparse?)")
    print(f"=== {path} ok", flush=True)
"""


def test_every_experiment_entry_point_parses_its_options():
    """``--help`` of each experiments/ script, all in one interpreter (imports paid once)."""
    scripts = sorted(str(p) for p in (ROOT / "experiments").glob("*.py"))
    assert len(scripts) >= 10
    done = subprocess.run([sys.executable, "-c", HELP_ALL, *scripts], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    for path in scripts:
        assert f"=== {path} ok" in done.stdout
    assert done.stdout.count("usage:") == len(scripts)
