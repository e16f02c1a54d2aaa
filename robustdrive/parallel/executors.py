"""Executors: run a group function over groups of tasks serially, in local processes or on Ray (DESIGN §8).

A *task* is any picklable object with a ``task_id`` (str) and a ``failed(reason, timings)`` method
that returns the task's failed result; a *result* is any picklable object with the ``task_id`` of
its task (bench's episode specs and results, training's data-collection shards, which are episode
specs too). The unit of work is a *group*: a tuple of tasks run together (the lockstep rollout
drives a group's episodes in one batch). ``fn(group)`` yields one result per task as each
finishes, and may yield :class:`Progress` (frames driven) in between, which executors pass on as
it comes; :class:`Each` turns a per-task function into a group function. All three executors
share one interface, :meth:`Executor.map_unordered`, which yields results as tasks finish. An
exception inside ``fn`` is caught where the group ran and fails the group's unfinished tasks with
its traceback, so one bad group never stops a run; a worker process that dies outright (segfault,
OOM kill, ``os._exit``) fails only the unfinished tasks of the group it was running.

``fn`` (and ``initializer``) must be picklable module-level callables: the process and Ray
executors send them to other interpreters by reference. Every executor runs ``fn`` with one torch
thread, so an episode's numerics do not depend on the executor.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from robustdrive.numerics import active_profile, profile_vars

EXECUTORS = ("serial", "process", "ray")

@dataclass(frozen=True)
class Progress:
    """A group's report of policy frames driven since its last report (for progress bars)."""

    frames: int


class Task(Protocol):
    """A unit of work an executor runs (e.g. bench's EpisodeSpec)."""

    @property
    def task_id(self) -> str: ...

    def failed(self, reason: str, timings: dict[str, Any]) -> Any:
        """The task's result when it could not run: ``reason`` (a traceback or a sentence) recorded."""


RunFn = Callable[[Task], Any]
Group = tuple[Task, ...]
GroupFn = Callable[[Group], Iterable[Any]]
Initializer = Callable[..., Any]

_THREAD_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerInitError(RuntimeError):
    """A worker could not start (its initializer raised, or it died during start-up)."""


def _got(result: Any) -> str:
    """What a task function returned, for the error of a result that is not its task's."""
    task_id = getattr(result, "task_id", None)
    return f"a result for {task_id}" if isinstance(task_id, str) else type(result).__name__


def _safe_call(fn: RunFn, task: Task) -> Any:
    """Run ``fn(task)``, turning an exception or a malformed return value into a failed result."""
    start = time.perf_counter()
    try:
        result = fn(task)
    except Exception:
        return task.failed(traceback.format_exc(), {"wall_s": time.perf_counter() - start})
    if getattr(result, "task_id", None) != task.task_id:
        return task.failed(f"{getattr(fn, '__qualname__', fn)!s} returned {_got(result)}, not a result for {task.task_id}",
                           {"wall_s": time.perf_counter() - start})
    return result


@dataclass(frozen=True)
class Each:
    """A group function that runs a per-task function on each task of the group in turn."""

    fn: RunFn

    def __call__(self, group: Group) -> Iterator[Any]:
        for task in group:
            yield _safe_call(self.fn, task)


def _safe_run(fn: GroupFn, group: Group) -> Iterator[Any]:
    """Yield ``fn(group)``'s results (and progress); an exception, or a result for no unfinished task
    of the group, fails the group's unfinished tasks, and a task ``fn`` left without a result is
    failed too."""
    start = time.perf_counter()
    pending = {task.task_id: task for task in group}
    try:
        for result in fn(group):
            if isinstance(result, Progress):
                yield result
                continue
            if getattr(result, "task_id", None) not in pending:
                raise RuntimeError(f"{getattr(fn, '__qualname__', fn)!s} returned {_got(result)}, not a result for an "
                                   f"unfinished task of its group")
            del pending[result.task_id]
            yield result
    except Exception:
        reason = traceback.format_exc()
    else:
        reason = f"{getattr(fn, '__qualname__', fn)!s} returned no result for this task"
    for task in pending.values():
        yield task.failed(reason, {"wall_s": time.perf_counter() - start})


def _set_torch_threads(n: int | None) -> int | None:
    """Set torch's intra-op threads (where torch is installed) and return the previous count: every
    executor drives with one thread, so an episode's numerics do not depend on the executor."""
    if n is None or importlib.util.find_spec("torch") is None:
        return None
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    return previous


def _init_worker(initializer: Initializer | None, initargs: tuple[Any, ...]) -> None:
    """Per-worker set-up: one torch thread (workers already fill the cores), then ``initializer``."""
    _set_torch_threads(1)
    if initializer is not None:
        initializer(*initargs)


def _check_picklable(obj: object, what: str) -> None:
    try:
        pickle.dumps(obj)
    except Exception as exc:
        raise TypeError(f"{what} must be a picklable module-level callable, got {obj!r} ({exc})") from None


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "unknown exit code"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def default_workers() -> int:
    """CPUs this process may use (respects affinity masks and container CPU sets)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


class Executor(ABC):
    """Runs a group function over groups of tasks; see the module docstring for the guarantees."""

    name: str
    workers: int | None = 1  # groups run at once (None: as many as the cluster has CPUs)

    @abstractmethod
    def map_unordered(self, fn: GroupFn, groups: Iterable[Group]) -> Iterator[Any]:
        """Yield one result per task of every group, in completion order (and the groups' progress)."""


class SerialExecutor(Executor):
    """Runs tasks one after another in this process (debugging, tests, one-core machines)."""

    name = "serial"

    def __init__(self, initializer: Initializer | None = None, initargs: tuple[Any, ...] = ()) -> None:
        self.initializer = initializer
        self.initargs = tuple(initargs)
        self._initialized = False

    def map_unordered(self, fn: GroupFn, groups: Iterable[Group]) -> Iterator[Any]:
        if not self._initialized and self.initializer is not None:
            self.initializer(*self.initargs)
        self._initialized = True
        for group in groups:
            previous = _set_torch_threads(1)
            try:
                yield from _safe_run(fn, tuple(group))
            finally:
                _set_torch_threads(previous)

    def __repr__(self) -> str:
        return "SerialExecutor()"


_PR_SET_PDEATHSIG = 1  # prctl(2) option: the signal this process gets when its parent thread exits


def _die_with_parent() -> None:
    """Have Linux kill this worker when the process that spawned it ends, however it ends (SIGKILL
    and SIGTERM included): otherwise an orphan drives its group to the end for a store nobody
    writes any more, taking a core from the rerun. A parent already gone ends the worker here."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL))
    parent = multiprocessing.parent_process()
    if parent is not None and os.getppid() != parent.pid:
        os._exit(1)


def _worker_main(
    conn: multiprocessing.connection.Connection,
    fn: GroupFn,
    initializer: Initializer | None,
    initargs: tuple[Any, ...],
) -> None:
    """Worker loop: initialise, say "ready", then run one group per message (a message per finished
    task, then "done") until told to stop."""
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which stops the workers
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # blocked while the parent spawned us (_child_env)
    try:
        _init_worker(initializer, initargs)
    except BaseException:
        conn.send(("init_error", traceback.format_exc()))
        return
    conn.send(("ready", None))
    while True:
        try:
            group = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if group is None:
            return
        tasks = {task.task_id: task for task in group}
        for result in _safe_run(fn, group):
            try:
                conn.send(("result", result))
            except (BrokenPipeError, EOFError, ConnectionError):
                return
            except Exception:  # the result itself could not be pickled (Progress always can)
                reason = f"the result could not be sent to the parent process:\n{traceback.format_exc()}"
                try:
                    conn.send(("result", tasks[result.task_id].failed(reason, getattr(result, "timings", {}))))
                except OSError:
                    return
        try:
            conn.send(("done", None))
        except OSError:
            return


@dataclass(eq=False)
class _Worker:
    """Parent-side handle of one worker process and the unfinished tasks of its group."""

    process: Any  # multiprocessing.context.SpawnProcess
    conn: multiprocessing.connection.Connection
    ready: bool = False
    group: dict[str, Task] | None = None  # the group's tasks without a result yet; None when idle
    started: float = field(default_factory=time.perf_counter)

    def assign(self, group: Group) -> bool:
        """Send ``group`` to the worker; False if it is already gone (its death is handled by the loop)."""
        try:
            self.conn.send(group)
        except OSError:
            return False
        self.group = {task.task_id: task for task in group}
        self.started = time.perf_counter()
        return True

    def stop(self) -> None:
        """Ask an idle worker to exit, terminate a busy one, and reap it."""
        if self.group is None and self.process.is_alive():
            try:
                self.conn.send(None)
            except OSError:
                pass
        else:
            self.process.terminate()
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


@contextmanager
def _child_env() -> Iterator[None]:
    """While a child is spawned: BLAS/OpenMP thread counts 1, and SIGINT blocked (in the main
    thread), so the child inherits both. A Ctrl-C meanwhile stays pending: the parent gets it as
    soon as the child is started (ignoring SIGINT here instead would lose a Ctrl-C that lands during
    a slow spawn, and the run would go on to its end), while the child, started with SIGINT blocked,
    ignores it in :func:`_worker_main` before unblocking it, so a Ctrl-C during its start-up
    imports prints no traceback there; the parent handles it and stops the workers."""
    saved = {var: os.environ.get(var) for var in _THREAD_ENV_VARS}
    os.environ.update({var: "1" for var in _THREAD_ENV_VARS})
    main = threading.current_thread() is threading.main_thread()
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if main else None
    try:
        yield
    finally:
        for var, value in saved.items():
            if value is None:
                os.environ.pop(var, None)
            else:
                os.environ[var] = value
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)  # last: a pending Ctrl-C raises here


class ProcessExecutor(Executor):
    """Runs groups in ``workers`` spawned processes on this machine, one group per worker at a time.

    Spawn (not fork) keeps CUDA and threaded libraries safe. Each worker limits torch (and BLAS) to
    one thread and runs ``initializer(*initargs)`` once, e.g. to load the model. The executor tracks
    which tasks of its group each worker has not finished, so a worker that dies fails exactly
    those and is replaced, while the other workers carry on (a ``ProcessPoolExecutor`` would break
    as a whole and lose every task in flight).
    """

    name = "process"

    def __init__(self, workers: int, initializer: Initializer | None = None, initargs: tuple[Any, ...] = ()) -> None:
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.workers = workers
        self.initializer = initializer
        self.initargs = tuple(initargs)

    def _start(self, ctx: Any, fn: GroupFn) -> _Worker:
        parent_conn, child_conn = ctx.Pipe(duplex=True)
        process = ctx.Process(
            target=_worker_main,
            args=(child_conn, fn, self.initializer, self.initargs),
            name="robustdrive-worker",
            daemon=True,
        )
        with _child_env():
            process.start()
        child_conn.close()
        return _Worker(process=process, conn=parent_conn)

    def map_unordered(self, fn: GroupFn, groups: Iterable[Group]) -> Iterator[Any]:
        pending = deque(tuple(g) for g in groups)
        if not pending:
            return
        _check_picklable(fn, "fn")
        _check_picklable((self.initializer, self.initargs), "initializer (with initargs)")
        ctx = multiprocessing.get_context("spawn")
        workers: list[_Worker] = []
        idle_deaths = 0
        try:
            workers.extend(self._start(ctx, fn) for _ in range(min(self.workers, len(pending))))
            while pending or any(w.group is not None for w in workers):
                for w in workers:
                    if w.ready and w.group is None and pending:
                        group = pending.popleft()
                        if not w.assign(group):
                            pending.appendleft(group)
                handles = [w.conn for w in workers] + [w.process.sentinel for w in workers]
                ready = set(multiprocessing.connection.wait(handles))
                for w in list(workers):
                    if w.conn in ready:
                        try:
                            kind, payload = w.conn.recv()
                        except (EOFError, OSError):
                            kind, payload = "died", None
                        except Exception:  # a whole message arrived but cannot be unpickled here
                            kind, payload = "unreadable", traceback.format_exc()
                    elif w.process.sentinel in ready:
                        kind, payload = "died", None
                    else:
                        continue
                    if kind == "ready":
                        w.ready = True
                    elif kind == "init_error":
                        raise WorkerInitError(f"the worker initializer failed:\n{payload}")
                    elif kind == "result" and w.group is not None:
                        if not isinstance(payload, Progress):
                            w.group.pop(payload.task_id, None)
                        yield payload
                    elif kind == "done":
                        w.group = None
                    elif kind == "unreadable" and w.group is not None:
                        # which task it was is unknown: the group's unfinished ones fail, a rerun runs them
                        reason = f"a result could not be unpickled in the parent process:\n{payload}"
                        for task in w.group.values():
                            yield task.failed(reason, {"wall_s": time.perf_counter() - w.started})
                        w.group = {}
                    else:
                        if w.ready and w.group is None:
                            idle_deaths += 1
                            if idle_deaths > 3 * self.workers:
                                raise WorkerInitError("worker processes keep dying while idle; see their output above")
                        yield from self._replace_dead(ctx, fn, workers, w, bool(pending))
        finally:
            for w in workers:
                w.stop()

    def _replace_dead(
        self, ctx: Any, fn: GroupFn, workers: list[_Worker], w: _Worker, more_work: bool
    ) -> Iterator[Any]:
        """Reap a dead worker, fail its group's unfinished tasks, and start a replacement if work remains."""
        index = workers.index(w)
        w.process.join(timeout=5)
        if w.process.is_alive():  # its pipe broke but the process hangs on: make sure it is gone
            w.process.kill()
            w.process.join()
        exit_text = _describe_exit(w.process.exitcode)
        w.conn.close()
        if not w.ready:
            raise WorkerInitError(
                f"a worker process died during start-up ({exit_text}); see its output above. fn and initializer "
                "must be importable module-level callables, and a script that starts a run needs an "
                "`if __name__ == \"__main__\":` guard"
            )
        if more_work:
            workers[index] = self._start(ctx, fn)
        else:
            workers.pop(index)
        for task in (w.group or {}).values():
            reason = f"the worker process (pid {w.process.pid}) died ({exit_text}) while running {task.task_id}"
            yield task.failed(reason, {"wall_s": time.perf_counter() - w.started})

    def __repr__(self) -> str:
        return f"ProcessExecutor(workers={self.workers})"


_RAY_INITIALIZED: set[bytes] = set()


def _ray_task(
    fn: GroupFn, group: Group, initializer: Initializer | None, initargs: tuple[Any, ...]
) -> tuple[str, Any]:
    """Body of one Ray task: initialise this Ray worker process once, then run the group."""
    key = pickle.dumps((initializer, initargs))
    if key not in _RAY_INITIALIZED:
        try:
            _init_worker(initializer, initargs)
        except BaseException:
            return "init_error", traceback.format_exc()
        _RAY_INITIALIZED.add(key)
    return "result", list(_safe_run(fn, group))


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ImportError(
            "the ray executor needs Ray, which is not installed; run `pip install robustdrive[ray]` "
            "or use --executor process"
        ) from None
    return ray


class RayExecutor(Executor):
    """Runs groups as Ray tasks (one CPU each) on a local or remote Ray cluster; a group's results
    arrive together when it finishes.

    ``address`` goes to ``ray.init`` (``None``: ``RAY_ADDRESS`` or a new local cluster; ``"auto"``:
    the running cluster). At most ``workers`` groups run at once (default: the cluster's CPUs).
    Tasks are not retried by Ray: a crashed worker fails its group's tasks, which a rerun retries.
    The code of ``fn`` must be importable on every node.
    """

    name = "ray"

    def __init__(
        self,
        address: str | None = None,
        workers: int | None = None,
        initializer: Initializer | None = None,
        initargs: tuple[Any, ...] = (),
    ) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.address = address
        self.workers = workers
        self.initializer = initializer
        self.initargs = tuple(initargs)

    def map_unordered(self, fn: GroupFn, groups: Iterable[Group]) -> Iterator[Any]:
        pending = deque(tuple(g) for g in groups)
        if not pending:
            return
        ray = _import_ray()
        _check_picklable(fn, "fn")
        _check_picklable((self.initializer, self.initargs), "initializer (with initargs)")
        if not ray.is_initialized():
            ray.init(address=self.address, ignore_reinit_error=True)
        limit = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        # Ray's workers do not inherit this process's environment: a numeric profile travels in theirs
        env = profile_vars(active_profile())
        task = ray.remote(_ray_task).options(num_cpus=1, max_retries=0, **({"runtime_env": {"env_vars": env}} if env else {}))
        in_flight: dict[Any, tuple[Group, float]] = {}
        try:
            while pending or in_flight:
                while pending and len(in_flight) < limit:
                    group = pending.popleft()
                    in_flight[task.remote(fn, group, self.initializer, self.initargs)] = (group, time.perf_counter())
                done, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in done:
                    group, started = in_flight.pop(ref)
                    try:
                        kind, payload = ray.get(ref)
                    except Exception:
                        reason = f"the Ray task for {group[0].task_id} and its group failed:\n{traceback.format_exc()}"
                        for item in group:
                            yield item.failed(reason, {"wall_s": time.perf_counter() - started})
                        continue
                    if kind == "init_error":
                        raise WorkerInitError(f"the worker initializer failed on a Ray worker:\n{payload}")
                    yield from payload
        finally:
            for ref in in_flight:
                try:
                    ray.cancel(ref, force=True)
                except Exception:
                    pass

    def __repr__(self) -> str:
        return f"RayExecutor(address={self.address!r}, workers={self.workers})"


def make_executor(
    name: str,
    workers: int | None = None,
    address: str | None = None,
    *,
    initializer: Initializer | None = None,
    initargs: tuple[Any, ...] = (),
) -> Executor:
    """Build an executor by name (``serial``, ``process`` or ``ray``), as ``--executor`` selects.

    ``workers`` defaults to the usable CPUs for ``process`` and to the cluster's CPUs for ``ray``;
    ``address`` only applies to ``ray``.
    """
    key = name.strip().lower()
    if key not in EXECUTORS:
        raise ValueError(f"unknown executor {name!r}; choose one of: {', '.join(EXECUTORS)}")
    if address is not None and key != "ray":
        raise ValueError(f"an address only applies to the ray executor, not {key!r}")
    if key == "serial":
        return SerialExecutor(initializer, initargs)
    if key == "process":
        return ProcessExecutor(workers or default_workers(), initializer, initargs)
    return RayExecutor(address, workers, initializer, initargs)
