"""The one entry-point pattern every executable of the workspace uses (rclpy, Jazzy).

``run_node`` confines DDS discovery to this host unless the caller chose otherwise
(``ROS_AUTOMATIC_DISCOVERY_RANGE`` defaults to ``LOCALHOST``), creates the node, spins it, and
shuts down cleanly on Ctrl-C / SIGINT / SIGTERM / external shutdown with exit code 0.

Signals: with rclpy's own handlers (``SignalHandlerOptions.ALL``, the ros2/examples pattern) a
SIGINT chains to Python's handler, so ``KeyboardInterrupt`` is raised wherever the main thread is —
also in the middle of the teardown when a second Ctrl-C arrives (``ros2 launch`` sends SIGINT to
nodes the terminal already interrupted) — and once ``rclpy.shutdown`` and the interpreter's
finalisation have put the default handlers back, a late signal kills the process (exit -2: three
of three double SIGINTs 50 ms apart on the proxy). Here rclpy installs none
(``rclpy.init(signal_handler_options=SignalHandlerOptions.NO)``);
a handler of our own (:class:`ShutdownRequest`) only records the request, the spin loop sees it
within :data:`POLL_SECONDS`, and the teardown runs once, in order, on a valid context: a
lifecycle node's *shutdown* transition (its ``on_shutdown`` drops what it holds), the node's
``close()``, ``destroy_node()``, the executor, the context. Further signals during the teardown
are recorded and change nothing.
"""

from __future__ import annotations

import importlib
import io
import os
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from mpc_privacy_cloud.errors import ParameterError
from mpc_privacy_cloud.ros.local_transport import clean_for_this_process

DISCOVERY_RANGE_ENV = "ROS_AUTOMATIC_DISCOVERY_RANGE"
#: Exit code of an executable that cannot start with the parameter values it was given.
EXIT_BAD_PARAMETER = 2
#: Longest wait of one ``spin_once``: how late the spin loop may see a recorded signal (the executor
#: waits in C, where a Python signal handler cannot run).
POLL_SECONDS = 0.1
#: Spin this long after a node finished by itself (e.g. the lifecycle *shutdown* transition asked
#: through its service), so that the service's response leaves the process before it exits.
LINGER_SECONDS = 0.3


#: Environment variable that picks the executor of every executable (``events`` or ``single``).
EXECUTOR_ENV = "MPC_PRIVACY_EXECUTOR"
#: The executors :func:`make_executor` knows: rclpy's C++ event-driven ``EventsExecutor`` (the
#: default, issue 17) and the Python ``SingleThreadedExecutor``.
EXECUTORS = ("events", "single")
#: Executor of the executables and of ``mpc-privacy session`` unless told otherwise.
DEFAULT_EXECUTOR = "events"


def executor_kind(kind: str | None = None) -> str:
    """The executor to use: ``kind`` if given, else ``$MPC_PRIVACY_EXECUTOR``, else :data:`DEFAULT_EXECUTOR`.

    Raises :class:`ValueError` naming the allowed values when the choice is not one of :data:`EXECUTORS`.
    """
    chosen = (kind or os.environ.get(EXECUTOR_ENV) or DEFAULT_EXECUTOR).strip().lower()
    if chosen not in EXECUTORS:
        source = "executor" if kind else EXECUTOR_ENV
        raise ValueError(f"{source} = {chosen!r}: use one of {', '.join(EXECUTORS)}")
    return chosen


def make_executor(kind: str | None = None, context: Any = None) -> Any:
    """A new executor of :func:`executor_kind` ``(kind)`` on ``context`` (default: rclpy's default context).

    ``events`` is :func:`rclpy.experimental.EventsExecutor`: it waits and dispatches in C++
    (its timers are driven from C++ too; callbacks run one at a time on the spinning thread, like
    the single-threaded executor), where ``SingleThreadedExecutor`` rebuilds a wait set in Python
    for every callback (the largest item of a session's profile, issue 17: README). ``single`` is
    :class:`rclpy.executors.SingleThreadedExecutor`. Both have ``add_node``, ``remove_node``,
    ``spin_once(timeout_sec)`` and ``shutdown``, all the workspace uses.
    """
    if executor_kind(kind) == "events":
        from rclpy.experimental import EventsExecutor  # noqa: PLC0415 -- ros.main stays rclpy-free at import (executables.py loads it before rclpy)

        # EventsExecutor() calls faulthandler.enable(), which needs sys.stderr to have a file
        # descriptor; under pytest's capture, in a notebook or with a redirected stream it has none
        # (io.UnsupportedOperation). Crash backtraces then go to the process's own stderr.
        stream = sys.stderr
        try:
            stream.fileno()
        except (AttributeError, OSError, io.UnsupportedOperation):
            sys.stderr = sys.__stderr__
        try:
            return EventsExecutor(context=context)
        finally:
            sys.stderr = stream
    from rclpy.executors import SingleThreadedExecutor  # noqa: PLC0415 -- ros.main stays rclpy-free at import (executables.py loads it before rclpy)

    return SingleThreadedExecutor(context=context)


def confine_discovery() -> None:
    """Default DDS discovery to the loopback interface (never multicast onto the network)."""
    os.environ.setdefault(DISCOVERY_RANGE_ENV, "LOCALHOST")


class ShutdownRequest:
    """SIGINT / SIGTERM handler that records the request and does nothing else.

    Installed with :meth:`install`; :attr:`requested` turns true at the first signal, and every
    signal is kept in :attr:`signals` (so a second one during the teardown is harmless).
    """

    def __init__(self) -> None:
        self.signals: list[int] = []

    def __call__(self, signum: int, frame: Any) -> None:
        """The signal handler (runs in the main thread, between two Python bytecodes)."""
        self.signals.append(signum)

    @property
    def requested(self) -> bool:
        """Has a SIGINT or SIGTERM arrived?"""
        return bool(self.signals)

    def install(self) -> None:
        """Handle SIGINT and SIGTERM with this object (replaces ``KeyboardInterrupt`` and the default)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self)


#: The one stop-signal recorder of this process (installed by :func:`handle_stop_signals`).
_STOP = ShutdownRequest()


def handle_stop_signals() -> ShutdownRequest:
    """Record SIGINT / SIGTERM from now on (instead of ``KeyboardInterrupt`` or the default kill).

    The executables' entry points (``executables.py`` of each package) call it before they import
    rclpy or a node module, so a Ctrl-C during the start-up imports (0.3–0.8 s) is a clean stop
    too; :func:`run_node` calls it again and sees a signal that arrived meanwhile.
    """
    _STOP.install()
    return _STOP


def run_executable(module: str) -> int:
    """Entry point of an executable: stop signals handled first, then ``module.main()`` imported and run.

    The executables' console scripts (``executables.py`` of each package) call this, so a Ctrl-C
    or SIGTERM during the start-up imports (rclpy and the node module, 0.3–0.8 s) is a clean stop
    (exit 0) and not a ``KeyboardInterrupt`` traceback.
    """
    handle_stop_signals()
    return int(importlib.import_module(module).main())


def _teardown(node: Any, executor: Any) -> None:
    """Stop ``node`` in order on a context that is still valid.

    A lifecycle node that has not reached *finalized* goes through its *shutdown* transition
    first (``on_shutdown``), then ``close()`` (if the node has one, e.g. the recorder's bag),
    then the node is removed from ``executor`` and destroyed.
    """
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy  # noqa: PLC0415 -- ros.main stays rclpy-free at import

    if callable(getattr(node, "trigger_shutdown", None)) and not getattr(node, "finished", False):
        try:
            node.trigger_shutdown()
        except _rclpy.RCLError as exc:  # e.g. caught in a transition state: logged, the teardown goes on
            node.get_logger().warning(f"shutdown transition not possible: {exc}")
    close = getattr(node, "close", None)
    if callable(close):
        close()
    executor.remove_node(node)
    node.destroy_node()


def run_node(factory: Callable[[], Any], args: Sequence[str] | None = None) -> int:
    """Create the node from ``factory``, spin it until a signal or until it has finished; return the exit code.

    0 after SIGINT / SIGTERM (any number of them), after an external shutdown, or when the node
    sets ``node.finished = True`` (the proxy does on its *shutdown* transition), unless the node
    sets ``node.exit_code`` (the proxy: 1 when its automatic *configure* failed);
    :data:`EXIT_BAD_PARAMETER` when the node refuses a parameter value at start
    (:class:`~mpc_privacy_cloud.ros.params.ParameterError`), printed as one ERROR log line that
    names the parameter, the value and what is allowed, without a traceback (so is a wrong
    ``$MPC_PRIVACY_EXECUTOR``).

    The executor is :func:`make_executor` of ``$MPC_PRIVACY_EXECUTOR`` (``events`` by default,
    ``single`` for rclpy's ``SingleThreadedExecutor``). Before ``rclpy.init`` the shared-memory
    files of this domain's Fast DDS ports that killed processes left behind are removed
    (:func:`~mpc_privacy_cloud.ros.local_transport.clean_for_this_process`; one INFO line says how many).
    """
    confine_discovery()
    stop = handle_stop_signals()  # before rclpy is even imported: a signal during start-up is a clean stop too
    import rclpy  # noqa: PLC0415 -- rclpy only once the stop-signal handlers are installed (a Ctrl-C during start-up is a clean stop)
    from rclpy.executors import ExternalShutdownException  # noqa: PLC0415 -- rclpy only once the stop-signal handlers are installed
    from rclpy.logging import get_logger  # noqa: PLC0415 -- rclpy only once the stop-signal handlers are installed
    from rclpy.signals import SignalHandlerOptions  # noqa: PLC0415 -- rclpy only once the stop-signal handlers are installed

    try:
        kind = executor_kind()
    except ValueError as exc:  # a wrong $MPC_PRIVACY_EXECUTOR: one ERROR line, like a wrong parameter
        get_logger("mpc_privacy").error(str(exc))
        return EXIT_BAD_PARAMETER
    # shared-memory files of this domain's ports left by killed processes (no stale-port warnings)
    cleaned = clean_for_this_process()
    rclpy.init(args=list(args) if args is not None else None, signal_handler_options=SignalHandlerOptions.NO)
    if cleaned is not None and (cleaned.ports_removed or cleaned.errors):
        get_logger("mpc_privacy").info(f"removed the shared-memory files of {len(cleaned.ports_removed)} stale "
                                       f"Fast DDS port(s) of this domain ({cleaned.errors} not removable)")
    executor = make_executor(kind)
    node = None
    try:
        try:
            node = factory()
        except ParameterError as exc:
            get_logger(exc.node_name or "mpc_privacy").error(str(exc))
            return EXIT_BAD_PARAMETER
        executor.add_node(node)
        while not stop.requested and not getattr(node, "finished", False):
            executor.spin_once(timeout_sec=POLL_SECONDS)
        if not stop.requested:  # finished by itself: let its last answers leave
            until = time.monotonic() + LINGER_SECONDS
            while time.monotonic() < until and not stop.requested:
                executor.spin_once(timeout_sec=0.05)
    except ExternalShutdownException:  # someone shut the context down: nothing left to tear down
        node = None
    finally:
        if node is not None:
            _teardown(node, executor)
        executor.shutdown()
        rclpy.try_shutdown()
        # The process exits next: a signal during the interpreter's finalisation (which puts the
        # default handlers back, and SIGINT's kills with -2) is ignored instead.
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    return int(getattr(node, "exit_code", 0) or 0)


def guarded(node: Any, topic: str, callback: Callable[[Any], None]) -> Callable[[Any], None]:
    """Wrap a subscription callback so that no message can stop the node, and count what it stops.

    An exception a message provokes (a case the validation did not foresee) is counted in
    ``node.callback_errors[(topic, exception type name)]`` (a :class:`collections.Counter`; read
    it with :func:`callback_error_counts`) and logged, throttled, with its type and text (the
    texts of this workspace never contain key material); it is never propagated to the
    executor, where it would end the node — and, in ``mpc-privacy session``, every node on that
    executor. ``mpc-privacy session`` reports the counts in summary.json (``callback_errors``).
    """
    if not hasattr(node, "callback_errors"):
        node.callback_errors = Counter()
        node.callbacks_run = 0  # messages handled (with or without an error): progress, for quiescence

    def run(msg: Any) -> None:
        node.callbacks_run += 1
        try:
            callback(msg)
        except Exception as exc:  # the safety net itself: everything is caught on purpose, and counted
            node.callback_errors[(topic, type(exc).__name__)] += 1
            node.get_logger().error(f"{topic}: message dropped ({type(exc).__name__}: {exc})",
                                    throttle_duration_sec=2.0)

    return run


def callbacks_run(nodes: Iterable[Any]) -> int:
    """Messages the :func:`guarded` callbacks of ``nodes`` have handled so far (a progress count)."""
    return sum(int(getattr(node, "callbacks_run", 0)) for node in nodes)


def callback_error_counts(nodes: Iterable[Any]) -> dict[str, dict[str, dict[str, int]]]:
    """Exceptions :func:`guarded` caught, as ``{node name: {topic: {exception type: count}}}``.

    Nodes without any caught exception are left out, so a healthy run gives ``{}``. Counts of
    nodes of the same name (e.g. a cloud restarted during a session) are added up.
    """
    out: dict[str, dict[str, dict[str, int]]] = {}
    for node in nodes:
        counts = getattr(node, "callback_errors", None) or {}
        for (topic, exc_type), count in sorted(counts.items()):
            if count:
                per_topic = out.setdefault(str(node.get_name()), {}).setdefault(topic, {})
                per_topic[exc_type] = per_topic.get(exc_type, 0) + int(count)
    return out
