"""A stage worker: reads its stage's Redis streams, runs the stage object, commits the output.

Stateless stages (pose, render) share one stream through a consumer group; entries of a dead
consumer are reclaimed with XAUTOCLAIM after ``claim_idle_ms``. Stateful stages (ik, geometry)
read partition streams they hold a lease on (fair share over the live workers); on taking a
partition they claim all its pending entries at once, so a crashed owner's in-flight frames are
continued by the new owner from the session state in Redis. Within a session, frames are
processed strictly in sequence order (out-of-order arrivals wait in a stash, unacknowledged).
Errors never crash the worker: a failing frame becomes a FrameError that travels down the
pipeline (so later stages keep their sequence) and ends up as that frame's result; an entry whose
processing began more than ``max_deliveries`` times (workers died on it) goes to the dead-letter stream.
Those starts are counted in Redis (``RedisBus.begin_attempt``), not read from the stream's delivery
count, which also grows each time a partition changes hands.

Live before batch: every stream has a live twin (``transport.LIVE``). A worker processes the live entries of a
read first, and before each batch (upload) entry it serves whatever live entries have arrived meanwhile;
while live sessions are active anywhere in the pipeline (``ea:live:active``) it also pauses after each batch
entry for ``batch_yield`` times that entry's processing time, serving live entries as they come, so that
batch work takes at most 1 / (1 + batch_yield) of a worker's time (the stages share CPUs).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TypeVar

import redis
from google.protobuf.message import DecodeError
from prometheus_client import Counter, Gauge, Histogram

from egoavatar.errors import InvalidInputError, NotFoundError
from egoavatar.pipeline.messages import STAGE_ORDER, add_span, error_result, worker_id
from egoavatar.pipeline.stage import Stage
from egoavatar.pipeline.transport import Entry, LeaseLostError, RedisBus
from egoavatar.v1 import egoavatar_pb2 as pb

log = logging.getLogger("egoavatar.worker")
T = TypeVar("T")

FRAMES_IN = Counter("egoavatar_frames_in_total", "frames read", ["stage"])
FRAMES_OUT = Counter("egoavatar_frames_out_total", "frames committed", ["stage"])
FRAMES_DROPPED = Counter("egoavatar_frames_dropped_total", "live frames dropped as stale", ["stage"])
FRAME_ERRORS = Counter("egoavatar_frame_errors_total", "frames that failed", ["stage", "code"])
STAGE_LATENCY = Histogram("egoavatar_stage_seconds", "stage processing time", ["stage"],
                          buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5))
STREAM_LAG = Gauge("egoavatar_stream_lag", "entries not yet acknowledged", ["stage"])
PARTITIONS = Gauge("egoavatar_partitions_owned", "partitions leased by this worker", ["stage"])
RESETS = Counter("egoavatar_worker_resets_total", "times the worker dropped its in-memory view and restarted from "
                 "Redis (Redis unavailable, or an unexpected error in the worker itself)", ["stage", "reason"])


@dataclass
class WorkerConfig:
    batch: int = 16  # entries read per stream per step
    stateful_batch: int = 128  # the same for a partition stream: all a live session has waiting, to drop the older
    block_ms: int = 200
    claim_idle_ms: int = 5000
    max_deliveries: int = 3
    lease_ms: int = 3000
    live_max_age_s: float = 1.0  # live frames older than this on entering the pipeline are dropped
    gap_timeout_s: float = 30.0  # a stateful stage waits this long for a missing frame before skipping it
    live_gap_timeout_s: float = 1.0  # the same for a live session's frames (lost in a Redis restart, say)
    batch_yield: float = 9.0  # while live sessions are active: pause this many times a batch frame's work after it
    lag_every_s: float = 1.0  # how often the stream-lag gauge is refreshed (a Redis round trip over all the streams)


class StageWorker:
    def __init__(self, stage: Stage, bus: RedisBus, config: WorkerConfig | None = None, consumer: str | None = None):
        self.stage, self.bus, self.cfg = stage, bus, config or WorkerConfig()
        self.consumer = consumer or worker_id()
        self.stop = threading.Event()
        self.connected = False
        self.owned: set[int] = set()
        self.next_stage = self._next_stage()
        self._cache: dict[str, tuple[object, int]] = {}  # session -> (state, next seq) while owning it
        self._stash: dict[str, dict[int, Entry]] = defaultdict(dict)
        self._stash_since: dict[str, float] = {}
        self._last_claim = 0.0
        self._last_lag = -math.inf  # when the stream-lag gauge was last refreshed
        self._last_leases = -math.inf  # when this stateful worker last checked and rebalanced its partitions
        self._live_marked = 0.0  # when this worker last set ea:live:active
        self._live_seen = (0.0, False)  # (when ea:live:active was last read, its value)
        self._batch_pause_s = 0.0  # owed to live sessions after the last batch entry
        self._replay: set[int] = set()  # owned partitions whose pending entries must be read again
        self.resets = 0

    def _next_stage(self) -> str | None:
        if self.stage.name not in STAGE_ORDER:
            return None
        i = STAGE_ORDER.index(self.stage.name)
        return STAGE_ORDER[i + 1] if i + 1 < len(STAGE_ORDER) else None

    # ------------------------------------------------------------------ main loop
    def run(self) -> None:
        backoff = 0.1
        if self.stage.stateful:
            threading.Thread(target=self._keep_leases, name=f"{self.stage.name}-leases", daemon=True).start()
        while not self.stop.is_set():
            try:
                if not self.connected:
                    self.bus.r.ping()
                    self.bus.ensure_groups(self.stage.name)
                    self.connected, backoff = True, 0.1
                    log.info("connected", extra={"stage": self.stage.name})
                self.step()
                continue
            except (redis.ConnectionError, redis.TimeoutError) as exc:
                self._reset("redis")
                log.warning("redis unavailable, retrying in %.1fs: %s", backoff, exc)
            except Exception:  # a bug in the worker itself (stage errors are caught per frame): never die of it
                self._reset("error")
                log.exception("stage %s: worker step failed; starting over from Redis in %.1fs", self.stage.name, backoff)
            self.stop.wait(backoff)
            backoff = min(backoff * 2, 5.0)
        self.shutdown()

    def _reset(self, reason: str) -> None:
        """Forget the in-memory view (session cache, stash); what Redis holds is the truth. Stashed entries
        are pending on this consumer and ``>`` reads never return them again, so every owned partition's
        pending entries are replayed (as on a take-over); a stateless stage reclaims its own idle entries."""
        self.connected = False
        self._cache.clear()
        self._stash.clear()
        self._stash_since.clear()
        self._replay |= self.owned
        self.resets += 1
        RESETS.labels(self.stage.name, reason).inc()

    def shutdown(self) -> None:
        """Hand back partitions at once (their pending entries are claimed by the next owner)."""
        try:
            for p in list(self.owned):
                self.bus.release_lease(self.stage.name, p, self.consumer)
            self.owned.clear()
            if self.stage.stateful:
                self.bus.leave(self.stage.name, self.consumer)
        except redis.RedisError:
            pass

    def step(self) -> None:
        if self.stage.stateful:
            now = time.monotonic()
            # rebalancing partitions (and noticing a lost lease early) every lease_ms / 6 is prompt next to a lease's
            # expiry; the lease thread renews them, and every commit is fenced by the lease anyway
            if now - self._last_leases >= self.cfg.lease_ms / 6000:
                self._last_leases = now
                self._manage_leases()
            for p in sorted(self._replay & self.owned):
                self._take_over(p)
                self._replay.discard(p)
            self._replay &= self.owned
            live, batch = self.bus.stage_streams(self.stage.name, live=True), self.bus.stage_streams(self.stage.name)
            streams = [live[p] for p in sorted(self.owned)] + [batch[p] for p in sorted(self.owned)]
            if not streams:
                self.stop.wait(self.cfg.block_ms / 1000)
                return
            entries = self.bus.read(self.stage.name, self.consumer, streams, self.cfg.stateful_batch,
                                    self.cfg.block_ms)
            self._stateful_entries(entries)
            self._flush_gaps()
        else:
            now = time.monotonic()
            entries = []
            if now - self._last_claim > self.cfg.claim_idle_ms / 2000:
                self._last_claim = now
                for s in self.bus.all_streams(self.stage.name):
                    entries += self.bus.claim_idle(self.stage.name, self.consumer, s, self.cfg.claim_idle_ms)
            entries += self.bus.read(self.stage.name, self.consumer, self.bus.all_streams(self.stage.name),
                                     self.cfg.batch, self.cfg.block_ms)
            self._stateless_entries(entries)
        now = time.monotonic()
        if now - self._last_lag >= self.cfg.lag_every_s:  # a gauge for autoscaling: once a second is fresh enough
            self._last_lag = now
            STREAM_LAG.labels(self.stage.name).set(self.bus.lag(self.stage.name))

    def _stateless_entries(self, entries: list[Entry]) -> None:
        """Live entries first; before each batch entry, the live ones that arrived meanwhile."""
        entries = sorted(entries, key=lambda e: not self.bus.is_live(e.stream))  # stable: stream order kept
        for e, msg in self._drop_stale(entries):
            if self.bus.is_live(e.stream):
                self._handle(e, None, msg)
            else:
                self._batch_turn(partial(self._handle, e, None, msg))

    # ------------------------------------------------------------------ live before batch
    def _batch_turn(self, work: Callable[[], T]) -> T:
        """Run one batch entry's ``work`` after serving the live entries waiting (and, while live sessions are
        active, the pause owed to them since the previous batch entry); -> what ``work`` returns."""
        self._serve_live(self._batch_pause_s if self._live_active() else 0.0)
        t0 = time.monotonic()
        out = work()
        self._batch_pause_s = self.cfg.batch_yield * (time.monotonic() - t0)
        return out

    def _live_streams(self) -> list[str]:
        live = self.bus.stage_streams(self.stage.name, live=True)
        return [live[p] for p in sorted(self.owned)] if self.stage.stateful else live

    def _serve_live(self, wait_s: float = 0.0) -> None:
        """Process the live entries waiting now, or arriving within ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while not self.stop.is_set():
            left_ms = int(1000 * (deadline - time.monotonic()))
            streams = self._live_streams()
            if not streams:
                return
            entries = self.bus.read(self.stage.name, self.consumer, streams,
                                    self.cfg.stateful_batch if self.stage.stateful else self.cfg.batch,
                                    left_ms if left_ms > 0 else None)
            if not entries:
                return
            if self.stage.stateful:
                self._stateful_entries(entries)
            else:
                for e, msg in self._drop_stale(entries):
                    self._handle(e, None, msg)
            if left_ms <= 0:
                return

    def _note_live(self) -> None:
        now = time.monotonic()
        if now - self._live_marked > 0.25:
            self._live_marked = now
            self.bus.mark_live(1000)

    def _live_active(self) -> bool:
        at, value = self._live_seen
        now = time.monotonic()
        if now - at > 0.1:
            value = self.bus.live_active()
            self._live_seen = (now, value)
        return value

    # ------------------------------------------------------------------ leases
    def _keep_leases(self) -> None:
        """Heartbeat and renew the owned leases every lease_ms / 3 from a thread of their own, so that a frame
        that outlasts lease_ms (a cold start, a loaded machine) does not cost the partition; when the process
        dies, so does this thread, and the leases expire."""
        while not self.stop.wait(self.cfg.lease_ms / 3000):
            try:
                self.bus.heartbeat(self.stage.name, self.consumer, time.time(), 3 * self.cfg.lease_ms / 1000)
                for p in list(self.owned):
                    self.bus.renew_lease(self.stage.name, p, self.consumer, self.cfg.lease_ms)
            except redis.RedisError:  # the main loop sees it too, and backs off
                pass

    def _manage_leases(self) -> None:
        name, P = self.stage.name, self.bus.partitions
        live = max(1, self.bus.heartbeat(name, self.consumer, time.time(), 3 * self.cfg.lease_ms / 1000))
        for p in list(self.owned):
            if not self.bus.renew_lease(name, p, self.consumer, self.cfg.lease_ms):
                self._lose(p)
        share = math.ceil(P / live)
        for p in sorted(self.owned, reverse=True)[: max(0, len(self.owned) - share)]:
            self.bus.release_lease(name, p, self.consumer)
            self._lose(p)
        if len(self.owned) < share:
            for p in range(P):
                if p in self.owned:
                    continue
                if self.bus.try_lease(name, p, self.consumer, self.cfg.lease_ms):
                    self.owned.add(p)
                    self._take_over(p)
                    if len(self.owned) >= share:
                        break
        PARTITIONS.labels(name).set(len(self.owned))

    def _take_over(self, p: int) -> None:
        """A newly leased partition: claim every pending entry (any consumer) and replay them in order."""
        entries = []
        for stream in (self.bus.stage_streams(self.stage.name, live=True)[p], self.bus.stage_streams(self.stage.name)[p]):
            self.bus.claim_idle(self.stage.name, self.consumer, stream, 0)
            entries += self.bus.read_own_pending(self.stage.name, self.consumer, stream)
        self._stateful_entries(entries)

    def _lose(self, p: int) -> None:
        self.owned.discard(p)
        self._replay.discard(p)
        for s in [s for s in self._cache if self.bus.partition(s) == p]:
            self._cache.pop(s, None)
            self._stash.pop(s, None)
            self._stash_since.pop(s, None)

    # ------------------------------------------------------------------ per-entry logic
    def _stateful_entries(self, entries: list[Entry]) -> None:
        """Stash a read batch, then process each session's frames in sequence (a live frame whose successor
        is in the same batch is dropped, so the whole batch has to be seen first)."""
        stashed = [e for e in entries if self._stash_entry(e)]
        sessions = dict.fromkeys(e.session for e in stashed)
        live = {e.session for e in stashed if self.bus.is_live(e.stream)}
        for session in [s for s in sessions if s in live]:  # live sessions first, each all it has
            if session in self._stash:
                self._drain(session)
        batch = [s for s in sessions if s not in live]
        while batch:  # batch sessions (one per upload) take turns, a frame each: fair shares between tenants
            batch = [s for s in batch if s in self._stash and self._drain(s, limit=1)]

    def _stash_entry(self, e: Entry) -> bool:
        if e.seq < 0 or not e.session:
            self._dead(e, "entry without session or sequence number")
            return False
        if e.session not in self._cache:
            blob, nxt = self.bus.load_session(self.stage.name, e.session)
            try:
                state = self.stage.load_state(blob)
            except Exception:  # unreadable (e.g. written by an incompatible version): the session starts afresh
                log.exception("stage %s: session %s's state cannot be read; starting it afresh", self.stage.name,
                              e.session)
                FRAME_ERRORS.labels(self.stage.name, "state_lost").inc()
                state = None
            self._cache[e.session] = (state, nxt)
        _state, nxt = self._cache[e.session]
        if e.seq < nxt:  # already processed (redelivery after a crash)
            self.bus.ack(e, self.stage.name)
            return False
        self._stash[e.session][e.seq] = e
        self._stash_since.setdefault(e.session, time.monotonic())
        return True

    def _drain(self, session: str, limit: int | None = None) -> bool:
        """Process the session's stashed frames that are next in sequence (at most ``limit``); -> whether it
        stopped at the limit (more may be ready)."""
        try:
            return self._drain_stash(session, limit)
        except LeaseLostError as exc:  # e.g. a frame outlasted lease_ms and another worker took over
            log.warning("%s; leaving its frames to the new owner", exc)
            self._lose(exc.partition)
            return False

    def _drain_stash(self, session: str, limit: int | None = None) -> bool:
        stash = self._stash[session]
        newest = max((q for q, x in stash.items() if x.kind != "FrameError"), default=-1)  # upstream errors aside
        done = 0
        while not self.stop.is_set():  # on SIGTERM the rest stays pending for the next owner
            if limit is not None and done >= limit:
                return True
            state, nxt = self._cache[session]
            e = stash.pop(nxt, None)
            if e is None:
                break
            done += 1
            msg = self._frame(e)
            future = None
            ahead = self.stage.lookahead(msg) if msg is not None and not self.bus.is_live(e.stream) else None
            if ahead is not None:
                future = self._ahead(session, nxt, ahead)
                if future is None:  # the next frames are not here yet: wait for them, the session keeps its place
                    stash[nxt] = e
                    break
            if msg is not None and self._stale(msg, newest > nxt):
                self._drop(e, msg, state)  # a newer frame of the session is already here: skip this one's work
                new_state = state
            elif self.bus.is_live(e.stream):
                new_state = self._handle(e, state, msg)
            else:
                new_state = self._batch_turn(partial(self._handle, e, state, msg, future))
                if session not in self._cache:  # the live entries served meanwhile lost this partition
                    return False
            self._cache[session] = (new_state, nxt + 1)
            self._stash_since[session] = time.monotonic()
        if not stash:
            self._stash.pop(session, None)
            self._stash_since.pop(session, None)
        return False

    def _ahead(self, session: str, seq: int, n: int) -> list | None:
        """The session's next ``n`` input frames after ``seq`` from the stash (None for one that failed upstream),
        or None while some have not arrived, until ``gap_timeout_s`` without progress: then the missing ones are
        None too (lost upstream, or an upload that was cancelled), so a session never stalls on them."""
        stash = self._stash[session]
        waited = time.monotonic() - self._stash_since.get(session, time.monotonic())
        if any(seq + k not in stash for k in range(1, n + 1)) and waited <= self.cfg.gap_timeout_s:
            return None
        return [self._frame(stash[seq + k]) if seq + k in stash else None for k in range(1, n + 1)]

    def _flush_gaps(self) -> None:
        """A frame that never comes (lost upstream) must not stall its session forever."""
        now = time.monotonic()
        for session, since in list(self._stash_since.items()):
            stash = self._stash.get(session)
            if not stash:
                continue
            live = self.bus.is_live(next(iter(stash.values())).stream)  # a live session waits little: newest first
            if now - since > (self.cfg.live_gap_timeout_s if live else self.cfg.gap_timeout_s):
                state, nxt = self._cache[session]
                first = min(self._stash[session])
                log.warning("session %s: frames %d..%d never arrived, skipping", session, nxt, first - 1)
                self._cache[session] = (state, first)
                self._drain(session)

    def _frame(self, e: Entry):
        """The decoded input frame, or None for what is not one (an upstream error or a malformed entry)."""
        if e.kind != self.stage.input_type.__name__:
            return None
        return self._decode(e)[0]

    def _stale(self, msg, superseded: bool) -> bool:
        """Live sessions, newest first: a frame is dropped at any stage when a newer one of its session is
        already waiting there, and on entering the pipeline when it is older than the age budget. Later
        stages do not drop by age: under sustained overload every frame would be too old by the last stage
        and nothing would come out, though the work upstream was done."""
        if msg.header.flow != pb.LIVE:
            return False
        return superseded or (self.stage.name == STAGE_ORDER[0]
                              and time.time() - msg.header.capture_time > self.cfg.live_max_age_s)

    def _drop(self, e: Entry, msg, state) -> None:
        FRAMES_DROPPED.labels(self.stage.name).inc()
        self._forward_error(e, msg.header, "dropped", "stale live frame dropped", state)

    def _drop_stale(self, entries: list[Entry]) -> list[tuple[Entry, object]]:
        """Stateless stages: a live session's older frames in the batch (and at the entry, frames past the
        age budget) are dropped; -> the (entry, decoded frame or None) pairs to process."""
        decoded = [(e, self._frame(e)) for e in entries]
        newest: dict[str, int] = {}
        for e, msg in decoded:
            if msg is not None and msg.header.flow == pb.LIVE:
                newest[e.session] = max(newest.get(e.session, -1), e.seq)
        keep = []
        for e, msg in decoded:
            if msg is not None and self._stale(msg, e.seq < newest.get(e.session, e.seq)):
                self._drop(e, msg, None)
                continue
            keep.append((e, msg))
        return keep

    def _decode(self, e: Entry):
        """-> (message, None), or (None, why the entry is malformed)."""
        msg = pb.FrameError() if e.kind == "FrameError" else self.stage.input_type()
        try:
            msg.ParseFromString(e.payload)
        except DecodeError as exc:
            return None, f"malformed protobuf payload ({len(e.payload)} bytes, not a {type(msg).__name__}): {exc}"
        if msg.header.session_id != e.session or msg.header.seq != e.seq:  # what the transport orders and dedupes by
            return None, (f"malformed entry: it is {e.session or '-'}/{e.seq} but its payload's header says "
                          f"{msg.header.session_id or '-'}/{msg.header.seq}")
        return msg, None

    def _handle(self, e: Entry, state, msg=None, future: list | None = None):
        """Process one entry (in order, for stateful stages), ``msg`` its payload if already decoded, ``future``
        the session's next frames where the stage reads ahead (``Stage.lookahead``); returns the new session
        state."""
        FRAMES_IN.labels(self.stage.name).inc()
        if self.bus.is_live(e.stream):
            self._note_live()
        # a poison entry is one that workers died on: count starts of processing, not Redis deliveries
        # (a partition changing hands re-delivers every pending entry without anyone having tried it)
        attempt = self.bus.begin_attempt(self.stage.name, e)
        if attempt > self.cfg.max_deliveries:
            self._dead(e, f"processing began {attempt - 1} times and never finished (max_deliveries "
                          f"{self.cfg.max_deliveries}): every worker that took it died", state)
            return state
        if e.kind not in (self.stage.input_type.__name__, "FrameError"):
            self._dead(e, f"stage {self.stage.name} got a {e.kind or 'untyped'} entry", state)
            return state
        if msg is None:
            msg, why = self._decode(e)
            if msg is None:
                self._dead(e, why, state)
                return state
        if e.kind == "FrameError":  # travel on, keeping every later stage's sequence
            self._commit(e, msg, "FrameError", state)
            return state
        t0 = time.time()
        try:
            if future is None:
                out, new_state = self.stage.process(msg, state)
            else:
                out, new_state = self.stage.process_ahead(msg, state, future)
            add_span(out.header, self.stage.name, t0)
        except (InvalidInputError, NotFoundError) as exc:
            code = "not_found" if isinstance(exc, NotFoundError) else "invalid_input"
            FRAME_ERRORS.labels(self.stage.name, code).inc()
            self._forward_error(e, msg.header, code, str(exc), state)
            return state
        except Exception as exc:  # a bug or an unexpected failure: this frame fails, the worker lives
            log.exception("stage %s failed on %s/%d", self.stage.name, e.session, e.seq)
            FRAME_ERRORS.labels(self.stage.name, "internal").inc()
            self._forward_error(e, msg.header, "internal", f"{type(exc).__name__}: {exc}", state)
            return state
        STAGE_LATENCY.labels(self.stage.name).observe(time.time() - t0)
        try:
            self._commit(e, out, type(out).__name__, new_state)
        except (redis.RedisError, LeaseLostError):
            raise
        except Exception as exc:  # the output or the new state cannot be serialised: this frame fails
            log.exception("stage %s cannot commit %s/%d", self.stage.name, e.session, e.seq)
            FRAME_ERRORS.labels(self.stage.name, "internal").inc()
            self._forward_error(e, msg.header, "internal", f"cannot commit the output: {type(exc).__name__}: {exc}",
                                state)
            return state
        return new_state

    def _forward_error(self, e: Entry, header, code: str, message: str, state) -> None:
        err = error_result(header, self.stage.name, code, message)
        self._commit(e, err, "FrameError", state)

    def _commit(self, e: Entry, out, kind: str, state) -> None:
        session, seq = e.session, e.seq
        if self.next_stage is None:  # final stage: the session's result stream
            res = pb.FrameResult()
            if kind == "FrameError":
                res.error.CopyFrom(out)
            else:
                res.frame.CopyFrom(out)
            dest, payload, kind, is_out = self.bus.out_stream(session), res.SerializeToString(), "FrameResult", True
        else:
            dest = self.bus.in_stream(self.next_stage, session, live=self.bus.is_live(e.stream))  # the class travels
            payload, is_out = out.SerializeToString(), False
        stateful = self.stage.stateful
        self.bus.commit(self.stage.name, e, dest, kind, session, seq, payload,
                        state=self.stage.dump_state(state) if stateful else None,
                        next_seq=seq + 1 if stateful else None, is_out=is_out,
                        lease_owner=self.consumer if stateful else None, lease_ms=self.cfg.lease_ms)
        FRAMES_OUT.labels(self.stage.name).inc()

    def _dead(self, e: Entry, reason: str, state=None) -> None:
        """Dead-letter an entry; its frame still gets exactly one (error) result, through the later stages."""
        log.error("dead-letter %s/%s: %s", e.session, e.seq, reason)
        FRAME_ERRORS.labels(self.stage.name, "dead_letter").inc()
        self.bus.dead_letter(self.stage.name, e, reason, ack=False)
        if e.session and e.seq >= 0:
            self._forward_error(e, pb.FrameHeader(session_id=e.session, seq=e.seq), "dead_letter", reason, state)
        else:
            self.bus.ack(e, self.stage.name)
