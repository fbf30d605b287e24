"""The paper's configuration in the app: offered beside the built-in model when the real weights are
on the server (:func:`anomsynth.weights.find_weights`: ``$ANOMSYNTH_WEIGHTS`` and the caches).

The paper's configuration is the authors' diffusion model (``authors-rugd:PATH``, else
``authors-rellis:PATH``), reverse timestep matching as the authors' code computes it
(``reverse-approx``: the gradient taken with respect to mu0, their ``l2_p`` sampler), MaskCLIP
features (open_clip ViT-B/16) and SAM segments, with FeatUp's JBU where its file is there (else
bilinear, the row "Ours w/o FeatUp"). The edit settings are the cheap CPU ones
(:data:`PAPER_EDIT`); the page's edit controls are set to them and stay editable, the analysis is
the paper's whatever the analysis controls say.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from pathlib import Path

from anomsynth.analysis.analyze import Analyzer
from anomsynth.analysis.segments import SamSettings
from anomsynth.pipeline import DetectorConfig
from anomsynth.weights import ENV, WeightsInventory, find_weights

BUILTIN = "built-in model (64x80 world)"
# page values (strength as log10) of the cheap CPU edit: one sample, 4 DDIM steps from t = 600
PAPER_EDIT = {"guidance": "reverse-approx", "strength": 4.0, "sampler": "ddim", "steps": 4, "t_start": 600,
              "samples": 1, "eta": 0.0, "evaluate_at": "x_t"}
SAM_POINTS = 8  # SAM prompts per side (64 prompts; the project's default 16, SAM's own 32): affordable on a CPU
COST = ("on a 2-core CPU one map costs about 7 CPU s per DDIM step of the authors' Unet at 176x216, 2 CPU s of "
        "MaskCLIP per image, and SAM's automatic masks (135 CPU s with ViT-B at 16 points per side, 200 s with "
        "ViT-H; here 8 points per side)")


@dataclass(frozen=True)
class PaperMode:
    """What the page offers: ``ready`` with the model spec and the analysis fields, else ``missing``
    (the files still needed, by their names in the weights folder; no server paths)."""

    ready: bool
    model_spec: str | None = None
    analysis: dict = dataclasses.field(default_factory=dict)
    missing: tuple[str, ...] = ()
    folder: str | None = None

    @property
    def label(self) -> str:
        model = "authors' RELLIS-3D model" if (self.model_spec or "").startswith("authors-rellis") \
            else "authors' RUGD model"
        sam = "ViT-" + str(self.analysis.get("sam_kind", "vit_h")).split("_")[-1].upper()
        return f"the paper's ({model}, reverse matching, MaskCLIP + SAM {sam})"

    @property
    def note(self) -> str:
        """One line for the page."""
        if self.ready:
            jbu = "FeatUp's JBU" if self.analysis.get("upsample") == "jbu" else "bilinear upsampling (no FeatUp file)"
            return (f"The paper's configuration: {PAPER_EDIT['guidance']}, {PAPER_EDIT['steps']} DDIM steps from "
                    f"t = {PAPER_EDIT['t_start']}, one sample, MaskCLIP with {jbu}, SAM segments; {COST}.")
        return (f"The paper's configuration is off: the server's weights folder (${ENV}) lacks "
                f"{', '.join(self.missing)} (see docs/paper-configuration.md).")


def paper_mode(inventory: WeightsInventory | None = None) -> PaperMode:
    """The paper's configuration with the weights found (``inventory`` default: :func:`find_weights`)."""
    inventory = find_weights() if inventory is None else inventory
    if inventory.paper_ready:
        return PaperMode(True, inventory.paper_model_spec, inventory.paper_analysis(), folder=inventory.folder)
    missing = []
    if inventory.paper_model_spec is None:
        missing.append("authors-rugd/model-10.pt")
    if not inventory.get("clip").ok:
        missing.append("open_clip_model.safetensors")
    if inventory.first_ok("sam-vit-h", "sam-vit-l", "sam-vit-b") is None:
        missing.append("sam_vit_h_4b8939.pth (or sam_vit_b_01ec64.pth)")
    return PaperMode(False, missing=tuple(missing), folder=inventory.folder)


def paper_values(values: dict) -> dict:
    """The page's values with the paper's cheap edit settings."""
    return dict(values, **PAPER_EDIT)


def paper_config(config: DetectorConfig, mode: PaperMode) -> DetectorConfig:
    """``config`` (from the page's values) with the paper's model and analysis."""
    fields = {k: v for k, v in mode.analysis.items() if v is not None}
    analysis = dataclasses.replace(config.analysis, **fields, sam_settings=SamSettings(points_per_side=SAM_POINTS))
    return dataclasses.replace(config, model=mode.model_spec, analysis=analysis)


def shown_path(path: str, folder: str | None) -> str:
    """A server path as the page may show it: relative to the weights folder (``WEIGHTS/...``), else its name."""
    if folder:
        try:
            return "WEIGHTS/" + Path(path).resolve().relative_to(Path(folder).expanduser().resolve()).as_posix()
        except ValueError:
            pass
    return Path(path).name


def paper_cli_args(mode: PaperMode) -> list[str]:
    """The command-line arguments of the paper's model and analysis (paths shown as :func:`shown_path`)."""
    kind, path = mode.model_spec.split(":", 1)
    a = mode.analysis
    args = ["--model", f"{kind}:{shown_path(path, mode.folder)}", "--weights", shown_path(a["weights"], mode.folder),
            "--sam-checkpoint", shown_path(a["sam_checkpoint"], mode.folder), "--sam-kind", a["sam_kind"],
            "--sam-points", str(SAM_POINTS)]
    if a.get("jbu_checkpoint"):
        args += ["--jbu-checkpoint", shown_path(a["jbu_checkpoint"], mode.folder)]
    return args


class PaperNetworks:
    """MaskCLIP, SAM and FeatUp's JBU loaded once per server (seconds to build each, hundreds of MB)
    and shared by the runs: none of them keeps state between calls (no hooks; SAM's mask generator
    makes its own predictor per image)."""

    def __init__(self):
        self._lock = threading.Lock()
        self._nets: dict | None = None
        self.loads = 0  # how many times they were built (tests check the cache)

    def analyzer(self, config: DetectorConfig) -> Analyzer:
        """An :class:`Analyzer` of ``config.analysis`` with the shared networks."""
        with self._lock:
            if self._nets is None:
                probe = Analyzer(config.analysis)
                self._nets = {"extractor": probe.extractor, "sam": probe.sam, "jbu": probe.jbu}
                self.loads += 1
        return Analyzer(config.analysis, **self._nets)
