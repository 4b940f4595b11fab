"""The local web app of ``pplkit annotate`` (Starlette, served by uvicorn).

Routes (every one refuses a request without the run's token with 403):

* ``GET /?token=T`` the page (``web/index.html``; every string shown is HTML-escaped);
* ``GET /static/app.js|app.css?token=T`` its script and style;
* ``GET /clip/<segment row>.png?token=T`` a clip as one PNG sprite: its L frames in a grid
  of ``cols`` columns, frame i at column i mod cols, row i div cols;
* ``GET /api/state`` progress, the question, the segment rows to prefetch;
* ``POST /api/answer`` ``{"n", "choice", "response_seconds"}`` and ``POST /api/undo`` ``{"n"}``
  (JSON; the token in the ``X-Pplkit-Token`` header, which a cross-site form cannot send):
  the new state, or 409 with the current state if ``n`` is not the current question.

Requests carry at most :data:`MAX_BODY_BYTES` (413 otherwise); responses forbid framing,
sniffing, referrers and scripts from anywhere but the app (a Content-Security-Policy).
"""

from __future__ import annotations

import html
import json
import secrets
import socket
import struct
import threading
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterator
from pathlib import Path
from string import Template
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.human.answers import CHOICES
from pplkit.human.session import OutputWriter, Session, response_seconds_of

WEB = Path(__file__).with_name("web")
STATIC = {"app.js": "text/javascript; charset=utf-8", "app.css": "text/css; charset=utf-8"}
MAX_BODY_BYTES = 4096
TOKEN_HEADER = "x-pplkit-token"
LOOPBACK = ("127.0.0.1", "::1", "localhost")
DEFAULT_INSTRUCTIONS = (
    "Watch both clips. Which one makes more progress on the task? Answer with the keys or the buttons: "
    "← left is better, → right is better, = equally good, ? can't tell.")
SPRITE_CACHE = 64
SECURITY_HEADERS = [
    (b"content-security-policy", b"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self'; "
                                 b"connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"cross-origin-resource-policy", b"same-origin"),
]


def png_bytes(image: np.ndarray) -> bytes:
    """A PNG of an ``(H, W, 3) uint8`` RGB image (no filter; zlib level 6)."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w, _ = image.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), image.reshape(h, w * 3)], axis=1).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def sprite_columns(length: int) -> int:
    """Columns of a clip's sprite grid: at most 16 (a sprite stays far below browsers' size limits)."""
    return int(min(16, max(1, length)))


def clip_sprite(session: Session, row: int) -> np.ndarray:
    """The ``(rows·H, cols·W, 3) uint8`` sprite of segment ``row``: its frames in a grid, row-major."""
    lb, frames = session.labels, session.frames
    L = lb.length
    steps = int(lb.segment_step_index[row]) + np.arange(L)
    images = np.asarray(frames.image[frames.rows_of_steps(steps)], dtype=np.uint8)  # (L, H, W, 3)
    cols = sprite_columns(L)
    n_rows = -(-L // cols)
    H, W = images.shape[1:3]
    grid = np.zeros((n_rows * cols, H, W, 3), np.uint8)
    grid[:L] = images
    return grid.reshape(n_rows, cols, H, W, 3).transpose(0, 2, 1, 3, 4).reshape(n_rows * H, cols * W, 3)


class SpriteCache:
    """Encoded sprites of the last :data:`SPRITE_CACHE` clips (thread-safe)."""

    def __init__(self, session: Session) -> None:
        self.session = session
        self._items: OrderedDict[int, bytes] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, row: int) -> bytes:
        with self._lock:
            if row in self._items:
                self._items.move_to_end(row)
                return self._items[row]
        data = png_bytes(clip_sprite(self.session, row))
        with self._lock:
            self._items[row] = data
            while len(self._items) > SPRITE_CACHE:
                self._items.popitem(last=False)
        return data


def page_html(session: Session, token: str, instructions: str, fps: float) -> str:
    """The page with every shown string HTML-escaped (instructions, annotator name) and the config as a data attribute."""
    lb, frames = session.labels, session.frames
    H, W = frames.size
    config = {"token": token, "fps": fps, "clip": {"length": int(lb.length), "height": H, "width": W,
                                                   "cols": sprite_columns(lb.length)},
              "ranked_lists": session.config.ranked_lists}
    template = Template((WEB / "index.html").read_text(encoding="utf-8"))
    return template.substitute(
        config=html.escape(json.dumps(config), quote=True),
        token=html.escape(token, quote=True),
        annotator=html.escape(session.annotator, quote=True),
        instructions=html.escape(instructions, quote=True),
        mode="ranked list" if session.config.ranked_lists else "pairs",
    )


class Guard:
    """ASGI middleware: the token on every request, a bounded body, security headers on every response."""

    def __init__(self, app: Any, token: str, max_body: int = MAX_BODY_BYTES) -> None:
        self.app, self.token, self.max_body = app, token, max_body

    def _token_ok(self, scope: dict[str, Any]) -> bool:
        from urllib.parse import parse_qs

        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        given = headers.get(TOKEN_HEADER)
        if given is None and scope.get("method") in ("GET", "HEAD"):  # pages, scripts and images carry it in the URL
            given = (parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token") or [None])[0]
        return given is not None and secrets.compare_digest(given.encode(), self.token.encode())

    async def __call__(self, scope: dict[str, Any], receive: Callable[..., Any], send: Callable[..., Any]) -> None:
        if scope["type"] != "http":
            if scope["type"] == "lifespan":
                await self.app(scope, receive, send)
            return

        async def send_secure(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), *SECURITY_HEADERS]}
            await send(message)

        async def reply(status: int, text: str) -> None:
            await send_secure({"type": "http.response.start", "status": status,
                               "headers": [(b"content-type", b"text/plain; charset=utf-8"), (b"cache-control", b"no-store")]})
            await send_secure({"type": "http.response.body", "body": text.encode()})

        if not self._token_ok(scope):
            await reply(403, "forbidden: this page needs the URL pplkit annotate printed (with its token)")
            return
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            await reply(413, f"request body over {self.max_body} bytes")
            return
        body, more = b"", True
        while more:  # the whole body, bounded, before the app sees the request
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body += message.get("body", b"")
            more = bool(message.get("more_body", False))
            if len(body) > self.max_body:
                await reply(413, f"request body over {self.max_body} bytes")
                return
        replayed = False

        async def replay() -> dict[str, Any]:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send_secure)


def build_app(session: Session, token: str, *, instructions: str = DEFAULT_INSTRUCTIONS, fps: float = 10.0,
              writer: OutputWriter | None = None, max_body: int = MAX_BODY_BYTES) -> Any:
    """The ASGI app of ``session`` (Starlette routes wrapped in :class:`Guard`)."""
    from starlette.applications import Starlette
    from starlette.background import BackgroundTask
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, JSONResponse, Response
    from starlette.routing import Route

    sprites = SpriteCache(session)
    page = page_html(session, token, instructions, fps)
    statics = {name: (WEB / name).read_bytes() for name in STATIC}
    no_store = {"cache-control": "no-store"}

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers=no_store)

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in statics:
            return Response("not found", status_code=404, media_type="text/plain")
        return Response(statics[name], media_type=STATIC[name], headers=no_store)

    async def clip(request: Request) -> Response:
        row = int(request.path_params["row"])
        if not 0 <= row < session.labels.n_segments:
            return Response("no such clip", status_code=404, media_type="text/plain")
        data = await run_in_threadpool(sprites.get, row)  # encoding a clip never holds up an answer
        return Response(data, media_type="image/png", headers={"cache-control": "private, max-age=3600"})

    async def state(request: Request) -> Response:
        return JSONResponse(session.state(), headers=no_store)

    async def body_of(request: Request) -> dict[str, Any] | None:
        if request.headers.get("content-type", "").split(";")[0].strip() != "application/json":
            return None
        try:
            data = json.loads(await request.body())
        except ValueError:
            return None
        return data if isinstance(data, dict) else None

    def changed(ok: bool) -> Response:
        # the file is rewritten once the reply is sent, so the rewrite never delays the page
        after = BackgroundTask(writer.poke) if ok and writer is not None else None
        return JSONResponse({"ok": ok, "state": session.state()}, status_code=200 if ok else 409, headers=no_store,
                            background=after)

    async def answer(request: Request) -> Response:
        data = await body_of(request)
        if data is None or data.get("choice") not in CHOICES or not isinstance(data.get("n"), int):
            return JSONResponse({"ok": False, "error": f"send JSON {{n, choice: one of {', '.join(CHOICES)}}}"},
                                status_code=400, headers=no_store)
        return changed(session.answer(int(data["n"]), str(data["choice"]), response_seconds_of(data.get("response_seconds"))))

    async def undo(request: Request) -> Response:
        data = await body_of(request)
        if data is None or not isinstance(data.get("n"), int):
            return JSONResponse({"ok": False, "error": "send JSON {n}"}, status_code=400, headers=no_store)
        return changed(session.undo(int(data["n"])))

    routes = [
        Route("/", index, methods=["GET"]),
        Route("/static/{name}", static, methods=["GET"]),
        Route("/clip/{row:int}.png", clip, methods=["GET"]),
        Route("/api/state", state, methods=["GET"]),
        Route("/api/answer", answer, methods=["POST"]),
        Route("/api/undo", undo, methods=["POST"]),
    ]
    return Guard(Starlette(routes=routes), token, max_body)


def new_token() -> str:
    """A random per-run token (URL-safe, 256 bits)."""
    return secrets.token_urlsafe(32)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only."""
    return host in LOOPBACK or host.startswith("127.")


def bind_socket(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: any free one); :class:`PplkitError` if it cannot bind."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise PplkitError(f"cannot listen on {host}:{port} ({exc.strerror or exc})",
                          "pass another --port (0 = any free one) or --host") from exc
    sock.listen(64)
    return sock


def url_of(host: str, port: int, token: str) -> str:
    """The page's address with its token."""
    shown = f"[{host}]" if ":" in host else host
    return f"http://{shown}:{port}/?token={token}"


def _server_class() -> type:
    """uvicorn's server, stopping on SIGINT / SIGTERM without re-raising the signal afterwards.

    uvicorn re-raises a captured signal once it has shut down, which would end the process
    before the session writes its file: here the signal only stops the server, and
    :func:`serve` returns normally.
    """
    import contextlib
    import signal

    import uvicorn

    class QuietServer(uvicorn.Server):
        @contextlib.contextmanager
        def capture_signals(self) -> Iterator[None]:
            if threading.current_thread() is not threading.main_thread():
                yield
                return
            handled = (signal.SIGINT, signal.SIGTERM)
            original = {sig: signal.signal(sig, self.handle_exit) for sig in handled}
            try:
                yield
            finally:
                for sig, handler in original.items():
                    signal.signal(sig, handler)

    return QuietServer


def serve(session: Session, *, host: str = "127.0.0.1", port: int = 0, instructions: str = DEFAULT_INSTRUCTIONS,
          fps: float = 10.0, token: str | None = None, on_ready: Callable[[str], None] | None = None,
          on_write_error: Callable[[BaseException], None] | None = None) -> OutputWriter:
    """Serve ``session`` until Ctrl-C / SIGTERM; the output file is written when answers pause and at the end.

    ``on_ready(url)`` is called once the socket listens. Returns the (closed) writer.
    """
    import uvicorn

    token = token or new_token()
    sock = bind_socket(host, port)
    writer = OutputWriter(session, on_error=on_write_error)
    app = build_app(session, token, instructions=instructions, fps=fps, writer=writer)
    config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", timeout_keep_alive=5,
                            limit_concurrency=64, h11_max_incomplete_event_size=16 * 1024)
    server = _server_class()(config)
    bound = sock.getsockname()
    if on_ready is not None:
        on_ready(url_of(host, int(bound[1]), token))
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        writer.close()
        session.close()
    return writer


__all__ = ["DEFAULT_INSTRUCTIONS", "MAX_BODY_BYTES", "TOKEN_HEADER", "Guard", "bind_socket", "build_app", "clip_sprite",
           "is_loopback", "new_token", "page_html", "png_bytes", "serve", "sprite_columns", "url_of"]
