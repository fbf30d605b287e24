"""Serving a built app on a free localhost port in this process (tests, benchmarks)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def serving(demo, port: int | None = None) -> Iterator[str]:
    """Launch ``demo`` (a ``gr.Blocks``) on 127.0.0.1 in a background thread; yields its URL and
    closes the server afterwards."""
    port = port or free_port()
    demo.launch(server_name="127.0.0.1", server_port=port, prevent_thread_lock=True, quiet=True,
                show_error=True, share=False, **getattr(demo, "launch_kwargs", {}))
    try:
        yield f"http://127.0.0.1:{port}/"
    finally:
        demo.close()
