"""Helpers of the Gradio app (``app.py``): request handling and pictures, no Gradio imports
except in :mod:`anomsynth.ui.teaching`'s callers. The app calls the library through these."""
