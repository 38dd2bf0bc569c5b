"""The web demo: a Gradio page that streams a video into a live 3D view with the cache's state beside it.

>>> from streamcache_vggt.app import build_app
>>> build_app(model).launch()          # or mount it: gradio.mount_gradio_app(fastapi_app, build_app(model), "/demo")

Needs the ``app`` extra (``pip install 'streamcache-vggt[app]'``). Not part of the hub code: nothing in the flat core
imports this package. The command line is ``streamcache-vggt app --model M`` (``cli/app.py``); see ``docs/app.md``.
"""

from .blocks import BUSY_MESSAGE, RunGuard, build_app
from .inputs import InputError, open_demo_sequence, open_uploads
from .runner import RunOptions, RunUpdate, stream_reconstruction

__all__ = [
    "BUSY_MESSAGE",
    "InputError",
    "RunGuard",
    "RunOptions",
    "RunUpdate",
    "build_app",
    "open_demo_sequence",
    "open_uploads",
    "stream_reconstruction",
]
