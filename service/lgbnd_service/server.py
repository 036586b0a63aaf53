"""Run the app under uvicorn in a background thread (tests, benchmarks, the demo)."""

from __future__ import annotations

import contextlib
import json
import socket
import threading
import time
from typing import Iterator

from uvicorn.protocols.http.h11_impl import H11Protocol

from lgbnd_service.app import create_app
from lgbnd_service.config import Settings


class EnvelopeH11Protocol(H11Protocol):
    """uvicorn's HTTP/1.1 protocol, but a request it cannot parse (a bad Content-Length, a broken
    request line or header) gets the service's JSON error envelope instead of plain text."""

    def send_400_response(self, msg: str) -> None:
        import h11

        body = json.dumps({"error": "bad_request", "message": f"malformed HTTP request: {msg}", "field": "header"}).encode()
        headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), (b"connection", b"close")]
        for data in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body), h11.EndOfMessage()):
            self.transport.write(self.conn.send(data))
        self.transport.close()


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def running_server(settings: Settings, host: str = "127.0.0.1", port: int | None = None,
                   log_level: str = "warning", startup_timeout: float = 60.0) -> Iterator[str]:
    """Serve ``create_app(settings)`` on ``host:port`` (a free port by default); yields the base URL."""
    import uvicorn

    port = port or free_port(host)
    app = create_app(settings)
    config = uvicorn.Config(app, host=host, port=port, log_level=log_level, lifespan="on", timeout_graceful_shutdown=2,
                            http=EnvelopeH11Protocol)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="lgbnd-uvicorn", daemon=True)
    thread.start()
    end = time.monotonic() + startup_timeout
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("the server failed to start (see its log)")
        if time.monotonic() > end:
            server.should_exit = True
            raise RuntimeError(f"the server did not start within {startup_timeout} s")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
