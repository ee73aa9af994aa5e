"""Polling and spinning for the hot loops of the plant and the EMS.

``SingleThreadedExecutor.spin_once`` rebuilds its wait set and a timeout timer on every call
(about 0.5 ms per message here), which would cap the lockstep loop near 700 steps/s. The
plant and the EMS therefore take their critical-path messages themselves: the subscription
sits in a :class:`PolledGroup` (never executed by an executor), a :class:`Poller` waits on
it with one reusable wait set and takes the messages, and everything else of the node
(parameter services, the policy service, rare topics) runs in a :class:`BackgroundSpinner`
thread.

The wait set is rclpy's C extension object (``rclpy.impl.implementation_singleton``), the
one rclpy's own executors use; it is private API, so this module is its only user.
"""

from __future__ import annotations

import threading
from typing import Any

from rclpy.callback_groups import CallbackGroup
from rclpy.executors import ExternalShutdownException, ShutdownException, SingleThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.signals import SignalHandlerGuardCondition


class PolledGroup(CallbackGroup):
    """Callback group that no executor ever executes: its entities are taken by a Poller."""

    def can_execute(self, entity: Any) -> bool:
        return False

    def beginning_execution(self, entity: Any) -> bool:
        return False

    def ending_execution(self, entity: Any) -> None:
        pass


def _ignore(_msg: Any) -> None:  # the callback a polled subscription never calls
    pass


def polled_subscription(node: Node, msg_type: Any, topic: str, qos: QoSProfile, group: PolledGroup,
                        **kwargs: Any):
    return node.create_subscription(msg_type, topic, _ignore, qos, callback_group=group, **kwargs)


class Poller:
    """Waits on a few polled subscriptions with one reusable wait set and takes messages.

    The wait set also holds a wake-up guard condition (:meth:`wake`, from other threads)
    and rclpy's SIGINT guard condition, so that a long wait still ends on Ctrl-C.
    """

    def __init__(self, node: Node, subscriptions: list[Any], events: list[Any] = ()) -> None:
        self._context = node.context
        self._subs = list(subscriptions)
        # QoS event handlers (EventHandler of a PolledGroup): waited on here and their callbacks
        # called from wait(). An executor must not wait on the event of a polled subscription:
        # in rmw_fastrtps the event shares the subscription's listener, so every message
        # would wake that executor, which finds no event and spins until the data is taken.
        self._events = list(events)
        self._wake = GuardCondition(None, None, context=self._context)
        self._sigint = SignalHandlerGuardCondition(self._context)
        with self._context.handle:
            self._ws = _rclpy.WaitSet(len(self._subs), 2, 0, 0, 0, len(self._events), self._context.handle)
        self._ready = [False] * len(self._subs)

    def wake(self) -> None:
        self._wake.trigger()

    def wait(self, timeout_s: float) -> list[bool]:
        """Block until a subscription has data, a wake-up, or ``timeout_s`` (< 0: forever).

        Returns which subscriptions have data. Raises ExternalShutdownException when the
        context was shut down (e.g. by SIGINT).
        """
        ws = self._ws
        ws.clear_entities()
        for sub in self._subs:
            ws.add_subscription(sub.handle)
        ws.add_guard_condition(self._wake.handle)
        ws.add_guard_condition(self._sigint.handle)
        for ev in self._events:
            ev.add_to_wait_set(ws)
        ws.wait(-1 if timeout_s < 0 else max(0, int(timeout_s * 1e9)))
        if not self._context.ok():
            raise ExternalShutdownException()
        for i in range(len(self._subs)):
            self._ready[i] = ws.is_ready("subscription", i)
        for ev in self._events:
            if ev.is_ready(ws):
                info = ev.take_data()
                if info is not None:
                    ev.callback(info)
        return self._ready

    @staticmethod
    def take(sub: Any) -> Any:
        """The next message of ``sub``, or None if it has none."""
        taken = sub.handle.take_message(sub.msg_type, sub.raw)
        return None if taken is None else taken[0]

    def take_all(self, sub: Any) -> list[Any]:
        out = []
        while True:
            msg = self.take(sub)
            if msg is None:
                return out
            out.append(msg)

    def destroy(self) -> None:
        for ev in self._events:
            try:
                ev.destroy()
            except Exception:  # noqa: BLE001 - already gone at shutdown
                pass
        for gc in (self._sigint, self._wake):
            try:
                gc.destroy()
            except Exception:  # noqa: BLE001 - already gone at shutdown
                pass


class BackgroundSpinner:
    """Runs a SingleThreadedExecutor for one node in a daemon thread (services, parameters,
    rare topics), leaving the main thread to the node's hot loop."""

    def __init__(self, node: Node) -> None:
        self._node = node
        self._executor = SingleThreadedExecutor(context=node.context)
        self._executor.add_node(node)
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"{node.get_name()}-spin", daemon=True)

    def start(self) -> "BackgroundSpinner":
        self._thread.start()
        return self

    def _run(self) -> None:
        ctx = self._node.context
        try:
            while not self._stop.is_set() and ctx.ok():
                self._executor.spin_once(timeout_sec=0.1)
        except (ExternalShutdownException, ShutdownException, KeyboardInterrupt):
            pass
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            if ctx.ok() and not self._stop.is_set():
                self.error = exc
                self._node.get_logger().error(f"background executor failed: {exc!r}")

    def stop(self) -> None:
        self._stop.set()
        try:
            self._executor.wake()
        except Exception:  # noqa: BLE001 - context already invalid
            pass
        self._thread.join(timeout=2.0)
        try:
            self._executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001
            pass


def message_class(type_name: str) -> type:
    """``pkg/msg/Type`` -> the generated Python class (what a raw subscription of a topic of
    that type is made with: the recorder, the bag player, the live bridge)."""
    import importlib

    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)
