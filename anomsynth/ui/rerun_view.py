"""The page's Rerun recording: the same steps as :class:`~anomsynth.recording.StepRecorder`,
under a layout made for the embedded viewer (about 800x600 px).

The library's blueprint shows every sample's images and maps (a grid of some 50 views for the
default 6 samples): in the page each is a title bar without a picture. This one opens on sample 0
(input | x_t | mu0(x_t) | edited, large), |g| of every sample and t as time series below, and the
rest in tabs (sample 0's maps, then one tab per other sample), on the ``step`` timeline following
the latest step, so a finished recording opens at its last step.
"""

from __future__ import annotations

from anomsynth.recording import StepRecorder


def app_blueprint(batch: int = 1):
    """The blueprint of a run of ``batch`` samples as the app records it (inputs and edits of
    sample 0 logged at ``/input`` and ``/edited``, maps under ``/maps``)."""
    import rerun.blueprint as rrb

    def path(name: str, k: int) -> str:
        return f"/{name}" if batch == 1 else f"/sample_{k}/{name}"

    first = rrb.Horizontal(rrb.Spatial2DView(origin="/input", name="input"),
                           rrb.Spatial2DView(origin=path("x_t", 0), name="x_t (sample 0)"),
                           rrb.Spatial2DView(origin=path("mu0", 0), name="mu0(x_t) (sample 0)"),
                           rrb.Spatial2DView(origin="/edited", name="edited (sample 0)"), name="sample 0")
    series = rrb.Horizontal(
        rrb.TimeSeriesView(origin="/", contents=[f"+ {path('guidance_norm', k)}" for k in range(batch)],
                           name="|g| (L2 norm of the guidance), every sample"),
        rrb.TimeSeriesView(origin="/timestep", name="timestep t"))
    maps = rrb.Horizontal(rrb.Spatial2DView(origin=path("guidance", 0), name="|g| per pixel (sample 0)"),
                          rrb.Spatial2DView(origin="/maps/anomaly", name="anomaly map"),
                          rrb.Spatial2DView(origin="/maps/rgb_difference", name="RGB difference"),
                          rrb.Spatial2DView(origin="/maps", contents=["+ /maps/input", "+ /maps/segments"],
                                            name="segments"), name="maps")
    others = [rrb.Horizontal(rrb.Spatial2DView(origin=path("x_t", k), name=f"x_t (sample {k})"),
                             rrb.Spatial2DView(origin=path("mu0", k), name=f"mu0(x_t) (sample {k})"),
                             rrb.Spatial2DView(origin=path("guidance", k), name=f"|g| per pixel (sample {k})"),
                             name=f"sample {k}") for k in range(1, batch)]
    body = rrb.Vertical(first, series, rrb.Tabs(maps, *others, active_tab=0), row_shares=[5, 3, 3])
    return rrb.Blueprint(body, rrb.TimePanel(timeline="step", play_state="following", state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), rrb.BlueprintPanel(state="collapsed"),
                         auto_views=False)


class AppRecorder(StepRecorder):
    """A :class:`StepRecorder` that sends :func:`app_blueprint` (once the batch size is known)."""

    def layout(self, prefixes: list[str], batch: int = 1) -> None:
        self._layout = (list(prefixes), int(batch))
        self.stream.send_blueprint(app_blueprint(int(batch)))
        self._layout_sent = True
