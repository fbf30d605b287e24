"""Rerun recordings of guided reverse diffusion: one observer of the sampler's step records.

:class:`StepRecorder` writes one ``.rrd`` file per run through its *own*
``rerun.RecordingStream`` (never the global one), so concurrent runs (the app's users, parallel
CLI calls) never see each other's steps. Per step it logs, on the timelines ``step`` (0-based
count) and ``t`` (the paper's noise level 1..T):

* ``x_t`` and ``mu0`` (the predicted clean image mu0(x_t)) as RGB images,
* ``guidance``: the guidance gradient's per-pixel magnitude ``|g|`` (L2 over channels),
  colour-mapped (viridis, scaled to the step's maximum),
* ``guidance_norm`` (L2 norm of g, one scalar per sample), ``shift_scale`` (c in
  x_next = update + c * g) and ``timestep`` (t) as scalar series.

With a batch of B > 1 the entities get a ``sample_<k>/`` prefix; several runs in one recording
(``compare``: one per guidance mode) each get their own subtree with ``prefix="<mode>"``.
:meth:`StepRecorder.log_images` adds the inputs and edits, :meth:`StepRecorder.log_maps` the
analysis maps (anomaly, RGB difference, segments), logged as static entities. Images are logged
at the resolution they come in (the model's, for the sampler's tensors).

Every recording carries one blueprint (:func:`step_blueprint`, sent with the first step, when
the batch size is known, or at :meth:`StepRecorder.close`): input | x_t | mu0 | edited in a row, the
guidance magnitude image, |g| and
the timestep as time series, the maps; the time panel opens on the ``step`` timeline in
*following* mode, so a finished recording opens at its last step (Rerun 0.39's blueprint has no
field for a fixed time cursor; following the latest data is how it gets there).

Usage::

    with StepRecorder("run.rrd", application="anomsynth-edit") as recorder:
        edit_images(denoiser, images, config, callback=recorder.log_step)
        recorder.log_images(inputs=..., edited=...)
"""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import torch

from anomsynth.errors import AnomsynthError
from anomsynth.viz import heatmap, to_uint8


def _model_to_uint8(images: torch.Tensor) -> np.ndarray:
    """``(B, 3, H, W)`` in [-1, 1] -> ``(B, H, W, 3)`` uint8 (clipped)."""
    x = ((images.detach().float().cpu() + 1.0) / 2.0).clamp(0, 1)
    return (x.mul(255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy())


def _unit_to_uint8(images: torch.Tensor | np.ndarray) -> np.ndarray:
    """``(B, 3, H, W)`` / ``(3, H, W)`` tensor in [0, 1] -> ``(B, H, W, 3)`` uint8."""
    if isinstance(images, np.ndarray):
        images = torch.from_numpy(images)
    if images.ndim == 3:
        images = images[None]
    x = images.detach().float().cpu().clamp(0, 1)
    return x.mul(255).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()


class StepRecorder:
    """Record a guided sampling run to ``path`` (an ``.rrd`` file).

    ``application`` is Rerun's application id; ``recording_id`` defaults to a fresh UUID (read it
    back from :attr:`recording_id`). Call :meth:`close` (or use ``with``) to flush the file.
    """

    def __init__(self, path: str | Path, application: str = "anomsynth", recording_id: str | None = None,
                 prefixes: list[str] | None = None, batch: int = 1):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        if self.path.suffix != ".rrd":
            raise AnomsynthError(f"a Rerun recording file must end in .rrd, got {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.recording_id = recording_id or str(uuid.uuid4())
        self.application = application
        # make_default / make_thread_default False: this stream is only reachable through self.
        self.stream = rr.RecordingStream(application, recording_id=self.recording_id,
                                         make_default=False, make_thread_default=False)
        self.stream.save(str(self.path))
        self.steps_logged = 0
        self._closed = False
        self._layout = (list(prefixes or [""]), int(batch))
        self._layout_sent = False  # sent with the first step (its batch size decides) or at close

    def layout(self, prefixes: list[str], batch: int = 1) -> None:
        """Send the blueprint for runs under ``prefixes`` ("" = the root) with ``batch`` samples each."""
        self._layout = (list(prefixes), int(batch))
        self.stream.send_blueprint(step_blueprint(prefixes, batch))
        self._layout_sent = True

    # -- per step -------------------------------------------------------------------------------

    def _entity(self, name: str, k: int, batch: int, prefix: str = "") -> str:
        return _join(prefix, name if batch == 1 else f"sample_{k}/{name}")

    def log_step(self, record, prefix: str = "") -> None:
        """Log one :class:`~anomsynth.diffusion.sampler.StepRecord` (returns None: never stops the
        run) under ``prefix`` (e.g. the guidance mode; "" = the root)."""
        rr, rec = self._rr, self.stream
        rec.set_time("step", sequence=int(record.step))
        rec.set_time("t", sequence=int(record.t))
        x_t = record.x_t
        batch = x_t.shape[0]
        if not self._layout_sent:  # one row per sample of the batch
            self.layout(self._layout[0], batch)
        images = x_t.ndim == 4 and x_t.shape[1] in (1, 3, 4)
        norms = record.grad_norm.detach().float().cpu().numpy().reshape(-1)
        rec.log(_join(prefix, "timestep"), rr.Scalars(float(record.t)))
        rec.log(_join(prefix, "shift_scale"), rr.Scalars(float(record.shift_scale)))
        for k in range(batch):
            rec.log(self._entity("guidance_norm", k, batch, prefix), rr.Scalars(float(norms[k])))
        if images:
            xt, mu0 = _model_to_uint8(x_t), _model_to_uint8(record.x0_hat)
            magnitude = record.grad.detach().float().cpu().square().sum(1).sqrt().numpy()  # (B, H, W)
            for k in range(batch):
                rec.log(self._entity("x_t", k, batch, prefix), rr.Image(xt[k]))
                rec.log(self._entity("mu0", k, batch, prefix), rr.Image(mu0[k]))
                peak = float(magnitude[k].max())
                rec.log(self._entity("guidance", k, batch, prefix),
                        rr.Image(heatmap(magnitude[k], vmin=0.0, vmax=peak if peak > 0 else 1.0, cmap="viridis")))
        self.steps_logged += 1

    __call__ = log_step  # a recorder is itself a sampler callback

    def under(self, prefix: str):
        """A sampler callback logging under ``prefix`` (one subtree per run)."""
        return lambda record: self.log_step(record, prefix)

    # -- results --------------------------------------------------------------------------------

    def log_images(self, inputs: torch.Tensor | None, edited: torch.Tensor | None, prefix: str = "") -> None:
        """Inputs and edits ``(B, 3, h, w)`` in [0, 1] as static images ``input`` and ``edited``
        (under ``prefix``; either may be None)."""
        rr, rec = self._rr, self.stream
        for name, images in (("input", inputs), ("edited", edited)):
            if images is None:
                continue
            a = _unit_to_uint8(images)
            for k in range(a.shape[0]):
                rec.log(self._entity(name, k, a.shape[0], prefix), rr.Image(a[k]), static=True)

    def log_maps(self, anomaly: np.ndarray | None = None, rgbdiff: np.ndarray | None = None,
                 segments: np.ndarray | None = None, image=None, sample: int = 0, batch: int = 1,
                 prefix: str = "") -> None:
        """Final analysis maps as static entities: ``maps/anomaly`` (inferno heatmap and the raw
        float map ``maps/anomaly_raw``), ``maps/rgb_difference``, ``maps/segments`` (a segmentation
        image, ids + 1 so uncovered pixels are 0) and ``maps/input`` (``image`` (3, H, W) in [0, 1])."""
        rr, rec = self._rr, self.stream
        prefix = _join(prefix, "maps" if batch == 1 else f"sample_{sample}/maps")
        if image is not None:
            rec.log(f"{prefix}/input", rr.Image(to_uint8(image)), static=True)
        if anomaly is not None:
            values = np.asarray(anomaly, dtype=np.float32)
            rec.log(f"{prefix}/anomaly", rr.Image(heatmap(values, cmap="inferno")), static=True)
            rec.log(f"{prefix}/anomaly_raw", rr.Tensor(values), static=True)
        if rgbdiff is not None:
            rec.log(f"{prefix}/rgb_difference", rr.Image(heatmap(np.asarray(rgbdiff, np.float32), cmap="inferno")),
                    static=True)
        if segments is not None:
            ids = np.asarray(segments)
            rec.log(f"{prefix}/segments", rr.SegmentationImage((ids + 1).astype(np.uint16)), static=True)

    def close(self) -> Path:
        """Flush and close the file; returns its path. Safe to call twice."""
        if not self._closed:
            if not self._layout_sent:
                self.layout(*self._layout)
            self.stream.flush()
            self.stream.disconnect()
            self._closed = True
        return self.path

    def __enter__(self) -> StepRecorder:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _join(prefix: str, name: str) -> str:
    return f"{prefix.strip('/')}/{name}" if prefix.strip("/") else name


def _run_views(prefix: str, batch: int, label: str):
    """Views of one run (one sampler sample): images in a row, guidance, series, maps."""
    import rerun.blueprint as rrb

    def path(name: str, k: int) -> str:
        return "/" + _join(prefix, name if batch == 1 else f"sample_{k}/{name}")

    def title(text: str) -> str:
        return f"{label}: {text}" if label else text

    rows = []
    for k in range(batch):
        sample = "" if batch == 1 else f" [{k}]"
        images = [rrb.Spatial2DView(origin=path(name, k), name=title(name + sample))
                  for name in ("input", "x_t", "mu0", "edited")]
        maps = [rrb.Spatial2DView(origin=path("guidance", k), name=title("|g| per pixel" + sample)),
                rrb.Spatial2DView(origin=path("maps/anomaly", k), name=title("anomaly map" + sample)),
                rrb.Spatial2DView(origin=path("maps/rgb_difference", k), name=title("RGB difference" + sample)),
                rrb.Spatial2DView(origin=path("maps", k), contents=[f"+ {path('maps/input', k)}",
                                                                     f"+ {path('maps/segments', k)}"],
                                  name=title("segments" + sample))]
        rows += [rrb.Horizontal(*images), rrb.Horizontal(*maps)]
    series = rrb.Horizontal(
        rrb.TimeSeriesView(
            origin="/" + prefix.strip("/"),
            contents=[f"+ {path('guidance_norm', k)}" for k in range(batch)],
            name=title("|g| (L2 norm of the guidance)"),
        ),
        rrb.TimeSeriesView(origin="/" + _join(prefix, "timestep"), name=title("timestep t")),
    )
    return rows, series


def step_blueprint(prefixes: list[str] | None = None, batch: int = 1):
    """The layout of a recording: per run (``prefixes``, "" = the root) the image row
    (input | x_t | mu0 | edited) and the map row (|g| image, anomaly, RGB difference, segments),
    then |g| and t as time series; several runs go into tabs. The time panel shows ``step``,
    following the latest step."""
    import rerun.blueprint as rrb

    prefixes = prefixes or [""]
    tabs = []
    for prefix in prefixes:
        rows, series = _run_views(prefix, batch, prefix if len(prefixes) > 1 else "")
        tabs.append(rrb.Vertical(*rows, series, name=prefix or "run", row_shares=[3] * len(rows) + [2]))
    if len(prefixes) > 1:
        norms = rrb.TimeSeriesView(origin="/", contents=[f"+ /{_join(p, 'guidance_norm')}" for p in prefixes],
                                   name="|g| of every mode")
        body = rrb.Vertical(rrb.Tabs(*tabs), norms, row_shares=[4, 1])
    else:
        body = tabs[0]
    return rrb.Blueprint(body, rrb.TimePanel(timeline="step", play_state="following", state="expanded"),
                         rrb.SelectionPanel(state="collapsed"), rrb.BlueprintPanel(state="collapsed"),
                         auto_views=False)


def read_recording(path: str | Path) -> dict:
    """Summarise an ``.rrd`` file: ``{"application_id", "recording_id", "entities": {path: rows},
    "timelines": set}`` of its first recording (for tests and sanity checks)."""
    from rerun.chunk import RrdReader

    try:
        reader = RrdReader(str(path))
        recordings = reader.recordings()
    except (RuntimeError, OSError, ValueError) as error:
        raise AnomsynthError(f"{path} is not a readable Rerun recording ({str(error).splitlines()[0][:200]})") from None
    if not recordings:
        raise AnomsynthError(f"{path} holds no Rerun recording")
    entities: dict[str, int] = {}
    timelines: set[str] = set()
    chunks = reader.stream(store=recordings[0]).to_chunks()
    for chunk in chunks:
        entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
        timelines.update(chunk.timeline_names)
    return {"application_id": recordings[0].application_id, "recording_id": recordings[0].recording_id,
            "recordings": len(recordings), "entities": entities, "timelines": timelines, "chunks": chunks}


def read_scalars(path: str | Path, entity: str, timeline: str = "step") -> list[tuple[int, float]]:
    """The scalar series ``entity`` (e.g. ``"guidance_norm"``) of an ``.rrd`` file as sorted
    ``(timeline value, value)`` pairs."""
    wanted = "/" + entity.lstrip("/")
    pairs = []
    for chunk in read_recording(path)["chunks"]:
        if chunk.entity_path != wanted:
            continue
        data = chunk.to_record_batch().to_pydict()
        column = next((k for k in data if k.endswith(":scalars")), None)
        if column is None or timeline not in data:
            continue
        pairs.extend((int(t), float(v[0])) for t, v in zip(data[timeline], data[column]) if v)
    return sorted(pairs)


def read_blueprint(path: str | Path) -> dict:
    """The last blueprint in an ``.rrd`` file: ``{"timeline", "play_state", "views": {name:
    origin}}`` (play_state as Rerun's PlayState name); for tests and sanity checks."""
    from rerun.blueprint.components import PlayState
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    blueprints = reader.blueprints()
    if not blueprints:
        raise AnomsynthError(f"{path} holds no blueprint")
    out = {"timeline": None, "play_state": None, "views": {}}
    for chunk in reader.stream(store=blueprints[-1]).to_chunks():
        data = chunk.to_record_batch().to_pydict()
        if chunk.entity_path == "/time_panel":
            if data.get("TimePanelBlueprint:timeline"):
                out["timeline"] = data["TimePanelBlueprint:timeline"][0][0]
            if data.get("TimePanelBlueprint:play_state"):
                out["play_state"] = PlayState(data["TimePanelBlueprint:play_state"][0][0]).name
        elif data.get("ViewBlueprint:space_origin"):
            out["views"][data["ViewBlueprint:display_name"][0][0]] = data["ViewBlueprint:space_origin"][0][0]
    return out
