"""Where scene jobs run: a pool of processes on this machine, or Ray tasks.

Both engines run :func:`run_logged` (one scene, its output appended to
``logs/<id>.log``, torch limited to the worker's threads) and hand each
:class:`~.job.SceneOutcome` to the driver's callback, which alone writes
the status file. One scene's error never stops the others: an exception
becomes a ``failed`` outcome in the worker, and a worker that dies (out of
memory, killed) a ``failed`` outcome in the driver.

This module imports neither torch nor Ray at the top: the driver stays
light, and Ray is needed only for its engine.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Literal

from ..io import check_write, make_folder, record_write
from ..options import JsonConfig, nonnegative, positive
from .job import BuildConfig, SceneOutcome
from .layout import DatasetLayout
from .manifest import SceneEntry

#: the outcome of a scene another builder holds (not a finished attempt: no status line)
BUSY = "busy"

OnResult = Callable[[SceneEntry, SceneOutcome], None]


@dataclass(frozen=True)
class EngineConfig(JsonConfig):
    """Where and how wide the scene jobs run.

    Attributes:
        engine: local (a process per scene on this machine) or ray.
        workers: scenes at once (local), or the CPUs a local Ray starts with
            divided by threads_per_worker.
        threads_per_worker: torch threads of each scene job (default: the
            cores divided by the workers, so workers do not oversubscribe).
        address: Ray: an existing cluster's address (auto, or host:port);
            none starts a local Ray for the run.
        num_cpus: Ray: CPUs reserved per scene (default threads_per_worker).
        num_gpus: Ray: GPUs reserved per scene.
        max_retries: Ray: reruns of a scene whose worker was lost.
        max_pending: Ray: tasks submitted ahead of the finished ones
            (default 2 x workers; a large dataset is never queued at once).
    """

    engine: Literal["local", "ray"] = "local"
    workers: int = positive(1)
    threads_per_worker: int | None = positive(None)
    address: str | None = None
    num_cpus: float | None = positive(None)
    num_gpus: float = nonnegative(0.0)
    max_retries: int = nonnegative(2)
    max_pending: int | None = positive(None)

    @property
    def threads(self) -> int:
        return self.threads_per_worker or max(1, (os.cpu_count() or 1) // self.workers)


#: one scene's job: ``work(entry, dataset, config, show_progress) -> SceneOutcome``
#: (a module-level function, so a spawned process or a Ray task can take it)
Work = Callable[..., SceneOutcome]


def run_logged(entry, dataset: str, config, threads: int, work: Work | None = None) -> SceneOutcome:
    """``work`` (default :func:`~.job.build_scene`) on one entry (anything
    with an ``id``) in this process, with stdout and stderr appended to the
    scene's log (``DatasetLayout(dataset).log(id)``) and ``threads`` torch
    threads; an exception is returned as a ``failed`` outcome (its
    traceback in the log)."""
    os.environ["OMP_NUM_THREADS"] = str(threads)
    import torch

    from .job import SceneBusy, build_scene

    work = work or build_scene
    torch.set_num_threads(threads)
    log = DatasetLayout(dataset).log(entry.id)
    make_folder(log.parent)
    check_write(log, append=True)
    sys.stdout.flush()
    sys.stderr.flush()
    # Both the file descriptors (C++ and library output) and Python's streams.
    saved_fds, saved_streams = (os.dup(1), os.dup(2)), (sys.stdout, sys.stderr)
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    record_write(log, append=True)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    stream = open(os.dup(fd), "a", buffering=1)
    sys.stdout = sys.stderr = stream
    start = time.perf_counter()
    try:
        return work(entry, dataset, config, show_progress=True)
    except SceneBusy as e:
        return SceneOutcome(entry.id, BUSY, str(e))
    except Exception as e:  # one scene's error must not stop the others
        traceback.print_exc()
        reason = f"{type(e).__name__}: {' '.join(str(e).split())}"[:500]
        return SceneOutcome(entry.id, "failed", reason, time.perf_counter() - start)
    finally:
        stream.close()
        sys.stdout, sys.stderr = saved_streams
        os.dup2(saved_fds[0], 1)
        os.dup2(saved_fds[1], 2)
        for f in (fd, *saved_fds):
            os.close(f)


def run_jobs(
    jobs: Sequence[SceneEntry],
    dataset,
    config: BuildConfig,
    engine: EngineConfig,
    on_result: OnResult,
    work: Work | None = None,
) -> None:
    """Run ``work`` (default: the builder's :func:`~.job.build_scene`) on
    every job on ``engine``; ``on_result`` is called in this process as each
    scene finishes. Ctrl-C stops the running jobs (their checkpoints stay)
    and is raised again."""
    if engine.engine == "ray":
        _run_ray(jobs, str(dataset), config, engine, on_result, work)
    else:
        _run_local(jobs, str(dataset), config, engine, on_result, work)


def _child(entry, dataset: str, config, threads: int, work: Work | None, conn) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver stops its workers
    conn.send(run_logged(entry, dataset, config, threads, work))
    conn.close()


def _run_local(jobs, dataset: str, config, engine: EngineConfig, on_result: OnResult, work: Work | None) -> None:
    # A fresh process per scene: its memory goes back when it ends, and an
    # out-of-memory kill takes only that scene.
    ctx = mp.get_context("spawn")
    pending = list(jobs)
    running: dict = {}  # receiving end -> (entry, process, start)
    try:
        while pending or running:
            while pending and len(running) < engine.workers:
                entry = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(
                    target=_child, args=(entry, dataset, config, engine.threads, work, send), name=f"scene-{entry.id}"
                )
                proc.start()
                send.close()
                running[recv] = (entry, proc, time.perf_counter())
            for recv in wait(list(running)):
                entry, proc, start = running.pop(recv)
                try:
                    outcome = recv.recv()
                except EOFError:  # the worker died without an answer
                    outcome = None
                recv.close()
                proc.join()
                if outcome is None:
                    outcome = SceneOutcome(entry.id, "failed", _death(proc.exitcode), time.perf_counter() - start)
                on_result(entry, outcome)
    except BaseException:
        for _, proc, _ in running.values():
            proc.terminate()
        for _, proc, _ in running.values():
            proc.join(10)
            if proc.is_alive():
                proc.kill()
        raise


def _death(exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        sig = -exitcode
        name = signal.Signals(sig).name if sig in signal.Signals._value2member_map_ else str(sig)
        hint = " (out of memory? the kernel's OOM killer sends SIGKILL)" if sig == signal.SIGKILL else ""
        return f"the worker was killed by {name}{hint}"
    return f"the worker exited with status {exitcode} without a result (see its log)"


def _die_with_parent() -> None:
    """Linux: this worker gets SIGKILL when the builder dies, so a killed
    builder leaves no orphan working on a scene a re-run will take up."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)


def _start_ray(ray, engine: EngineConfig, threads: int) -> None:
    """Connect to ``engine.address``, or start a local Ray of ``workers x
    threads`` CPUs. ``RAY_ADDRESS`` alone is not taken as a wish to use a
    cluster (Ray would refuse the local CPU count beside it): it is refused,
    naming both ways on; a failed start is one line too."""
    from ..errors import InputError

    env = os.environ.get("RAY_ADDRESS")
    if env and not engine.address:
        raise InputError(
            None,
            f"RAY_ADDRESS is set ({env}) but no Ray address was given",
            "give ${address} auto to build on that cluster, or unset RAY_ADDRESS to start a local Ray",
        )
    kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        if engine.address:
            ray.init(address=engine.address, **kwargs)
        else:
            ray.init(num_cpus=engine.workers * threads, **kwargs)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise InputError(
            None,
            f"Ray could not start{' at ' + engine.address if engine.address else ''} ({type(e).__name__}: "
            f"{' '.join(str(e).split())[:200]})",
            "check the cluster and ${address}",
        ) from None


def _ray_task(entry, dataset: str, config, threads: int, work: Work | None) -> SceneOutcome:
    return run_logged(entry, dataset, config, threads, work)


def _run_ray(jobs, dataset: str, config, engine: EngineConfig, on_result: OnResult, work: Work | None) -> None:
    try:
        import ray
    except ImportError:
        from ..errors import InputError

        raise InputError(
            None,
            "the Ray engine (${engine} ray) needs Ray, which is not installed",
            "install the extra: PERFCEPTION_EXTRAS=test,ray scripts/setup.sh (or pip install 'ray>=2.61')",
        ) from None
    threads = engine.threads
    started = not ray.is_initialized()
    if started:
        _start_ray(ray, engine, threads)
    task = ray.remote(_ray_task).options(
        num_cpus=engine.num_cpus or threads, num_gpus=engine.num_gpus, max_retries=engine.max_retries
    )
    cap = engine.max_pending or 2 * engine.workers
    pending: dict = {}  # object ref -> (entry, submitted)
    queue = list(jobs)
    try:
        while queue or pending:
            while queue and len(pending) < cap:
                entry = queue.pop(0)
                pending[task.remote(entry, dataset, config, threads, work)] = (entry, time.perf_counter())
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                entry, start = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as e:  # a lost worker after max_retries, or a task error
                    reason = f"ray: {type(e).__name__}: {' '.join(str(e).split())}"[:500]
                    outcome = SceneOutcome(entry.id, "failed", reason, time.perf_counter() - start)
                on_result(entry, outcome)
    except BaseException:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
