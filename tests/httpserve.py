"""Static file servers on 127.0.0.1 for the streaming tests: Python's own (no Range), and one
that honours ``Range`` and can be told to misbehave (drop a connection part way, end a response
short, stall, answer 404 for a path)."""

from __future__ import annotations

import functools
import http.server
import os
import re
import threading
import time
from pathlib import Path


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


class Faults:
    """What the faulty server does; the test changes it while the server runs."""

    def __init__(self):
        self.drop_after: int | None = None
        """close the connection after this many body bytes ..."""
        self.drop_times = 1
        """... this many times per path (then serve it whole)"""
        self.short: set[str] = set()
        """paths whose every response ends at half its length"""
        self.stall_s = 0.0
        """seconds to wait before each response's body"""
        self.missing: set[str] = set()
        """paths answered 404"""
        self.chunk, self.pace_s = 1 << 20, 0.0
        """a body is written ``chunk`` bytes at a time, ``pace_s`` seconds apart"""
        self.stopped = False
        """set by Server.stop(): responses being written end at once, mid-body"""
        self.requests: list[tuple[str, str]] = []
        """(path, Range header) of every request"""
        self._dropped: dict[str, int] = {}
        self.lock = threading.Lock()


class _Faulty(http.server.BaseHTTPRequestHandler):
    """GET with Range support and the faults of ``self.server.faults``."""

    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def do_GET(self):  # noqa: N802 (http.server's name)
        f: Faults = self.server.faults
        rel = self.path.split("?", 1)[0].lstrip("/")
        rng = self.headers.get("Range", "")
        with f.lock:
            f.requests.append((rel, rng))
        path = Path(self.server.directory) / rel
        if rel in f.missing or not path.is_file():
            self.send_error(404)
            return
        data = path.read_bytes()
        start = 0
        m = re.match(r"bytes=(\d+)-$", rng)
        if m:
            start = int(m.group(1))
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Accept-Ranges", "bytes")
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Connection", "close")
        self.end_headers()
        if f.stall_s:
            time.sleep(f.stall_s)
        cut = None
        with f.lock:
            if f.drop_after is not None and f._dropped.get(rel, 0) < f.drop_times \
                    and len(body) > f.drop_after:
                f._dropped[rel] = f._dropped.get(rel, 0) + 1
                cut = f.drop_after
        if rel in f.short:
            cut = len(body) // 2
        out = body if cut is None else body[:cut]
        try:
            for i in range(0, len(out), f.chunk):
                if f.stopped:
                    break
                self.wfile.write(out[i:i + f.chunk])
                self.wfile.flush()
                if f.pace_s:
                    time.sleep(f.pace_s)
        except (BrokenPipeError, ConnectionResetError):
            pass
        self.close_connection = True


class Server:
    """``Server(directory, faulty=False)``: ``url``, ``faults`` (faulty only), ``stop()``."""

    def __init__(self, directory: Path, faulty: bool = False):
        if faulty:
            self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Faulty)
            self.httpd.directory = str(directory)
            self.httpd.faults = self.faults = Faults()
        else:
            handler = functools.partial(_Quiet, directory=str(directory))
            self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
            self.faults = None
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self.faults is not None:
            self.faults.stopped = True
        self.httpd.shutdown()
        self.httpd.server_close()


def start_moto() -> tuple:
    """A moto S3 API server on 127.0.0.1 (its standalone server, as s3fs's own tests use) and
    the environment that points boto at it: (process, endpoint, env)."""
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    endpoint = f"http://127.0.0.1:{port}"
    env = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": endpoint}
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), 0.5).close()
            return proc, endpoint, env
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("moto's server did not start")


def env_set(env: dict):
    """A context manager setting ``env`` in os.environ."""
    import contextlib

    @contextlib.contextmanager
    def cm():
        old = {k: os.environ.get(k) for k in env}
        os.environ.update(env)
        try:
            yield
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    return cm()
