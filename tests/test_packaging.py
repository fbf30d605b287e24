"""The package's metadata: one version string, read by the build from the package."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_version_is_stated_once_in_the_package_and_the_build_reads_it():
    from setuptools.config.pyprojecttoml import read_configuration

    import anomsynth

    config = read_configuration(ROOT / "pyproject.toml", expand=False)
    assert "version" in config["project"]["dynamic"]
    assert config["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "anomsynth.__version__"}
    assert read_configuration(ROOT / "pyproject.toml")["project"]["version"] == anomsynth.__version__
    assert anomsynth.__version__.count(".") == 2 and all(p.isdigit() for p in anomsynth.__version__.split("."))
