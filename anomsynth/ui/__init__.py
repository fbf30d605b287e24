"""The Gradio app's page (``app.py`` starts it) and the request layer under it.

Gradio is imported by the page and its handlers: :mod:`~anomsynth.ui.page` (build and wire),
:mod:`~anomsynth.ui.layout`, :mod:`~anomsynth.ui.teaching_tab`, :mod:`~anomsynth.ui.run_events`
(Run), :mod:`~anomsynth.ui.views` (threshold, pins, scrubber), :mod:`~anomsynth.ui.followups`
(Inpaint, perfect edit) and :mod:`~anomsynth.ui.feedback` (messages). The rest is Gradio-free and
testable without a server: :mod:`~anomsynth.ui.controls` (settings by name, input checks),
:mod:`~anomsynth.ui.model_pool`, :mod:`~anomsynth.ui.paper_mode` (the paper's configuration where its
weights are), :mod:`~anomsynth.ui.panels` (pictures, the zip),
:mod:`~anomsynth.ui.streaming`, :mod:`~anomsynth.ui.session`, :mod:`~anomsynth.ui.examples`,
:mod:`~anomsynth.ui.teaching`, :mod:`~anomsynth.ui.pictures` (pictures handed over as files),
:mod:`~anomsynth.ui.rerun_view` (the page's Rerun layout), :mod:`~anomsynth.ui.memory` and
:mod:`~anomsynth.ui.server`. Everything computed comes from
:class:`anomsynth.pipeline.Detector`; the UI never imports the CLI."""
