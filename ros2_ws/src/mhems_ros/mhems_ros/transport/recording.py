"""A recording that never loses a step: the QoS of the recorded writers, flow control on a
full writer history, the flush before a node exits, and the recorder's count of what it lost.

What lost steps under load (80 of 1180 references in a lockstep NEDC run, exit 0): every
writer kept only its last ``qos.*_depth`` samples (KEEP_LAST 8 for state and command, 128
for the reference) and the recorder's readers their last 1000; a recorder that fell that
far behind (two busy cores) had samples overwritten before it had them, and a node stopped
at the end dropped what the recorder had not acknowledged yet. Now:

* every writer of a recorded topic keeps every sample until each reliable reader has
  acknowledged it (KEEP_ALL; :func:`keep_all`), and the recorder's readers keep all they
  have not taken (KEEP_ALL). Samples are acknowledged by the recorder's DDS threads as they
  land in its reader history, not when Python takes them;
* a writer history holds at most 5000 unacknowledged samples (Fast DDS default); a publish
  into a full one blocks 100 ms and fails. :func:`publish_or_wait` retries while
  ``wait_s`` lasts: in lockstep the loop does not run more than 5000 samples ahead of the
  recorder (flow control); in real time the plant gives it no time (it counts the failure
  and goes on: the schedule must not stall);
* on SIGINT / SIGTERM / the end, :func:`flush` waits until every writer of the node is
  acknowledged before the node leaves DDS;
* the recorder numbers what it receives per topic with the DDS publication sequence number
  (:class:`GapCounter`): a gap is a lost sample, counted per topic, written to the bag's
  ``mhems_recording`` metadata record, read back by the launcher (``record_lost``,
  ``record_complete`` in the run's JSON) and an incomplete recording makes the run exit 1.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

from rclpy.duration import Duration
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.qos import HistoryPolicy, QoSProfile

#: MCAP metadata record the recorder writes at close (json values, see GapCounter.metadata)
RECORDING_METADATA_NAME = "mhems_recording"
#: how long a stopping node waits for its writers to be acknowledged (< launcher.grace_s)
FLUSH_TIMEOUT_S = 3.0


def keep_all(qos: QoSProfile) -> QoSProfile:
    """``qos`` with KEEP_ALL history (every sample kept until every reader acknowledged it)."""
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=qos.depth, reliability=qos.reliability,
                      durability=qos.durability, liveliness=qos.liveliness,
                      liveliness_lease_duration=qos.liveliness_lease_duration, deadline=qos.deadline,
                      lifespan=qos.lifespan)


def publish_or_wait(pub: Any, msg: Any, wait_s: float) -> bool:
    """Publish; while the writer history is full (a reader, the recorder, is 5000 samples
    behind) wait for acknowledgements and retry, for up to ``wait_s``. False if it never went out."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            pub.publish(msg)
            return True
        except _rclpy.RCLError:
            if time.monotonic() >= deadline:
                return False
            pub.wait_for_all_acked(Duration(seconds=0.05))


#: Topics whose readers did not acknowledge a flush within its time (a reader gone, e.g. a
#: killed recorder): a later flush of this process does not wait for them again.
_UNACKED: set[str] = set()


def flush(node: Any, timeout_s: float) -> list[str]:
    """Wait (in total at most ``timeout_s``) until every writer of ``node`` has been
    acknowledged by all its reliable readers; returns the topics still unacknowledged.

    A topic that was late once is not waited for again (``_UNACKED``): the plant flushes at
    the end of its cycle and again in its teardown, and a dead reader would otherwise cost
    both waits -- more than the launcher's grace (the wait holds the interpreter, so the
    teardown watchdog of ``mhems_ros.transport.process`` cannot cut it short)."""
    deadline = time.monotonic() + timeout_s
    late = []
    for pub in list(node.publishers):
        topic = getattr(pub, "topic_name", None)
        if topic in _UNACKED:
            late.append(topic)
            continue
        remaining = max(0.0, deadline - time.monotonic())
        try:
            if not pub.wait_for_all_acked(Duration(seconds=remaining)):
                late.append(topic)
                _UNACKED.add(topic)
        except Exception:  # noqa: BLE001 - context gone already: nothing left to flush
            return late
    return late


@dataclass
class GapCounter:
    """Samples received and lost per topic, from the DDS publication sequence numbers.

    A writer numbers its samples 1, 2, 3, ...; a jump from ``s`` to ``s + 1 + g`` means ``g``
    samples this reader never got. A number that does not increase (another writer on the
    topic, a restarted node) starts a new sequence and is not counted as a loss. Samples a
    writer sent before the recorder subscribed (``first`` > 1 on a volatile topic) are not
    losses either: the plant starts step 0 only after the recorder has subscribed.
    """

    received: dict[str, int] = field(default_factory=dict)
    lost: dict[str, int] = field(default_factory=dict)
    first: dict[str, int] = field(default_factory=dict)
    _last: dict[str, int] = field(default_factory=dict)

    def add(self, topic: str, seq: int | None) -> None:
        self.received[topic] = self.received.get(topic, 0) + 1
        if seq is None or seq <= 0:  # sequence numbers unsupported by this rmw
            return
        last = self._last.get(topic)
        if last is None:
            self.first[topic] = seq
            self.lost.setdefault(topic, 0)
        elif seq > last + 1:
            self.lost[topic] = self.lost.get(topic, 0) + seq - last - 1
        self._last[topic] = seq

    @property
    def total_lost(self) -> int:
        return sum(self.lost.values())

    def metadata(self) -> dict[str, str]:
        """The ``mhems_recording`` metadata record (values JSON text)."""
        return {"received": json.dumps(self.received, sort_keys=True),
                "lost": json.dumps(self.lost, sort_keys=True),
                "first_sequence_number": json.dumps(self.first, sort_keys=True),
                "total_lost": str(self.total_lost)}


def read_recording(path: Any) -> dict[str, Any]:
    """The recorder's account of a closed bag: ``received`` and ``lost`` per topic.

    Raises ``mhems.bag.errors.BagError`` if the bag cannot be read (e.g. a killed recorder
    left no summary) and KeyError if it has no ``mhems_recording`` record.
    """
    from mhems.bag.reader import read_metadata

    rec = read_metadata(path)[RECORDING_METADATA_NAME]
    return {"received": json.loads(rec["received"]), "lost": json.loads(rec["lost"])}


__all__ = ["FLUSH_TIMEOUT_S", "GapCounter", "RECORDING_METADATA_NAME", "flush", "keep_all", "publish_or_wait", "read_recording"]
