"""experiments/domain_calibration.py end to end on a toy scale: a tiny model, three small world
roots, a few photos; the calibration it writes loads through the same code a user runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from anomsynth.cli import main
from anomsynth.diffusion.loaders import load_model
from anomsynth.domain import check_domain, load_domain_calibration
from anomsynth.domain_net import DETAIL_NAME, DETAIL_STRIDES, NET_NAME, DomainNets

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_a_toy_calibration_writes_a_check_that_loads(tiny_model_dir, tmp_path):
    for name, seed in (("tune", 1), ("calibrate", 2), ("test", 3)):
        main(["world", str(tmp_path / name), "--n-train", "1", "--n-val", "3", "--n-test", "3", "--seed", str(seed),
              "--size", "32x40"])
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):  # stand-in "photos": coloured noise at two sizes
        Image.fromarray(rng.integers(0, 256, (60 + 20 * k, 90, 3), dtype=np.uint8)).save(photos / f"noise{k}.png")
    out = tmp_path / "calibration"  # made by the script
    command = [sys.executable, str(ROOT / "experiments" / "domain_calibration.py"), "--model", str(tiny_model_dir),
               "--tune", str(tmp_path / "tune"), "--calibrate", str(tmp_path / "calibrate"),
               "--test", str(tmp_path / "test"), "--test-photos", str(photos), "--validation-photos", str(photos),
               "--backgrounds", str(tmp_path / "none"), "--wallpapers", str(tmp_path / "none"),
               "--variants", "2", "--net-variants", "2", "--net-faded", "1", "--net-epochs", "1", "--nets", "2",
               "--detail-variants", "2", "--detail-faded", "1", "--detail-crops", "4", "--detail-epochs", "1",
               "--out", str(out / "domain.json"), "--report", str(tmp_path / "report.json")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    calibration = load_domain_calibration(out)
    assert (out / NET_NAME).is_file() and isinstance(calibration.net, DomainNets) and len(calibration.net.members) == 2
    assert calibration.image_size == (16, 20) and np.isfinite(calibration.threshold)
    assert calibration.feature_weight > 0 and calibration.net_weight > 0 and calibration.detail_weight > 0
    assert (out / DETAIL_NAME).is_file() and calibration.detail.strides == DETAIL_STRIDES
    assert "experiments/domain_calibration.py" in calibration.info["made_by"]
    figures = json.loads((tmp_path / "report.json").read_text())
    assert figures["test"]["photos out"]["n"] == 4 and figures["calibrate"]["photos out"]["n"] == 4
    assert figures["photos"]["test"] == ["noise0", "noise1"]
    assert set(figures["calibrate by the nets' share"]) == {"0.0", "0.3", "0.5", "0.7", "1.0"}
    assert set(figures["calibrate by the detail share"]) == {"0.0", "0.3", "0.5", "0.7", "1.0"}
    # experiments/domain_compare.py rebuilds the same test part and scores it alike
    compare = [sys.executable, str(ROOT / "experiments" / "domain_compare.py"), "--model", str(tiny_model_dir),
               "--test", str(tmp_path / "test"), "--test-photos", str(photos), "--variants", "2",
               "--calibration", str(out), "--report", str(tmp_path / "compare.json")]
    done = subprocess.run(compare, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    again = json.loads((tmp_path / "compare.json").read_text())[str(out)]
    rates = [k for k, v in figures["test"].items() if isinstance(v, dict) and "rate" in v]
    assert len(rates) >= 4 and "world scenes flagged (large anomalies aside)" in rates
    assert {k: again[k] for k in rates} == {k: figures["test"][k] for k in rates}
    assert again["threshold"] == calibration.threshold
    report = check_domain(torch.rand(3, 48, 60), load_model(str(tiny_model_dir)), calibration)
    # the report's log-odds are rounded to 4 places, the toy's weights are large
    assert report.score == pytest.approx(calibration.score(report.features_logit, report.net_logit,
                                                           report.detail_logit), rel=1e-2)
    assert report.in_domain == (report.score <= calibration.threshold and report.gray <= calibration.gray_limit)
