"""Redis Streams transport between stages.

Layout (prefix ``ea``):
- ``ea:in:<stage>`` one stream per stateless stage (pose, render), one consumer group per stage;
- ``ea:in:<stage>:<p>`` P partition streams per stateful stage (ik, geometry): a session always
  hashes to the same partition, and a partition is consumed by one worker at a time, which holds
  its lease ``ea:lease:<stage>:<p>`` (renewed; expires when the worker dies);
- live before batch: each of those streams has a twin with the suffix ``:live`` (``ea:in:pose:live``,
  ``ea:in:ik:<p>:live``) for the frames of LIVE sessions (headsets); uploads (LOSSLESS) use the plain
  ones. A frame's class travels with it: a stage publishes its output to the next stage's stream of the
  class its input came from. Workers serve the live streams first (``StageWorker``);
- ``ea:live:active``: set (for a second) by workers while they process live frames, so that every
  stage yields to live sessions even where its own live stream is momentarily empty;
- ``ea:state:<stage>:<session>`` and ``ea:next:<stage>:<session>``: a stateful stage's session
  state and next expected sequence number, written atomically with the output;
- ``ea:out:<session>``: the session's results (FrameResult), exactly one per input frame;
- ``ea:dlq``: entries whose processing began more than ``max_deliveries`` times (each time a worker died
  on them), or undecodable;
- ``ea:attempts:<stage>``: per pending entry, how many times a worker began processing it (cleared by its
  ack). Redis's own delivery count also grows when a partition merely changes hands (a take-over claims
  and re-reads every pending entry), which under load or rescaling would dead-letter healthy frames;
- ``ea:done:<stage>:<session>:<seq>``: dedupe marks, so that a redelivered entry never produces a
  second output (at-least-once transport, exactly-once output).
Entries carry ``k`` (message kind), ``s`` (session), ``q`` (seq) and ``p`` (serialised protobuf).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import redis

from egoavatar.pipeline import registry

PREFIX = "ea"
STATEFUL = registry.STATEFUL  # the stages whose sessions hash to partitions
LIVE = ":live"  # the suffix of the live class's streams

_COMMIT = """
if ARGV[13] ~= '' then
  if redis.call('GET', KEYS[6]) ~= ARGV[13] then return -1 end
  redis.call('PEXPIRE', KEYS[6], ARGV[14])
end
local fresh = redis.call('SET', KEYS[1], '1', 'NX', 'EX', ARGV[1])
if fresh then
  redis.call('XADD', KEYS[2], 'MAXLEN', '~', ARGV[2], '*', 'k', ARGV[6], 's', ARGV[7], 'q', ARGV[8], 'p', ARGV[5])
  if ARGV[12] == '1' then redis.call('EXPIRE', KEYS[2], ARGV[1]) end
end
if ARGV[10] == '1' then
  redis.call('SET', KEYS[4], ARGV[9], 'EX', ARGV[1])
  redis.call('SET', KEYS[5], ARGV[11], 'EX', ARGV[1])
end
if ARGV[4] ~= '' then
  redis.call('XACK', KEYS[3], ARGV[3], ARGV[4])
  redis.call('HDEL', KEYS[7], ARGV[15])
end
if fresh then return 1 else return 0 end
"""

# a lease is a key holding its owner's id with a TTL: renewed (PEXPIRE ARGV[2] ms) and released only by its owner
LEASE_RENEW = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('PEXPIRE', KEYS[1], ARGV[2]) else return 0 end
"""
LEASE_RELEASE = """
if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) else return 0 end
"""
# publish only while the caller holds a lease (KEYS[2] == ARGV[1]) and a record exists (KEYS[3]); mark the record's
# field ARGV[2] with ARGV[3] in the same step (a job runner's "frames submitted so far")
_PUBLISH_FENCED = """
if redis.call('EXISTS', KEYS[3]) == 0 then return 0 end
if redis.call('GET', KEYS[2]) ~= ARGV[1] then return -1 end
redis.call('XADD', KEYS[1], 'MAXLEN', '~', ARGV[4], '*', 'k', ARGV[5], 's', ARGV[6], 'q', ARGV[7], 'p', ARGV[8])
redis.call('HSET', KEYS[3], ARGV[2], ARGV[3])
return 1
"""


def _attempt_field(entry: Entry) -> str:
    return f"{entry.stream}|{entry.id}"


class LeaseLostError(Exception):
    """A stateful stage's commit was refused: the worker no longer holds the partition's lease."""

    def __init__(self, stage: str, partition: int):
        super().__init__(f"{stage}: the lease on partition {partition} is no longer ours")
        self.partition = partition


@dataclass
class Entry:
    stream: str
    id: str
    kind: str
    session: str
    seq: int
    payload: bytes

    @classmethod
    def parse(cls, stream: str | bytes, entry_id: str | bytes, fields: dict) -> Entry:
        f = {(k.decode() if isinstance(k, bytes) else k): v for k, v in fields.items()}
        dec = lambda v: v.decode() if isinstance(v, bytes) else (v or "")  # noqa: E731
        try:
            seq = int(dec(f.get("q", b"-1")))
        except ValueError:
            seq = -1
        return cls(dec(stream), dec(entry_id), dec(f.get("k")), dec(f.get("s")), seq, f.get("p") or b"")


class RedisBus:
    """Typed access to the pipeline's streams, leases and state keys."""

    def __init__(self, client: redis.Redis, partitions: int = 8, maxlen: int = 100_000, ttl_s: int = 3600,
                 prefix: str = PREFIX):
        self.r, self.partitions, self.maxlen, self.ttl, self.prefix = client, partitions, maxlen, ttl_s, prefix
        self._commit = client.register_script(_COMMIT)
        self._renew = client.register_script(LEASE_RENEW)
        self._release = client.register_script(LEASE_RELEASE)
        self._publish_fenced = client.register_script(_PUBLISH_FENCED)

    @classmethod
    def from_url(cls, url: str, **kw) -> RedisBus:
        return cls(redis.Redis.from_url(url, socket_timeout=10, socket_connect_timeout=5, health_check_interval=10), **kw)

    # ------------------------------------------------------------------ names
    def partition(self, session: str) -> int:
        return zlib.crc32(session.encode()) % self.partitions

    def in_stream(self, stage: str, session: str, live: bool = False) -> str:
        """The stream of ``stage`` that carries ``session``'s frames (``live``: the live class's twin)."""
        if stage in STATEFUL:
            return f"{self.prefix}:in:{stage}:{self.partition(session)}" + LIVE * live
        return f"{self.prefix}:in:{stage}" + LIVE * live

    def stage_streams(self, stage: str, live: bool = False) -> list[str]:
        """A stage's streams of one class, indexed by partition for stateful stages."""
        if stage in STATEFUL:
            return [f"{self.prefix}:in:{stage}:{p}" + LIVE * live for p in range(self.partitions)]
        return [f"{self.prefix}:in:{stage}" + LIVE * live]

    def all_streams(self, stage: str) -> list[str]:
        """Both classes' streams of a stage: the live ones first."""
        return self.stage_streams(stage, live=True) + self.stage_streams(stage)

    @staticmethod
    def is_live(stream: str) -> bool:
        return stream.endswith(LIVE)

    @property
    def live_key(self) -> str:
        return f"{self.prefix}:live:active"

    def mark_live(self, ttl_ms: int) -> None:
        self.r.set(self.live_key, "1", px=ttl_ms)

    def live_active(self) -> bool:
        return bool(self.r.exists(self.live_key))

    def out_stream(self, session: str) -> str:
        return f"{self.prefix}:out:{session}"

    @property
    def dlq(self) -> str:
        return f"{self.prefix}:dlq"

    def lease_key(self, stage: str, p: int) -> str:
        return f"{self.prefix}:lease:{stage}:{p}"

    # ------------------------------------------------------------------ groups and publishing
    def ensure_groups(self, stage: str) -> None:
        """XGROUP CREATE … MKSTREAM for every stream of a stage, tolerating "already exists"."""
        for s in self.all_streams(stage):
            try:
                self.r.xgroup_create(s, stage, id="0", mkstream=True)
            except redis.ResponseError as exc:
                if "BUSYGROUP" not in str(exc):
                    raise

    def publish(self, stage: str, kind: str, session: str, seq: int, payload: bytes, live: bool = False) -> str:
        """Enqueue a message for ``stage`` (the gateway's entry point; ``live`` for a LIVE session's frames)."""
        return self.r.xadd(self.in_stream(stage, session, live), {"k": kind, "s": session, "q": str(seq), "p": payload},
                           maxlen=self.maxlen, approximate=True)

    def publish_fenced(self, stage: str, kind: str, session: str, seq: int, payload: bytes, lease_key: str, owner: str,
                       record_key: str, mark_field: str, mark_value: str) -> int:
        """``publish`` in one atomic step with ``HSET record_key mark_field mark_value``, only while ``lease_key`` holds
        ``owner`` and ``record_key`` exists; -> 1 published, 0 no record (deleted), -1 the lease is not ours."""
        return int(self._publish_fenced(keys=[self.in_stream(stage, session), lease_key, record_key],
                                        args=[owner, mark_field, mark_value, self.maxlen, kind, session, seq, payload]))

    def commit(self, stage: str, entry: Entry | None, dest: str, kind: str, session: str, seq: int, payload: bytes,
               state: bytes | None = None, next_seq: int | None = None, is_out: bool = False,
               lease_owner: str | None = None, lease_ms: int = 0) -> bool:
        """Atomically: output (once per stage/session/seq), session state, and the input's ack; -> whether
        the output is new. With ``lease_owner`` (stateful stages) nothing is written unless that worker still
        holds the session's partition lease (raises LeaseLostError), and the lease is renewed."""
        p = self.partition(session)
        keys = [f"{self.prefix}:done:{stage}:{session}:{seq}", dest, entry.stream if entry else dest,
                f"{self.prefix}:state:{stage}:{session}", f"{self.prefix}:next:{stage}:{session}",
                self.lease_key(stage, p), self.attempts_key(stage)]
        args = [self.ttl, self.maxlen, stage, entry.id if entry else "", payload, kind, session, seq,
                state or b"", "1" if state is not None else "0", next_seq if next_seq is not None else 0,
                "1" if is_out else "0", lease_owner or "", lease_ms, _attempt_field(entry) if entry else ""]
        done = int(self._commit(keys=keys, args=args))
        if done < 0:
            raise LeaseLostError(stage, p)
        return bool(done)

    def ack(self, entry: Entry, stage: str) -> None:
        pipe = self.r.pipeline(transaction=True)
        pipe.xack(entry.stream, stage, entry.id)
        pipe.hdel(self.attempts_key(stage), _attempt_field(entry))
        pipe.execute()

    def attempts_key(self, stage: str) -> str:
        return f"{self.prefix}:attempts:{stage}"

    def begin_attempt(self, stage: str, entry: Entry) -> int:
        """Count one more start of processing ``entry`` -> how many there have been (1 the first time)."""
        pipe = self.r.pipeline(transaction=True)
        pipe.hincrby(self.attempts_key(stage), _attempt_field(entry), 1)
        pipe.expire(self.attempts_key(stage), self.ttl)
        return int(pipe.execute()[0])

    def dead_letter(self, stage: str, entry: Entry, reason: str, ack: bool = True) -> None:
        self.r.xadd(self.dlq, {"stage": stage, "stream": entry.stream, "id": entry.id, "k": entry.kind, "s": entry.session,
                               "q": str(entry.seq), "reason": reason[:500], "p": entry.payload},
                    maxlen=self.maxlen, approximate=True)
        if entry.session:
            self.r.hset(f"{self.prefix}:session:{entry.session}", mapping={"state": "failed", "error": reason[:500]})
        if ack:
            self.ack(entry, stage)

    # ------------------------------------------------------------------ reading
    def read(self, stage: str, consumer: str, streams: list[str], count: int, block_ms: int) -> list[Entry]:
        if not streams:
            return []
        resp = self.r.xreadgroup(stage, consumer, {s: ">" for s in streams}, count=count, block=block_ms)
        return [Entry.parse(s, i, f) for s, items in (resp or []) for i, f in items if f]

    def read_own_pending(self, stage: str, consumer: str, stream: str, count: int = 1000) -> list[Entry]:
        resp = self.r.xreadgroup(stage, consumer, {stream: "0"}, count=count)
        return [Entry.parse(s, i, f) for s, items in (resp or []) for i, f in items if f]

    def claim_idle(self, stage: str, consumer: str, stream: str, min_idle_ms: int, count: int = 100) -> list[Entry]:
        """XAUTOCLAIM entries idle longer than ``min_idle_ms`` (their consumer died) for ``consumer``."""
        out, start = [], "0-0"
        while True:
            resp = self.r.xautoclaim(stream, stage, consumer, min_idle_time=min_idle_ms, start_id=start, count=count)
            nxt, items = resp[0], resp[1]
            out += [Entry.parse(stream, i, f) for i, f in items if f]
            nxt = nxt.decode() if isinstance(nxt, bytes) else nxt
            if nxt in ("0-0", start) or not items:
                return out
            start = nxt

    def deliveries(self, stage: str, entry: Entry) -> int:
        """Redis's delivery count (reads and claims, including those of partition take-overs)."""
        info = self.r.xpending_range(entry.stream, stage, min=entry.id, max=entry.id, count=1)
        return int(info[0]["times_delivered"]) if info else 0

    # ------------------------------------------------------------------ session state
    def load_session(self, stage: str, session: str) -> tuple[bytes | None, int]:
        blob, nxt = self.r.mget(f"{self.prefix}:state:{stage}:{session}", f"{self.prefix}:next:{stage}:{session}")
        return blob, int(nxt) if nxt is not None else 0

    # ------------------------------------------------------------------ leases (stateful stages)
    def try_lease(self, stage: str, p: int, owner: str, ttl_ms: int) -> bool:
        return bool(self.r.set(self.lease_key(stage, p), owner, nx=True, px=ttl_ms))

    def renew_lease(self, stage: str, p: int, owner: str, ttl_ms: int) -> bool:
        return bool(self._renew(keys=[self.lease_key(stage, p)], args=[owner, ttl_ms]))

    def release_lease(self, stage: str, p: int, owner: str) -> None:
        self._release(keys=[self.lease_key(stage, p)], args=[owner])

    def heartbeat(self, stage: str, owner: str, now: float, stale_s: float) -> int:
        key = f"{self.prefix}:workers:{stage}"
        pipe = self.r.pipeline()
        pipe.zadd(key, {owner: now})
        pipe.zremrangebyscore(key, 0, now - stale_s)
        pipe.zcard(key)
        return int(pipe.execute()[-1])

    def leave(self, stage: str, owner: str) -> None:
        self.r.zrem(f"{self.prefix}:workers:{stage}", owner)

    def lag(self, stage: str) -> int:
        """Entries of ``stage``'s streams not yet acknowledged by its group (not yet read, or read and pending): one
        round trip for all of its streams (a stream not created yet counts 0)."""
        pipe = self.r.pipeline(transaction=False)
        for s in self.all_streams(stage):
            pipe.xinfo_groups(s)
        total = 0
        for groups in pipe.execute(raise_on_error=False):
            if isinstance(groups, Exception):  # no such stream yet
                continue
            for g in groups:
                name = g["name"].decode() if isinstance(g["name"], bytes) else g["name"]
                if name == stage:
                    total += int(g.get("lag") or 0) + int(g.get("pending") or 0)
        return total
