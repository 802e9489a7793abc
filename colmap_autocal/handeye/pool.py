"""Worker processes for the feasibility tests of the hand-eye branch and bound (Heller, Havlena, Pajdla, PAMI 2016).

Algorithm 3 tests every cube of a level independently (Algorithm 2), so the tests
run in a process pool.  Each worker gets the :class:`FeasibilityProblem` once (the
initializer) and then only batches of cube centres.  A worker dies with the process
that forked it (PR_SET_PDEATHSIG on Linux, and a parent check for a parent that died
before that), so a killed search leaves no orphans.
"""

from __future__ import annotations

import ctypes
import math
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

import numpy as np
from threadpoolctl import threadpool_limits

from colmap_autocal.handeye.algorithms import FeasibilityProblem, NodeOutcome
from colmap_autocal.handeye.axis_sets import axis_problem, cells_feasible

MAX_BATCH = 256  # cubes per vectorized feasibility call (larger batches amortize numpy's per-call cost)
MIN_CELL_BATCH = 128  # axis-set cells per worker call (smaller ones cost more to send than to test)

_WORKER_PROBLEM: FeasibilityProblem | None = None


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent(parent_pid: int | None) -> None:
    """Have the kernel SIGKILL this worker when the process that forked it dies.

    Without it a killed search (SIGKILL, e.g. a timeout) leaves its workers running,
    orphaned: nothing in them notices that the parent is gone.
    """
    if not sys.platform.startswith("linux"):
        return  # no equivalent elsewhere: workers still exit with a parent that shuts the pool down
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(ctypes.c_int(_PR_SET_PDEATHSIG), ctypes.c_ulong(signal.SIGKILL), ctypes.c_ulong(0),
                   ctypes.c_ulong(0), ctypes.c_ulong(0))
    except (OSError, AttributeError):
        return
    # The signal only comes for a death after prctl: a parent that died since the fork has
    # already left this worker re-parented, so it has to notice by itself.
    if parent_pid is not None and os.getppid() != parent_pid:
        os._exit(1)


def _init_worker(problem: FeasibilityProblem, parent_pid: int | None = None) -> None:
    _die_with_parent(parent_pid)
    global _WORKER_PROBLEM
    _WORKER_PROBLEM = problem
    # The matrix products are small: BLAS threads would only compete with the other workers.
    threadpool_limits(limits=1, user_api="blas")


def _run_batch(
    centers: np.ndarray, hints: np.ndarray, sigma: float, eps: float, problem: FeasibilityProblem | None = None
) -> list[NodeOutcome]:
    problem = problem if problem is not None else _WORKER_PROBLEM
    return problem.test_batch(centers, sigma, eps, hints)


def _run_cells(motion: int, centers: np.ndarray, radius: np.ndarray, eps: float, max_constraints: int,
               witness: np.ndarray, problem: FeasibilityProblem | None = None) -> tuple[np.ndarray, np.ndarray]:
    problem = problem if problem is not None else _WORKER_PROBLEM
    return cells_feasible(axis_problem(problem), motion, centers, radius, eps, max_constraints, witness)


class Tester:
    """Runs batches of feasibility tests in-process (workers=1) or in a process pool."""

    def __init__(self, problem: FeasibilityProblem, workers: int) -> None:
        self.problem = problem
        self.workers = workers
        self.pool = None
        self.seconds_per_cube = 0.0  # a worker's wall time per cube in the last batches run (0: none yet)
        if workers > 1:
            context = multiprocessing.get_context()
            # The death signal is tied to the thread that forks the worker: the pool forks from the thread
            # that submits (this one, which outlives the pool), or from the forkserver, whose parent we
            # cannot name but which exits itself when we die.
            parent = None if context.get_start_method() == "forkserver" else os.getpid()
            self.pool = ProcessPoolExecutor(
                max_workers=workers, mp_context=context, initializer=_init_worker, initargs=(problem, parent)
            )

    def test_cells(self, motion: int, centers: np.ndarray, radius: np.ndarray, eps: float, max_constraints: int,
                   witness: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """axis_sets.cells_feasible of motion ``motion`` for cells (centres (N, 3), radii (N,), witnesses (N, 3)),
        split over the workers."""
        n = len(centers)
        if self.pool is None or n < 2 * MIN_CELL_BATCH:
            return _run_cells(motion, centers, radius, eps, max_constraints, witness, self.problem)
        chunk = max(MIN_CELL_BATCH, math.ceil(n / (2 * self.workers)))
        futures = [self.pool.submit(_run_cells, motion, centers[a : a + chunk], radius[a : a + chunk], eps, max_constraints,
                                    witness[a : a + chunk]) for a in range(0, n, chunk)]
        results = [future.result() for future in futures]
        return np.concatenate([r[0] for r in results]), np.concatenate([r[1] for r in results])

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(cancel_futures=True)

    def run(
        self,
        centers: np.ndarray,
        hints: np.ndarray,
        sigma: float,
        eps_of: Callable[[], float],
        on_done: Callable[[slice, list[NodeOutcome]], None],
        should_stop: Callable[[], bool],
        seconds_left: Callable[[], float] | None = None,
    ) -> None:
        """Test ``centers``; eps_of() gives the current eps_min at submission, on_done(slice, outcomes).

        Once should_stop() holds, no batch is submitted and the ones not started are cancelled (their cubes stay
        untested, no on_done).  Given ``seconds_left`` (the time to a limit), batches shrink near it, at the rate
        measured last, so that the two each worker may hold end by then (with a factor 2 for the rate's spread):
        batches of MAX_BATCH cubes took 5 s on the planar case and overran a limit by up to 7 s.  Far from it they
        keep their size (larger batches share more t' between neighbours: batches of 1 s cost the planar search 30 %
        more CPU).
        """
        n = len(centers)
        if self.pool is None:
            for a in range(0, n, MAX_BATCH):
                sl = slice(a, min(n, a + MAX_BATCH))
                on_done(sl, _run_batch(centers[sl], hints[sl], sigma, eps_of(), self.problem))
                if should_stop():
                    return
            return
        largest = int(np.clip(math.ceil(n / (4 * self.workers)), 4, MAX_BATCH))
        start, done, submitted = time.perf_counter(), 0, 0
        pending = {}
        while submitted < n or pending:
            while submitted < n and len(pending) < 2 * self.workers and not should_stop():
                if done:
                    self.seconds_per_cube = (time.perf_counter() - start) * self.workers / done
                chunk = largest
                if seconds_left is not None and self.seconds_per_cube > 0:  # the last run's rate until this one's
                    chunk = int(np.clip(seconds_left() / (4 * self.seconds_per_cube), 4, largest))
                sl = slice(submitted, min(n, submitted + chunk))
                pending[self.pool.submit(_run_batch, centers[sl], hints[sl], sigma, eps_of())] = sl
                submitted = sl.stop
            if should_stop():
                for future in [f for f in pending if f.cancel()]:
                    del pending[future]
            if not pending:
                return
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                sl = pending.pop(future)
                done += sl.stop - sl.start
                on_done(sl, future.result())
            if should_stop():
                submitted = n
