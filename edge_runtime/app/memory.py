"""Process memory between episodes: reference cycles collected, freed heap given back, few arenas.

A scene compile leaves hundreds of MB of freed-but-held glibc heap, and the world, camera and loop
of an episode refer to each other; over a long run both pile up. None of this runs on the
control path: `release_heap` between episodes, `limit_arenas` once at start.
"""

from __future__ import annotations


def release_heap() -> None:
    """Between episodes: collect the finished episode's reference cycles now (world, camera and
    loop refer to each other; left to the cyclic collector they pile up for dozens of episodes,
    ~65 MB each), then give freed heap back to the OS (a scene compile leaves ~300 MB of
    freed-but-held glibc arenas otherwise)."""
    import gc

    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def limit_arenas() -> None:
    """Two glibc malloc arenas instead of 8 per core: threads that come and go (server, policy)
    otherwise each keep a fragmented arena. No effect off glibc."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").mallopt(-8, 2)  # M_ARENA_MAX
    except (OSError, AttributeError):
        pass
