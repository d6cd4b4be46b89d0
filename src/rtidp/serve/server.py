"""The websocket policy server: sessions, authentication, a health check, micro-batching and graceful shutdown.

Built on `websockets` (asyncio). Each connection is a Session (rtidp.serve.session); predictions run on one inference
thread, never on the event loop, so a slow prediction delays no other connection's handshake, health check or error
reply; queued requests are denoised together, warm predictions before episode starts (full denoises), and between
an episode start's denoising steps (Scheduler). The handshake is checked before any policy work: GET /healthz answers 200, and with an API key every other
request needs `Authorization: Api-Key <key>` (compared in constant time) or is answered 401.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import logging
import socket
import threading
import time
from collections import deque
from concurrent.futures import Future
from dataclasses import dataclass
from http import HTTPStatus
from typing import TYPE_CHECKING, Any, Awaitable, Callable

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request as HttpRequest
from websockets.http11 import Response

from rtidp.sampling.base import pausing
from rtidp.serve.batch import run_batch
from rtidp.serve.session import Request, RequestError, Session, metadata, parse_request
from rtidp.serve.wire import WireError, pack, unpack
from rtidp.validate import finite_nonneg, limited_int, nonneg_int, positive_int

if TYPE_CHECKING:
    from rtidp.control.controller import RTIController
    from rtidp.model.policy import DiffusionPolicy

log = logging.getLogger(__name__)
HEALTH_PATH = "/healthz"


def is_loopback(host: str) -> bool:
    """Every address `host` names is a loopback one (127.0.0.0/8, ::1)."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


def default_max_message_bytes(ctl: "RTIController") -> int:
    """Room for a full window of float64 observations four times over, at least 64 KiB."""
    return max(1 << 16, 4 * ctl.n_obs_steps * int(ctl.obs_dim) * 8)


@dataclass(frozen=True)
class ServeConfig:
    """Where and how a policy is served. api_key None: no authentication, which only a loopback host allows.
    Requests queued while the inference thread is busy are denoised as one batch of at most max_batch (1: each
    alone); batch_window_ms > 0 also waits that long after a request arrives for others to join it. max_message_bytes None: default_max_message_bytes of the policy."""

    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    seed: int = 0
    batch_window_ms: float = 0.0
    max_batch: int = 16
    max_message_bytes: int | None = None

    def __post_init__(self) -> None:
        nonneg_int("port (--port)", self.port)
        if self.port > 65535:
            raise ValueError(f"port (--port) must be in [0, 65535], got {self.port}")
        nonneg_int("seed (--seed)", self.seed)
        finite_nonneg("batch_window_ms (--batch-window-ms)", self.batch_window_ms)
        limited_int("max_batch (--max-batch)", self.max_batch, "batch")
        if self.max_message_bytes is not None:
            positive_int("max_message_bytes (--max-message-bytes)", self.max_message_bytes)
        if self.api_key is not None and (not self.api_key or any(c.isspace() for c in self.api_key)):
            raise ValueError("the API key must be non-empty, without spaces or newlines")
        if self.api_key is None and not is_loopback(self.host):
            raise ValueError(f"refusing to serve on {self.host} without an API key: give --api-key-file (or set "
                             "RTIDP_API_KEY), or bind a loopback address such as 127.0.0.1")


def _reason(text: str) -> str:
    """A close reason within the protocol's 123 bytes."""
    return text.encode()[:120].decode(errors="ignore")


WARM, FIRST = 0, 1
"""Priorities on the inference thread: warm predictions (robots moving) before an episode's first, a full denoise
(its robot waits at rest)."""

Job = tuple[Session, Request, Future]


def priority(session: Session, req: Request) -> int:
    return FIRST if req.reset or session.fresh else WARM


class Scheduler:
    """The one thread predictions run on. Warm requests go first: when the thread is free it takes every queued one
    (at most max_batch; with window_s > 0 it first waits up to window_s after the oldest arrived for more) and
    denoises them as one batch (rtidp.serve.batch). Episode starts (full denoises) run one at a time, so robots that
    start together are spread out rather than synchronised into bursts; warm requests that arrive meanwhile are served
    between its denoising steps (rtidp.sampling.base.between_steps): a robot in motion waits for one step of a full
    denoise, not all of it."""

    def __init__(self, window_s: float = 0.0, max_batch: int = 16) -> None:
        self.window_s, self.max_batch = window_s, max_batch
        self.cond = threading.Condition()
        self.queues: dict[int, deque[tuple[Job, float]]] = {WARM: deque(), FIRST: deque()}
        self.closing = False
        self.thread = threading.Thread(target=self._work, name="rtidp-infer", daemon=True)
        self.thread.start()

    def put(self, session: Session, req: Request) -> Future:
        """Queue one request (from any thread); its reply (or error) as a concurrent future."""
        fut: Future = Future()
        with self.cond:
            if self.closing:
                raise RuntimeError("the server is shutting down")
            self.queues[priority(session, req)].append(((session, req, fut), time.monotonic()))
            self.cond.notify()
        return fut

    async def submit(self, session: Session, req: Request) -> dict:
        return await asyncio.wrap_future(self.put(session, req))

    def _take(self, prio: int) -> list[Job]:
        q = self.queues[prio]
        return [q.popleft()[0] for _ in range(min(len(q), self.max_batch))]

    def _next(self) -> tuple[int, list[Job]] | None:
        """The next batch to run (under the lock), None once closing with nothing queued."""
        with self.cond:
            while not (self.queues[WARM] or self.queues[FIRST]):
                if self.closing:
                    return None
                self.cond.wait()
            prio = WARM if self.queues[WARM] else FIRST
            if self.window_s > 0:
                deadline = self.queues[prio][0][1] + self.window_s
                while len(self.queues[prio]) < self.max_batch and not self.closing:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self.cond.wait(left)
                prio = WARM if self.queues[WARM] else FIRST  # a warm request that came meanwhile goes first
            return prio, self._take(prio) if prio == WARM else [self.queues[FIRST].popleft()[0]]

    def _work(self) -> None:
        while (batch := self._next()) is not None:
            prio, jobs = batch
            if prio == FIRST:
                with pausing(self._warm_between_steps):
                    self._run(jobs)
            else:
                self._run(jobs)
            del batch, jobs  # a finished batch holds no session alive while the thread waits for the next

    def _warm_between_steps(self) -> None:
        with self.cond:
            jobs = self._take(WARM)
        if jobs:
            self._run(jobs)

    @staticmethod
    def _run(jobs: list[Job]) -> None:
        try:
            results: list[Any] = run_batch([(s, r) for s, r, _ in jobs])
        except BaseException as e:  # noqa: BLE001 - handed to the requests' handlers
            results = [e] * len(jobs)
        for (_, _, fut), r in zip(jobs, results):
            if not fut.set_running_or_notify_cancel():
                continue
            if isinstance(r, BaseException):
                fut.set_exception(r)
            else:
                fut.set_result(r)

    def shutdown(self) -> None:
        """Finish every queued request, then stop."""
        with self.cond:
            self.closing = True
            self.cond.notify()
        self.thread.join()


class PolicyServer:
    """Serves `proto`'s policy (a controller from RTIController.from_policy: its network, samplers and sampler spec);
    each connection gets a Session of its own, seeded with cfg.seed."""

    def __init__(self, policy: "DiffusionPolicy", proto: "RTIController", cfg: ServeConfig) -> None:
        self.cfg = cfg
        self.proto = proto
        self.max_message_bytes = cfg.max_message_bytes or default_max_message_bytes(proto)
        self.meta = metadata(policy, proto, self.max_message_bytes, cfg.batch_window_ms)
        self._meta_frame = pack(self.meta)
        self.sessions: dict[int, Session] = {}  # the open connections' sessions
        self.opened = 0  # sessions ever opened (a refused handshake opens none)
        self.scheduler: Scheduler | None = None  # started by serve()
        self.port: int | None = None
        self._expected = None if cfg.api_key is None else f"Api-Key {cfg.api_key}".encode()

    def warm_up(self) -> float:
        """An episode start and a warm start on a throwaway session (zero observations), so that the first client
        does not wait for the backend's graphs to be built or loaded; the seconds it took."""
        import time

        import torch

        t0 = time.perf_counter()
        session = Session(self.proto, self.cfg.seed)
        obs = torch.zeros(1, int(self.proto.obs_dim))
        session.step(Request(obs, reset=True))
        session.step(Request(obs))
        return time.perf_counter() - t0

    # ----- handshake -----
    def process_request(self, connection: ServerConnection, request: HttpRequest) -> Response | None:
        """Health check and authentication, before the websocket handshake and before any policy work."""
        if request.path.split("?", 1)[0] == HEALTH_PATH:
            return connection.respond(HTTPStatus.OK, "ok\n")
        if self._expected is not None:
            given = request.headers.get_all("Authorization")
            ok = len(given) == 1 and hmac.compare_digest(given[0].encode(), self._expected)
            if not ok:
                log.info("refused a connection from %s: missing or wrong API key", connection.remote_address)
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key: send "
                                          "'Authorization: Api-Key <key>'\n")
        return None

    # ----- a connection -----
    async def infer(self, session: Session, req: Request) -> dict:
        return await self.scheduler.submit(session, req)  # type: ignore[union-attr]

    async def handler(self, conn: ServerConnection) -> None:
        self.opened += 1
        sid = self.opened
        session = Session(self.proto, self.cfg.seed)
        self.sessions[sid] = session
        log.debug("session %d opened from %s", sid, conn.remote_address)
        try:
            await conn.send(self._meta_frame)
            while True:
                message = await conn.recv()
                received = time.perf_counter()
                if isinstance(message, str):
                    await conn.close(CloseCode.UNSUPPORTED_DATA, "requests are binary msgpack frames, not text")
                    return
                try:
                    req = parse_request(unpack(message), session.ctl)
                    session.check(req)
                except WireError as e:
                    await conn.close(CloseCode.INVALID_DATA, _reason(f"undecodable frame: {e}"))
                    return
                except (RequestError, ValueError) as e:
                    await conn.send(f"bad request: {e}")
                    continue
                try:
                    reply = await self.infer(session, req)
                except (ValueError, FloatingPointError) as e:
                    await conn.send(f"error: {e}")
                    continue
                reply["server_timing"]["total_ms"] = 1000.0 * (time.perf_counter() - received)
                await conn.send(pack(reply))
        except ConnectionClosed:
            pass
        except Exception:  # noqa: BLE001 - one connection's fault ends that connection, not the server
            log.exception("session %d failed", sid)
            await conn.close(CloseCode.INTERNAL_ERROR, "internal server error")
        finally:
            self.sessions.pop(sid, None)
            log.debug("session %d closed", sid)

    # ----- the server -----
    async def serve(self, stop: Awaitable[Any], ready: Callable[[int], None] | None = None) -> None:
        """Serve until `stop` completes, then send every client a close frame (1001, going away), wait for the
        connections and the inference thread to finish."""
        self.scheduler = Scheduler(self.cfg.batch_window_ms / 1000.0, self.cfg.max_batch)
        try:
            try:
                server = await serve(self.handler, self.cfg.host, self.cfg.port, process_request=self.process_request,
                                     max_size=self.max_message_bytes, compression=None)
            except OSError as e:
                raise ValueError(f"cannot listen on {self.cfg.host}:{self.cfg.port}: {e.strerror or e}") from None
            try:
                self.port = next(iter(server.sockets)).getsockname()[1]
                if ready is not None:
                    ready(self.port)
                await stop
            finally:
                server.close()  # close frames (1001) to every client
                await server.wait_closed()
        finally:
            self.scheduler.shutdown()


def run_server(server: PolicyServer, announce: Callable[[int], None] | None = None) -> int:
    """Serve until SIGTERM or SIGINT, then shut down gracefully; the exit status (0)."""
    import signal

    async def main() -> None:
        loop = asyncio.get_running_loop()
        stop: asyncio.Future = loop.create_future()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, lambda s=sig: stop.done() or stop.set_result(s))
        await server.serve(stop, announce)
        log.info("stopped (%s): sent close frames to every client", signal.Signals(stop.result()).name)

    asyncio.run(main())
    return 0
