"""The clinic page's server: Starlette on uvicorn, bound to 127.0.0.1 only (the page moves
a motor on a patient's hand: nobody else on the network may reach it).

    GET  /                  the page (static/index.html, clinic.js, clinic.css)
    WS   /ws                the live state, 10 times a second (Clinic.snapshot)
    GET  /api/state         the same, once; /api/cue: what the big cue shows now
    POST /api/<action>      connect, status, record, pause, resume, redo, stop, train,
                            deploy, check; answered {"ok": true, ...} or {"ok": false,
                            "error": "what to do"}
    GET  /api/review, /api/history, /api/log, /files/<path under the workdir>
"""

from __future__ import annotations

import argparse
import asyncio
import errno
import socket
import sys
import threading
import webbrowser
from pathlib import Path
from typing import Any

from host.clinic.workflow import Clinic, ClinicError, default_workdir
from host.devlink import LinkError
from host.errors import OutputError

STATIC = Path(__file__).resolve().parent / "static"
HOST = "127.0.0.1"
PUSH_S = 0.1


def make_app(clinic: Clinic) -> Any:
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import FileResponse, JSONResponse, Response
    from starlette.routing import Mount, Route, WebSocketRoute
    from starlette.staticfiles import StaticFiles
    from starlette.websockets import WebSocket, WebSocketDisconnect

    def answer(fn: Any) -> Any:
        async def endpoint(request: Request) -> Response:
            body: dict[str, Any] = {}
            if request.method == "POST":
                raw = await request.body()
                if raw:
                    try:
                        body = (await request.json()) or {}
                    except ValueError:
                        return JSONResponse({"ok": False, "error": "malformed request"}, 400)
            try:  # device calls block: off the event loop
                out = await asyncio.to_thread(fn, body, request.query_params)
            except (ClinicError, LinkError, FileNotFoundError, FileExistsError,
                    PermissionError, TimeoutError, ValueError) as e:
                return JSONResponse({"ok": False, "error": str(e)})
            return JSONResponse({"ok": True, **(out or {})})
        return endpoint

    def task(t: Any) -> dict[str, Any]:
        return {"task": t.as_dict()}

    routes = [
        Route("/", lambda r: FileResponse(STATIC / "index.html")),
        Route("/api/state", answer(lambda b, q: clinic.snapshot(int(q.get("since", 0))))),
        Route("/api/cue", answer(lambda b, q: clinic.cue())),
        Route("/api/connect", answer(lambda b, q: {"status": clinic.connect(
            b.get("port") or None, b.get("ble") or None)}), methods=["POST"]),
        Route("/api/status", answer(lambda b, q: {"status": clinic.refresh_status()}),
              methods=["POST"]),
        Route("/api/record", answer(lambda b, q: task(clinic.start_record(
            b.get("protocol", "table1")))), methods=["POST"]),
        Route("/api/pause", answer(lambda b, q: clinic.pause()), methods=["POST"]),
        Route("/api/resume", answer(lambda b, q: clinic.resume()), methods=["POST"]),
        Route("/api/redo", answer(lambda b, q: clinic.redo()), methods=["POST"]),
        Route("/api/stop", answer(lambda b, q: clinic.stop()), methods=["POST"]),
        Route("/api/train", answer(lambda b, q: task(clinic.start_train(b.get("session")))),
              methods=["POST"]),
        Route("/api/deploy", answer(lambda b, q: task(clinic.start_deploy(b.get("model")))),
              methods=["POST"]),
        Route("/api/check", answer(lambda b, q: task(clinic.start_check(
            int(b.get("cycles", 2))))), methods=["POST"]),
        Route("/api/review", answer(lambda b, q: {"review": clinic.review(q.get("session"))})),
        Route("/api/history", answer(lambda b, q: {"history": clinic.history()})),
        Route("/api/log", answer(lambda b, q: {"log": clinic.event_log()})),
        Mount("/static", StaticFiles(directory=STATIC)),
        # the workdir is made at the first write (a clinic that never records leaves none)
        Mount("/files", StaticFiles(directory=clinic.workdir, check_dir=False)),
    ]

    async def ws(websocket: WebSocket) -> None:
        await websocket.accept()
        since = 0
        try:
            while True:
                snap = clinic.snapshot(since)
                since = snap["seq"]
                await websocket.send_json(snap)
                await asyncio.sleep(PUSH_S)
        except (WebSocketDisconnect, RuntimeError):
            return

    routes.append(WebSocketRoute("/ws", ws))
    return Starlette(routes=routes)


class PortInUse(OSError):
    """The page's HTTP port cannot be had: the message says what to do."""


def listen(port: int = 0) -> socket.socket:
    """The page's listening socket on 127.0.0.1 (port 0: any free one), bound before
    anything else happens, so a port in use is one clear error and nothing was made."""
    s = socket.socket()
    try:
        s.bind((HOST, port))
        s.listen(64)
    except OSError as e:
        s.close()
        why = "in use (another clinic, or another program?)" if e.errno == errno.EADDRINUSE \
            else (e.strerror or str(e))
        raise PortInUse(e.errno, f"cannot serve the clinic page on {HOST}:{port}: {why}; "
                                 "give another --http-port (0: any free port)") from None
    return s


class Server:
    """uvicorn in a thread of its own (the tests, and `serve` below), on a socket bound
    here first (`listen`; or the one given)."""

    def __init__(self, clinic: Clinic, port: int = 0, sock: socket.socket | None = None):
        import uvicorn

        self.sock = sock or listen(port)
        self.port = int(self.sock.getsockname()[1])
        self.url = f"http://{HOST}:{self.port}/"
        config = uvicorn.Config(make_app(clinic), host=HOST, port=self.port,
                                log_level="warning", ws="websockets-sansio")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self.sock]},
                                       daemon=True)

    def start(self) -> Server:
        self.thread.start()
        while not self.server.started and self.thread.is_alive():
            threading.Event().wait(0.02)
        if not self.server.started:
            self.sock.close()
            raise PortInUse(errno.EIO, f"cannot serve the clinic page on {HOST}:{self.port} "
                                       "(the server did not start)")
        return self

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=5)


def serve(args: argparse.Namespace) -> int:
    try:  # first: a port in use is one line (exit 5) and nothing made
        sock = listen(args.http_port)
    except PortInUse as e:
        raise OutputError(e.strerror) from None
    clinic = Clinic(args.workdir or default_workdir(), args.key_file, port=args.port,
                    ble=args.ble, flash=args.flash, profile=args.profile, cycles=args.cycles,
                    scale=args.scale, subject=args.subject, timeout=args.timeout)
    try:
        server = Server(clinic, sock=sock).start()
    except PortInUse as e:
        raise OutputError(e.strerror) from None
    print(f"clinic: {server.url} (this computer only; Ctrl-C ends it); files under "
          f"{clinic.workdir}", file=sys.stderr)
    if args.open:
        webbrowser.open(server.url)
    try:
        while server.thread.is_alive():
            server.thread.join(0.5)
    finally:
        if clinic.recorder is not None or clinic.checker is not None:
            clinic.stop()  # a protocol in progress: the device back in its mode
        if clinic._worker is not None:
            clinic._worker.join(timeout=5)
        server.stop()
        clinic.disconnect()
    return 0
