"""The server's background work (the examples' perfect edits) waits for visitors' runs: a job
starts only while no foreground lease of a model is out, the start-up warm-up only once none has
been out for a quiet period."""

import threading
import time
from pathlib import Path

import numpy as np

from anomsynth.ui.controls import default_values
from anomsynth.ui.examples import load_examples
from anomsynth.ui.followups import PerfectEdits
from anomsynth.ui.model_pool import ModelChoice, ModelPool

ROOT = Path(__file__).resolve().parents[1]


def test_wait_until_idle_counts_foreground_leases_only(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    assert pool.wait_until_idle(timeout=0)
    with pool.lease(ModelChoice()), pool.lease(ModelChoice()):
        assert not pool.wait_until_idle(timeout=0.05)
    assert pool.wait_until_idle(timeout=0)
    with pool.lease(ModelChoice(), background=True):
        assert pool.wait_until_idle(timeout=0)
    released = []
    with pool.lease(ModelChoice()):
        waiter = threading.Thread(target=lambda: released.append(pool.wait_until_idle(timeout=30)))
        waiter.start()
        time.sleep(0.1)
        assert waiter.is_alive()  # still waiting while the lease is out
    waiter.join(timeout=30)
    assert released == [True]
    assert not pool.wait_until_idle(timeout=0.05, quiet_s=30)  # a lease came back just now
    started = time.perf_counter()
    assert pool.wait_until_idle(timeout=30, quiet_s=0.2) and time.perf_counter() - started < 5


def test_a_perfect_edit_starts_only_after_the_run_that_holds_a_model(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    example = load_examples(ROOT / "assets" / "examples")[0]
    perfect = PerfectEdits(pool, "cpu", [example])
    settings = dict(default_values(), segments=False)
    with pool.lease(ModelChoice()):  # a visitor's run
        future = perfect.get(example.key, ModelChoice(), settings)
        time.sleep(0.3)
        assert not future.running() and not future.done()
    twin, maps = future.result(timeout=120)
    assert twin.shape == (3, 256, 320) and maps.anomaly.shape == (256, 320) and np.isfinite(maps.anomaly).all()


def test_the_warm_up_waits_for_a_quiet_server_a_request_does_not(tiny_model_dir):
    pool = ModelPool(tiny_model_dir)
    first, second = load_examples(ROOT / "assets" / "examples")[:2]
    perfect = PerfectEdits(pool, "cpu", [first, second], quiet_s=60)
    settings = dict(default_values(), segments=False)
    perfect.warm(settings)  # the pool was created just now: not yet quiet for 60 s
    time.sleep(1.5)
    warming = perfect.get(second.key, ModelChoice(), settings, warming=True)
    assert not warming.running() and not warming.done()
    asked = perfect.get(first.key, ModelChoice(), settings)  # a visitor's example: no quiet period
    twin, maps = asked.result(timeout=120)
    assert maps.anomaly.shape == twin.shape[-2:]
    assert not warming.done()  # still waiting for the quiet period
