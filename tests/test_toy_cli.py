"""``python -m anomsynth toy2d``: the mixture as JSON in, the exact target and each mode's summary out."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from anomsynth.cli import main
from anomsynth.diffusion.mixture2d import GaussianMixture

MIXTURE = [{"weight": 3, "mean": [-1, 0], "cov": [[0.05, 0.01], [0.01, 0.04]]},
           {"weight": 1, "mean": [1, 0.5], "cov": [[0.08, 0], [0, 0.03]]}]


def test_toy2d_writes_the_target_and_each_modes_summary(tmp_path):
    path = tmp_path / "mix.json"
    path.write_text(json.dumps(MIXTURE))
    out = tmp_path / "out" / "toy2d.json"
    assert main(["toy2d", "--mixture", f"@{path}", "--input", "0.6,0.3", "--lam", "3", "--samples", "300",
                 "--steps", "20", "--modes", "ideal,reverse,none", "--seed", "4", "-o", str(out)]) == 0
    report = json.loads(out.read_text())
    expected = GaussianMixture.from_components(MIXTURE).guided([0.6, 0.3], 3.0)
    target = report["target"]["components"]
    assert [c["weight"] for c in target] == pytest.approx(expected.weights.tolist())
    assert torch.allclose(torch.tensor([c["mean"] for c in target], dtype=torch.float64), expected.means)
    assert torch.allclose(torch.tensor([c["cov"] for c in target], dtype=torch.float64), expected.covs)
    assert report["lam"] == 3.0 and report["input"] == [0.6, 0.3] and report["steps"] == 20 and report["seed"] == 4
    assert set(report["modes"]) == {"ideal", "reverse", "none"}
    for stats in report["modes"].values():
        assert stats["diverged"] is None
        assert len(stats["mean"]) == 2 and len(stats["cov"]) == 2 and len(stats["component_mass"]) == 2
        assert sum(stats["component_mass"]) == pytest.approx(1.0)
        assert stats["distance"] > 0 and stats["distance_ci95"] > 0
        assert 0 <= stats["outside_target"] <= 1 and stats["outside_target_ci95"] >= 0
    # unguided samples keep the prior's weights (3:1), not the target's
    assert report["modes"]["none"]["component_mass"][0] > 0.6
    assert report["modes"]["ideal"]["distance"] < report["modes"]["none"]["distance"]


def test_toy2d_prints_json_for_a_preset_and_records_the_paths(tmp_path, capsys):
    rrd = tmp_path / "paths.rrd"
    assert main(["toy2d", "--mixture", "y off the data", "--samples", "100", "--steps", "10", "--modes", "ideal",
                 "--rerun", str(rrd), "--paths", "20"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["input"] == [0.0, 1.5] and report["lam"] == 2.0  # the preset's
    assert rrd.stat().st_size > 1000


@pytest.mark.parametrize("argv,message", [
    (["--mixture", "[{\"weight\": 1}]"], "needs the keys weight, mean and cov"),
    (["--mixture", "not json"], "neither a preset nor valid JSON"),
    (["--input", "1"], "needs 2 finite numbers"),
    (["--lam", "-1"], "lam must be"),
    (["--modes", "sideways"], "unknown guidance modes"),
])
def test_toy2d_bad_input_is_one_line(argv, message, capsys):
    assert main(["toy2d", "--samples", "50", "--steps", "5", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1


def test_toy2d_as_a_module_exits_2_with_one_line():
    run = subprocess.run([sys.executable, "-m", "anomsynth", "toy2d", "--mixture", "[]"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.startswith("error: the mixture must be a non-empty list") and run.stderr.count("\n") == 1
