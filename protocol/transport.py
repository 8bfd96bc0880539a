"""Bytes between processes: a Zenoh session, or an in-process hub with the same behaviour.

Processes talk to a `Transport`, never to zenoh directly, so the serial mode and the unit
tests run the same process code over `InMemoryTransport`.

Threading: subscriber, queryable and liveliness callbacks run on the transport's own thread
(zenoh's runtime, or the hub's dispatcher), never on the caller's. Keep them short and
hand work to your loop through a queue (`messages.Inbox.on_sample` does exactly that).
An exception raised by a callback is logged and swallowed: it never kills the transport.

Topology (zenoh >= 1.9 with gossip and multicast scouting off): a peer does not relay
between two other peers. Either one session listens in `router` mode and the others
connect to it in `client` mode (`ppor hub`, `ppor run`: the router relays puts, queries
and liveliness between its clients; clients reconnect by themselves when it restarts, but
cannot open while it is down), or a peer listens for clients (the older star), or every
peer connects to every listener.
"""

from __future__ import annotations

import abc
import functools
import json
import logging
import queue
import re
import socket
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

import zenoh

log = logging.getLogger("ppor.protocol.transport")

SampleCallback = Callable[[str, bytes], None]
QueryHandler = Callable[[bytes], "bytes | None"]
TokenCallback = Callable[[str, bool], None]

DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("peer", "client", "router")

# Every file a zenoh config can name for TLS or authentication (zenoh 1.x keys). Zenoh
# reports a missing one without its name, and a client or peer only retries, so they are
# checked here first.
CREDENTIAL_FILES = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
)


class TransportError(RuntimeError):
    """The transport is closed, or zenoh refused an operation (bad key, bad config)."""


class Declaration:
    """Handle of a subscription, queryable or token; `close()` undeclares it (idempotent)."""

    def __init__(self, undeclare: Callable[[], None], what: str = "") -> None:
        self._undeclare: Callable[[], None] | None = undeclare
        self.what = what
        self._lock = threading.Lock()

    @property
    def closed(self) -> bool:
        """Whether it was undeclared."""
        return self._undeclare is None

    def close(self) -> None:
        """Undeclare; later calls do nothing."""
        with self._lock:
            undeclare, self._undeclare = self._undeclare, None
        if undeclare is not None:
            try:
                undeclare()
            except Exception as e:  # e.g. the session closed first
                log.debug("undeclare %s: %s", self.what, e)

    def __enter__(self) -> Declaration:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Transport(abc.ABC):
    """Publish/subscribe, query/reply and liveliness over key expressions, bytes only."""

    def __init__(self) -> None:
        self._decls: list[Declaration] = []
        self._decl_lock = threading.Lock()
        self._closed = False

    @property
    def closed(self) -> bool:
        """Whether `close()` was called."""
        return self._closed

    def _ensure_open(self) -> None:
        if self._closed:
            raise TransportError("transport is closed")

    def _track(self, d: Declaration) -> Declaration:
        with self._decl_lock:
            self._decls = [x for x in self._decls if not x.closed]
            self._decls.append(d)
        return d

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        """Send `payload` to every subscriber matching `key`; never waits for them.

        `block=False` lets zenoh drop the sample under congestion instead of stalling the
        caller (right for a real-time loop whose data is resent anyway); `block=True`
        makes the put wait for queue space (weights, control).
        """

    @abc.abstractmethod
    def subscribe(self, key: str, callback: SampleCallback) -> Declaration:
        """Call `callback(key, payload)` on the transport's thread for each matching sample."""

    @abc.abstractmethod
    def queryable(self, key: str, handler: QueryHandler) -> Declaration:
        """Answer `get`s on `key` with `handler(request) -> reply` (None: no reply).

        The handler runs on the transport's thread; if it raises, the caller's get sees None.
        """

    @abc.abstractmethod
    def get(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> bytes | None:
        """Query `key`: the first reply's bytes, or None on timeout, error or no queryable."""

    @abc.abstractmethod
    def declare_token(self, key: str) -> Declaration:
        """Declare a liveliness token; it disappears on `close()` or when this process dies."""

    @abc.abstractmethod
    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        """Keys of the live tokens matching `key` now (sorted)."""

    @abc.abstractmethod
    def watch_tokens(
        self, key: str, callback: TokenCallback, *, history: bool = True
    ) -> Declaration:
        """Call `callback(token_key, alive)` when a matching token appears or vanishes.

        With `history`, tokens already alive are reported first.
        """

    def close(self) -> None:
        """Undeclare everything and release the connection; later calls do nothing."""
        if self._closed:
            return
        self._closed = True
        with self._decl_lock:
            decls, self._decls = self._decls, []
        for d in reversed(decls):
            d.close()
        self._close_impl()

    def _close_impl(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release what the subclass holds beyond its declarations."""

    def __enter__(self) -> Transport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _safe(fn: Callable[..., Any], what: str) -> Callable[..., None]:
    """Wrap a user callback so an exception is logged instead of unwinding into zenoh."""

    def run(*args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("callback for %s raised; ignored", what)

    return run


# --------------------------------------------------------------------------------------
# zenoh


SCOUTING_KEYS = ("scouting/multicast/enabled", "scouting/gossip/enabled")


def make_config(
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | None = None,
    *,
    mode: str | None = None,
) -> zenoh.Config:
    """The session config: safe loopback defaults, or the user's file.

    Without `config_file`: `mode` (peer by default), multicast and gossip scouting off,
    listen on `listen` (default: `DEFAULT_ENDPOINT` when nothing is given to connect to,
    none otherwise), connect to `connect`. Never zenoh's own default, which listens on
    every interface and scouts by multicast. With `config_file` (routers, TLS, auth), only
    endpoints given explicitly here are added on top of it, and `mode` only when given.
    Nothing scouts unless the file says so: a file that leaves `scouting.multicast.enabled`
    or `scouting.gossip.enabled` unset gets it off, not zenoh's default (on).

    A router (`mode="router"`) must listen on explicit addresses: zenoh's router default,
    and `0.0.0.0` or `[::]`, listen on every interface, so they are refused.
    """
    if mode is not None and mode not in MODES:
        raise TransportError(f"zenoh mode {mode!r} must be one of {MODES}")
    in_file = config_file is not None  # an error's line and column are the file's
    try:
        if config_file is not None:
            cfg = zenoh.Config.from_file(config_file)
            in_file = False
            for key in SCOUTING_KEYS:
                if json.loads(cfg.get_json(key)) is None:  # unset: zenoh would scout
                    cfg.insert_json5(key, "false")
            if mode is not None:
                cfg.insert_json5("mode", json.dumps(mode))
        else:
            mode = mode or "peer"
            cfg = zenoh.Config()
            cfg.insert_json5("mode", json.dumps(mode))
            for key in SCOUTING_KEYS:
                cfg.insert_json5(key, "false")
            if listen is None:
                listen = [DEFAULT_ENDPOINT] if not connect and mode != "client" else []
            if connect is None:
                connect = []
        if listen is not None:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    except zenoh.ZError as e:
        where = f" in {config_file}" if config_file else ""
        raise TransportError(f"bad zenoh config{where}: {zenoh_reason(e, locate=in_file)}") from e
    endpoints = listen_endpoints(cfg)
    if len(set(endpoints)) < len(endpoints):
        # a file written for a hub at 127.0.0.1 names it twice: zenoh would bind it twice
        # and fail with "address in use" while nothing else listens there
        unique = list(dict.fromkeys(endpoints))
        cfg.insert_json5("listen/endpoints", json.dumps(unique))
    unreadable = unreadable_credential_files(cfg)
    if unreadable:
        raise TransportError(
            f"bad zenoh config in {config_file}: cannot read {'; '.join(unreadable)}"
            " (docs/two-machines.md says how to make the certificates and the password file)"
        )
    if mode == "router":
        endpoints = listen_endpoints(cfg)
        wild = [ep for ep in endpoints if re.search(r"/(0\.0\.0\.0|\[::\]):", ep)]
        if not endpoints or wild:
            where = f" in {config_file}" if config_file else ""
            raise TransportError(
                f"bad zenoh config{where}: a router must listen on explicit addresses, not "
                f"{', '.join(wild) or 'zenoh defaults'} (every interface); set listen.endpoints"
                " or pass --listen"
            )
    return cfg


def unreadable_credential_files(cfg: zenoh.Config) -> list[str]:
    """`key path (why)` for each certificate, key or password file `cfg` names but this
    process cannot read (paths relative to the working directory, as zenoh reads them)."""
    out = []
    for key in CREDENTIAL_FILES:
        path = json.loads(cfg.get_json(key))
        if not isinstance(path, str):
            continue
        try:
            with open(path, "rb"):
                pass
        except OSError as e:
            why = (e.strerror or type(e).__name__).lower()
            out.append(f"{key.replace('/', '.')} {path} ({why})")
    return out


def uses_credentials(cfg: zenoh.Config) -> bool:
    """Whether `cfg` sets TLS certificates or user/password or public-key authentication."""
    return any(json.loads(cfg.get_json(key)) is not None for key in CREDENTIAL_FILES) or (
        json.loads(cfg.get_json("transport/auth/usrpwd/user")) is not None
    )


def listen_endpoints(cfg: zenoh.Config) -> list[str]:
    """The endpoints `cfg` listens on; [] where it leaves them to zenoh's per-mode default."""
    value = json.loads(cfg.get_json("listen/endpoints"))
    return [str(ep) for ep in value] if isinstance(value, list) else []


def zenoh_reason(e: BaseException, *, locate: bool = False) -> str:
    """zenoh's error text on one line, without the Rust source locations it appends
    (`at /…/x.rs:12.`) and without the Rust debug form around a config error's message
    (`Json5Err(Message { msg: "…", location: … })`, or a syntax error's caret drawing):
    the message, and with `locate` (the error is a config file's) where zenoh says."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(e)).strip()
    debug = re.search(
        r'Message \{ msg: "(.*?)", location: (?:Some\(Location \{ line: (\d+), column: (\d+))?',
        text,
    )
    syntax = re.search(r"-->\s*(\d+):(\d+)\s.*=\s*(.+)$", text, re.DOTALL)
    if debug:
        msg, line, column = debug.groups()
    elif syntax:
        line, column, msg = syntax.groups()
    else:
        return " ".join(text.split())
    where = f" (line {line}, column {column})" if line and locate else ""
    return " ".join(msg.split()) + where


class ZenohTransport(Transport):
    """A `Transport` over one zenoh session."""

    def __init__(self, session: zenoh.Session) -> None:
        super().__init__()
        self.session = session

    @classmethod
    def open(
        cls,
        listen: Sequence[str] | None = None,
        connect: Sequence[str] | None = None,
        config_file: str | None = None,
        *,
        mode: str | None = None,
    ) -> ZenohTransport:
        """Open a session (see `make_config` for the defaults); TransportError if it fails."""
        cfg = make_config(listen, connect, config_file, mode=mode)
        try:
            return cls(zenoh.open(cfg))
        except zenoh.ZError as e:
            why = zenoh_reason(e)
            eps = listen_endpoints(cfg)
            if "in use" in why.lower() and not any(ep in why for ep in eps):
                why += f" (listening on {', '.join(eps) or 'nothing'})"  # which one failed
            if "Unable to connect" in why and uses_credentials(cfg):
                # zenoh says nothing else when the hub refuses a certificate or password
                why += " (or the hub refused this config's certificate, user or password)"
            raise TransportError(f"cannot open zenoh session: {why}") from e

    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        self._ensure_open()
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        try:
            self.session.put(key, payload, congestion_control=cc)
        except zenoh.ZError as e:
            raise TransportError(f"publish on {key}: {e}") from e

    def subscribe(self, key: str, callback: SampleCallback) -> Declaration:
        self._ensure_open()
        cb = _safe(callback, key)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                cb(str(sample.key_expr), sample.payload.to_bytes())

        try:
            sub = self.session.declare_subscriber(key, on_sample)
        except zenoh.ZError as e:
            raise TransportError(f"subscribe {key}: {e}") from e
        return self._track(Declaration(sub.undeclare, f"subscriber {key}"))

    def queryable(self, key: str, handler: QueryHandler) -> Declaration:
        self._ensure_open()

        def on_query(query: zenoh.Query) -> None:
            try:
                request = query.payload.to_bytes() if query.payload is not None else b""
                reply = handler(request)
                if reply is not None:
                    query.reply(query.key_expr, reply)
            except Exception as e:
                log.exception("queryable %s: handler raised", key)
                try:
                    query.reply_err(f"{type(e).__name__}: {e}".encode())
                except Exception:
                    pass
            finally:
                query.drop()  # finalise now: the querier stops waiting

        try:
            q = self.session.declare_queryable(key, on_query, complete=True)
        except zenoh.ZError as e:
            raise TransportError(f"queryable {key}: {e}") from e
        return self._track(Declaration(q.undeclare, f"queryable {key}"))

    def get(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> bytes | None:
        self._ensure_open()
        try:
            replies = self.session.get(
                key,
                payload=payload if payload else None,
                timeout=timeout,
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes()
                log.debug("get %s: error reply %s", key, reply.err.payload.to_bytes()[:200])
        except zenoh.ZError as e:
            raise TransportError(f"get {key}: {e}") from e
        return None

    def declare_token(self, key: str) -> Declaration:
        self._ensure_open()
        try:
            tok = self.session.liveliness().declare_token(key)
        except zenoh.ZError as e:
            raise TransportError(f"token {key}: {e}") from e
        return self._track(Declaration(tok.undeclare, f"token {key}"))

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        self._ensure_open()
        try:
            replies = self.session.liveliness().get(key, timeout=timeout)
            return sorted({str(r.ok.key_expr) for r in replies if r.ok is not None})
        except zenoh.ZError as e:
            raise TransportError(f"live tokens {key}: {e}") from e

    def watch_tokens(
        self, key: str, callback: TokenCallback, *, history: bool = True
    ) -> Declaration:
        self._ensure_open()
        cb = _safe(callback, key)

        def on_sample(sample: zenoh.Sample) -> None:
            cb(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        try:
            sub = self.session.liveliness().declare_subscriber(key, on_sample, history=history)
        except zenoh.ZError as e:
            raise TransportError(f"watch tokens {key}: {e}") from e
        return self._track(Declaration(sub.undeclare, f"token watch {key}"))

    def _close_impl(self) -> None:
        try:
            self.session.close()
        except zenoh.ZError as e:
            log.debug("closing zenoh session: %s", e)


# --------------------------------------------------------------------------------------
# in-memory


@functools.lru_cache(maxsize=4096)
def _keyexpr(key: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(key)
    except zenoh.ZError as e:
        raise TransportError(f"invalid key expression {key!r}: {e}") from e


@functools.lru_cache(maxsize=16384)
def intersects(a: str, b: str) -> bool:
    """Zenoh's own key-expression intersection (`*`, `**`, ...), so both transports agree."""
    return _keyexpr(a).intersects(_keyexpr(b))


class InMemoryHub:
    """The shared 'network' of several `InMemoryTransport`s in one process.

    By default callbacks run on one dispatcher thread (FIFO, like zenoh's per-publisher
    order) and query handlers on a small pool, so a callback may publish or query without
    deadlocking. `synchronous=True` runs everything inline on the caller's thread, which
    makes a single-threaded serial run fully deterministic.
    """

    def __init__(self, *, synchronous: bool = False) -> None:
        self.synchronous = synchronous
        self._lock = threading.RLock()
        self._subs: list[tuple[str, SampleCallback, Declaration]] = []
        self._queryables: list[tuple[str, QueryHandler, Declaration]] = []
        self._tokens: list[tuple[str, Declaration]] = []
        self._watchers: list[tuple[str, TokenCallback, Declaration]] = []
        self._work: queue.Queue[Callable[[], None] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._idle = threading.Condition()
        self._pending = 0

    def transport(self) -> InMemoryTransport:
        """A new endpoint on this hub (one per simulated process)."""
        return InMemoryTransport(self)

    # delivery -------------------------------------------------------------------------

    def _dispatch(self, fn: Callable[[], None]) -> None:
        if self.synchronous:
            fn()
            return
        with self._idle:
            self._pending += 1
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._run, name="ppor-inmemory-hub", daemon=True
                )
                self._thread.start()
        self._work.put(fn)

    def _run(self) -> None:
        while True:
            fn = self._work.get()
            if fn is None:
                return
            try:
                fn()
            finally:
                with self._idle:
                    self._pending -= 1
                    self._idle.notify_all()

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until every sample published so far was delivered; False on timeout."""
        with self._idle:
            return self._idle.wait_for(lambda: self._pending == 0, timeout)

    def close(self) -> None:
        """Stop the dispatcher thread and the query pool."""
        if self._thread is not None:
            self._work.put(None)
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None

    # operations -------------------------------------------------------------------------

    def publish(self, key: str, payload: bytes) -> None:
        _keyexpr(key)
        with self._lock:
            targets = [cb for k, cb, d in self._subs if not d.closed and intersects(k, key)]
        for cb in targets:
            self._dispatch(functools.partial(cb, key, payload))

    def get(self, key: str, payload: bytes, timeout: float) -> bytes | None:
        _keyexpr(key)
        with self._lock:
            handlers = [h for k, h, d in self._queryables if not d.closed and intersects(k, key)]
        if not handlers:
            return None
        handler = handlers[0]
        if self.synchronous:
            return self._answer(handler, key, payload)
        with self._lock:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(4, thread_name_prefix="ppor-inmemory-query")
            fut = self._pool.submit(self._answer, handler, key, payload)
        try:
            return fut.result(timeout)
        except FutureTimeout:
            return None

    @staticmethod
    def _answer(handler: QueryHandler, key: str, payload: bytes) -> bytes | None:
        try:
            reply = handler(payload)
        except Exception:
            log.exception("queryable %s: handler raised", key)
            return None
        return None if reply is None else bytes(reply)

    def _notify_token(self, key: str, alive: bool) -> None:
        with self._lock:
            targets = [cb for k, cb, d in self._watchers if not d.closed and intersects(k, key)]
        for cb in targets:
            self._dispatch(functools.partial(cb, key, alive))

    def add(self, table: str, entry: tuple[Any, ...]) -> None:
        with self._lock:
            getattr(self, table).append(entry)

    def remove(self, table: str, decl: Declaration) -> None:
        with self._lock:
            setattr(self, table, [e for e in getattr(self, table) if e[-1] is not decl])

    def tokens(self, key: str) -> list[str]:
        with self._lock:
            return sorted({k for k, d in self._tokens if not d.closed and intersects(k, key)})


class InMemoryTransport(Transport):
    """A `Transport` on an `InMemoryHub`: same semantics as zenoh, no sockets."""

    def __init__(self, hub: InMemoryHub) -> None:
        super().__init__()
        self.hub = hub

    def publish(self, key: str, payload: bytes, *, block: bool = False) -> None:
        self._ensure_open()
        self.hub.publish(key, bytes(payload))

    def _declare(self, table: str, entry: tuple[Any, ...], what: str) -> Declaration:
        holder: list[Declaration] = []
        d = Declaration(lambda: self.hub.remove(table, holder[0]), what)
        holder.append(d)
        self.hub.add(table, (*entry, d))
        return self._track(d)

    def subscribe(self, key: str, callback: SampleCallback) -> Declaration:
        self._ensure_open()
        _keyexpr(key)
        return self._declare("_subs", (key, _safe(callback, key)), f"subscriber {key}")

    def queryable(self, key: str, handler: QueryHandler) -> Declaration:
        self._ensure_open()
        _keyexpr(key)
        return self._declare("_queryables", (key, handler), f"queryable {key}")

    def get(self, key: str, payload: bytes = b"", timeout: float = 1.0) -> bytes | None:
        self._ensure_open()
        return self.hub.get(key, bytes(payload), timeout)

    def declare_token(self, key: str) -> Declaration:
        self._ensure_open()
        _keyexpr(key)
        hub = self.hub
        holder: list[Declaration] = []

        def undeclare() -> None:
            hub.remove("_tokens", holder[0])
            if not hub.tokens(key):
                hub._notify_token(key, False)

        d = Declaration(undeclare, f"token {key}")
        holder.append(d)
        already = bool(hub.tokens(key))
        hub.add("_tokens", (key, d))
        if not already:
            hub._notify_token(key, True)
        return self._track(d)

    def live_tokens(self, key: str, timeout: float = 1.0) -> list[str]:
        self._ensure_open()
        _keyexpr(key)
        return self.hub.tokens(key)

    def watch_tokens(
        self, key: str, callback: TokenCallback, *, history: bool = True
    ) -> Declaration:
        self._ensure_open()
        _keyexpr(key)
        cb = _safe(callback, key)
        d = self._declare("_watchers", (key, cb), f"token watch {key}")
        if history:
            for k in self.hub.tokens(key):
                self.hub._dispatch(functools.partial(cb, k, True))
        return d


# --------------------------------------------------------------------------------------
# helpers


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for tests; another process may take it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int) -> str:
    """`tcp/127.0.0.1:<port>`."""
    return f"tcp/127.0.0.1:{port}"
