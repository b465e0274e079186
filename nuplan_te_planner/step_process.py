"""The planner step in a process of its own, for hosts that run planners in threads.

Why: a host that runs several simulations in threads of one process (nuPlan's ``single_machine_thread_pool``, a
gRPC server's thread pool) makes the step share the interpreter's lock (the GIL) with the other threads. Every torch
and numpy call that releases the GIL must take it back afterwards, and while another thread computes in Python
that waits up to the interpreter's switch interval (5 ms); a step makes hundreds of such calls (the model's layers,
the scorer's arrays, shapely's queries). In a process of its own the step holds its own interpreter: the host's
thread pays one hand-off per step (the wait on the pipe), whatever the other threads do. The host's interpreter
settings are left alone.

:class:`StepProcess` runs a :class:`~nuplan_te_planner.planner.TEPlanner` built from a :class:`PlannerSpec` in a
child Python (this module's :func:`main`; the host's ``__main__`` is not re-imported) and answers
``plan(scene)`` with the same :class:`~nuplan_te_planner.planner.PlanResult` the planner gives in-process (the same
code on the same inputs with the same torch threads: the same floats). Messages are length-prefixed pickles over
the child's stdin / stdout, between this process and the child it started, never from elsewhere.

:func:`thread_step_process` gives each host thread its own child per spec and keeps it for the thread's later
planners: a thread runs one simulation at a time, so one child per thread serves every scenario the thread runs
without a start-up (torch import and checkpoint load, about 2 s) per scenario. A child that dies is replaced at the
next call; children end with their thread or with the host.

Costs: one interpreter with torch and the model per host thread (about 0.4 GB each), a start-up per thread and
spec, and a pickle of the scene and of the result per step (under 1 ms for the dense benchmark scene).
"""

from __future__ import annotations

import logging
import os
import pickle
import struct
import subprocess
import sys
import threading
import traceback
import weakref
from dataclasses import dataclass
from typing import IO, Any, Dict, Optional, Sequence, Tuple

logger = logging.getLogger(__name__)

#: How the devkit planner places its step (``step_process`` of its Hydra config): ``auto`` runs it in a child process
#: when the planner is set up in a thread that is not the main thread (a thread pool), in-process otherwise.
STEP_PROCESS_MODES = ("auto", "always", "never")

#: :meth:`StepProcess.plan`'s default: the gate thresholds of the spec's config.
SPEC_THRESHOLDS = object()

_HEADER = struct.Struct("<Q")
#: Where this package was imported from: the child finds it there too, after its own path (a host that put the
#: package on ``sys.path`` by hand gets the same package; an installed one is found first either way).
_PACKAGE_PARENT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_CHILD_MAIN = (
    "import sys; sys.path.append({package_parent!r}); "
    "from nuplan_te_planner.step_process import main; sys.exit(main())"
)
#: Seconds to wait for a child to finish after its pipe closed, before it is killed.
_EXIT_GRACE_S = 5.0


class StepProcessError(RuntimeError):
    """The child process could not start, or its step raised (the child's traceback is in the message)."""


class StepProcessDied(StepProcessError):
    """The child process ended during a call (killed, out of memory, crashed); the next call needs another."""


@dataclass(frozen=True)
class PlannerSpec:
    """What builds a :class:`~nuplan_te_planner.planner.TEPlanner`, here or in a child process.

    :param checkpoint_path: a GameFormer-Planner state dict; None: random weights from ``seed``.
    :param config: the planner's settings (:class:`~nuplan_te_planner.planner.PlannerConfig`).
    :param seed: torch seed of the random weights.
    :param torch_threads: torch's intra-op threads in the process that runs the step (None: leave torch's setting;
        a child then takes the host's current count, so that it computes as the host would).
    :param log_level: the level of the child's ``nuplan_te_planner`` logger (its records go to the host's stderr).
    """

    checkpoint_path: Optional[str]
    config: Any  # PlannerConfig (not imported here, so that a host imports torch only when it builds a planner)
    seed: int = 0
    torch_threads: Optional[int] = None
    log_level: int = logging.WARNING

    def build(self):
        """The planner this spec describes (in the calling process)."""
        import torch

        from nuplan_te_planner.model import GameFormer
        from nuplan_te_planner.planner import TEPlanner

        if self.torch_threads is not None:
            torch.set_num_threads(int(self.torch_threads))
        if self.checkpoint_path is None:
            torch.manual_seed(self.seed)
            return TEPlanner(GameFormer().eval(), config=self.config)
        return TEPlanner(checkpoint_path=self.checkpoint_path, config=self.config)


def _write(stream: IO[bytes], message: Any) -> None:
    payload = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(_HEADER.pack(len(payload)) + payload)
    stream.flush()


def _read(stream: IO[bytes]) -> Any:
    """The next message; EOFError when the other side closed the pipe."""
    header = stream.read(_HEADER.size)
    if len(header) < _HEADER.size:
        raise EOFError("the pipe closed")
    (size,) = _HEADER.unpack(header)
    payload = stream.read(size)
    if len(payload) < size:
        raise EOFError("the pipe closed mid-message")
    return pickle.loads(payload)


class StepProcess:
    """A :class:`~nuplan_te_planner.planner.TEPlanner` in a child process; see the module docstring.

    :raises FileNotFoundError: when the spec's checkpoint is not a file.
    :raises StepProcessError: when the child cannot start or build the planner (the child's error is in the
        message).
    """

    def __init__(self, spec: PlannerSpec) -> None:
        import torch

        if spec.checkpoint_path is not None and not os.path.isfile(spec.checkpoint_path):
            raise FileNotFoundError(f"checkpoint not found: {spec.checkpoint_path}")
        if spec.torch_threads is None:  # compute as the host would: its current thread count
            from dataclasses import replace

            spec = replace(spec, torch_threads=torch.get_num_threads())
        self.spec = spec
        self._thresholds: Optional[Tuple[float, ...]] = spec.config.thresholds
        self._lock = threading.Lock()  # one message exchange at a time
        self._process = subprocess.Popen(
            [sys.executable, "-c", _CHILD_MAIN.format(package_parent=_PACKAGE_PARENT)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=dict(os.environ),
        )
        self._finalizer = weakref.finalize(self, _stop_child, self._process)
        try:
            _write(self._process.stdin, spec)
            kind, detail = _read(self._process.stdout)
        except (EOFError, OSError) as error:
            self.close()
            raise StepProcessError(f"the step process exited while starting (exit code {self._exit_code()})") from error
        if kind != "ready":
            self.close()
            raise StepProcessError(f"the step process could not build the planner:\n{detail}")
        self.pid = self._process.pid

    @property
    def alive(self) -> bool:
        return self._process.poll() is None

    def _exit_code(self) -> Optional[int]:
        try:
            return self._process.wait(timeout=_EXIT_GRACE_S)
        except subprocess.TimeoutExpired:
            return None

    def _call(self, message: Tuple[str, Any]) -> Any:
        with self._lock:
            try:
                _write(self._process.stdin, message)
                kind, payload = _read(self._process.stdout)
            except (EOFError, OSError) as error:
                code = self._exit_code()
                self.close()
                raise StepProcessDied(f"the step process died (exit code {code})") from error
        if kind == "error":
            raise StepProcessError(f"the planner step raised in the step process:\n{payload}")
        return payload

    def plan(self, scene, thresholds: Any = SPEC_THRESHOLDS, committed_lane_id: Optional[str] = None):
        """:meth:`TEPlanner.plan <nuplan_te_planner.planner.TEPlanner.plan>` in the child with these gate
        thresholds (None: gate off; default: the spec's) and the lane of a lane change under way. Several planners
        may share a child (one per thread), so each step names both; the child switches thresholds only when they
        change and keeps nothing else between steps."""
        if thresholds is SPEC_THRESHOLDS:
            thresholds = self.spec.config.thresholds
        self.set_thresholds(thresholds)
        return self._call(("plan", (scene, committed_lane_id)))

    def set_thresholds(self, thresholds: Optional[Sequence[float]]) -> None:
        """Change the child planner's gate thresholds (None: gate off); nothing to send when they are the same."""
        wanted = None if thresholds is None else tuple(float(t) for t in thresholds)
        if wanted != self._thresholds:
            self._call(("thresholds", wanted))
            self._thresholds = wanted

    def close(self) -> None:
        """End the child (closing its pipe; killed when it does not exit within a few seconds)."""
        self._finalizer()


def _stop_child(process: subprocess.Popen) -> None:
    for stream in (process.stdin, process.stdout):
        try:
            stream.close()
        except OSError:  # the child already gone: its pipe may be broken
            pass
    try:
        process.wait(timeout=_EXIT_GRACE_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


_threads = threading.local()


def thread_step_process(spec: PlannerSpec) -> StepProcess:
    """The calling thread's child for ``spec``: started on first use, replaced when it died, kept for the thread's
    later planners (see the module docstring)."""
    children: Dict[bytes, StepProcess] = getattr(_threads, "children", None)
    if children is None:
        children = _threads.children = {}
    key = pickle.dumps(spec, protocol=pickle.HIGHEST_PROTOCOL)
    child = children.get(key)
    if child is None or not child.alive:
        if child is not None:
            logger.warning("te_planner: the step process %d of this thread is gone; starting another", child.pid)
        child = children[key] = StepProcess(spec)
        logger.info(
            "te_planner: the planner step of thread %s runs in step process %d",
            threading.current_thread().name,
            child.pid,
        )
    return child


def _serve(commands: IO[bytes], answers: IO[bytes]) -> int:
    """The child's loop: build the planner from the first message, then answer plan / thresholds messages until
    the host closes the pipe."""
    spec: PlannerSpec = _read(commands)
    logging.basicConfig(level=spec.log_level, format="%(levelname)s %(name)s [step process %(process)d] %(message)s")
    logging.getLogger("nuplan_te_planner").setLevel(spec.log_level)
    try:
        planner = spec.build()
    except Exception:  # the host raises it with this traceback
        _write(answers, ("error", traceback.format_exc()))
        return 1
    _write(answers, ("ready", None))
    while True:
        try:
            kind, payload = _read(commands)
        except EOFError:
            return 0
        try:
            if kind == "plan":
                answer = planner.plan(*payload)
            elif kind == "thresholds":
                answer = planner.set_thresholds(payload)
            else:
                raise ValueError(f"unknown message {kind!r}")
        except Exception:  # the host raises it with this traceback, as an in-process step would raise
            _write(answers, ("error", traceback.format_exc()))
            continue
        _write(answers, ("ok", answer))


def main() -> int:
    commands, answers = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # the pipe carries messages only: anything printed goes to the host's stderr
    return _serve(commands, answers)


if __name__ == "__main__":
    sys.exit(main())
