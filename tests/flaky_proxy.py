"""A TCP proxy on 127.0.0.1 that fails as a replica does: it drops connections, resets the
open ones, and closes its port for a while (tests of the clients' retries)."""

from __future__ import annotations

import socket
import struct
import threading

from tests.conftest import free_port


def _reset(conn: socket.socket) -> None:
    """Close with an RST (SO_LINGER 0), as a killed process's sockets do, not a FIN."""
    try:
        conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    except OSError:
        pass
    conn.close()


class FlakyProxy:
    """Forwards ``127.0.0.1:port`` to ``127.0.0.1:upstream_port``, byte for byte (HTTP and
    gRPC alike); ``accepted`` counts the connections it took."""

    def __init__(self, upstream_port: int):
        self.port, self.upstream_port = free_port(), upstream_port
        self.accepted = 0
        self._drop, self._drop_how = 0, "close"
        self._lock = threading.Lock()
        self._open: set[socket.socket] = set()
        self._listener: socket.socket | None = None
        self._running = threading.Event()
        self.open_port()

    @property
    def url(self) -> str:
        """The proxy as an HTTP base URL."""
        return f"http://127.0.0.1:{self.port}"

    @property
    def target(self) -> str:
        """The proxy as a gRPC target."""
        return f"127.0.0.1:{self.port}"

    def open_port(self) -> None:
        """Listen (again) on the proxy's port."""
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._listener.settimeout(0.05)  # the accept loop checks whether to stop this often
        self._running.set()
        threading.Thread(target=self._accept, args=(self._listener,), daemon=True).start()

    def close_port(self) -> None:
        """Stop listening (connections are refused) and reset the open connections."""
        self._running.clear()
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        self.reset_connections()

    def reset_connections(self) -> None:
        """Reset every open connection, both sides."""
        with self._lock:
            conns, self._open = self._open, set()
        for conn in conns:
            _reset(conn)

    def drop_next(self, count: int, how: str = "close") -> None:
        """Take the next ``count`` connections and close them at once (``how``: "close"
        sends a FIN, "reset" an RST) without forwarding a byte."""
        with self._lock:
            self._drop, self._drop_how = count, how

    def close(self) -> None:
        """Stop everything."""
        self.close_port()

    def _accept(self, listener: socket.socket) -> None:
        while self._running.is_set():
            try:
                client, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            client.settimeout(None)
            with self._lock:
                self.accepted += 1
                drop, how = self._drop > 0, self._drop_how
                self._drop -= drop
            if drop:
                _reset(client) if how == "reset" else client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.upstream_port))
            except OSError:
                _reset(client)
                continue
            with self._lock:
                self._open.update((client, upstream))
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        # One side is done: so is the connection (no half-open connections to keep track of).
        with self._lock:
            self._open.difference_update((src, dst))
        for conn in (src, dst):
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            conn.close()
