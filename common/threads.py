"""Work in threads whose results come back in order: reads and decoding release the GIL, so threads suffice."""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator


def ordered_map(fn: Callable, items: Iterable, threads: int, ahead: int, name: str = "worker") -> Iterator:
    """`fn` over `items` in `threads` threads, at most `ahead` calls in flight, results in item order (with
    threads=0, in the caller). An exception in `fn` is raised at its item; a consumer that stops early cancels
    what has not started."""
    if threads == 0:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix=name) as pool:
        pending: deque = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, item))
                if len(pending) >= max(1, ahead):
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()
