"""``forked_map``: a function over items in forked worker processes, results streamed back in order.

Forked, not spawned: the workers inherit the parent's windows, parameters and noise bank without pickling
them, and start at once. Item i runs in worker ``i % workers`` (so the items of a worker are fixed by their
positions, not by timing), each worker with one torch thread, and a worker's next result waits in its pipe
until the parent has taken the previous one: at most ``workers`` results are in flight, so memory does not
grow with the number of items.
"""
from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")


def forked_map(fn: Callable[[T], R], items: Sequence[T], workers: int,
               meanwhile: Callable[[], None] | None = None) -> Iterator[R]:
    """``fn(item)`` for each of ``items``, in order: here when ``workers`` <= 1, else in ``workers`` forked
    processes (module docstring). ``meanwhile()``: called here once, after the workers have started (first,
    without workers). An exception in a worker is raised here (a ``RuntimeError`` naming it when it cannot be
    pickled), as is one of ``meanwhile``; the workers are stopped when the iterator ends, fails or is closed."""
    if workers <= 1 or len(items) <= 1:
        if meanwhile is not None:
            meanwhile()
        yield from map(fn, items)
        return
    ctx = mp.get_context("fork")
    workers = min(workers, len(items))
    pipes = [ctx.Pipe(duplex=False) for _ in range(workers)]          # (reader, writer) per worker

    def child(rank: int) -> None:
        # the parent's SIGTERM handler (the CLI's: unwind like Ctrl-C) is not for the workers, which the parent
        # stops by SIGTERM when it ends (``terminate``): they die at once, quietly
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        torch.set_num_threads(1)
        send = pipes[rank][1].send
        for i in range(rank, len(items), workers):
            try:
                send((fn(items[i]), None))
            except BaseException as err:              # report, never hang the parent
                try:
                    send((None, err))
                except Exception:                     # an exception that does not pickle
                    send((None, RuntimeError(f"worker {rank} failed: {err!r}")))
                return

    procs = [ctx.Process(target=child, args=(r,), daemon=True) for r in range(workers)]
    for p in procs:
        p.start()
    try:
        if meanwhile is not None:
            meanwhile()
        for i in range(len(items)):
            reader, proc = pipes[i % workers][0], procs[i % workers]
            while not reader.poll(0.5):
                if not proc.is_alive():               # killed (out of memory?) before sending item i
                    raise RuntimeError(f"worker {i % workers} died (exit code {proc.exitcode}) before item {i}")
            result, err = reader.recv()
            if err is not None:
                raise err
            yield result
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join()
