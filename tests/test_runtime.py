"""`runtime.release_freed_memory`: freed C-heap pages go back to the operating system."""
import ctypes
import ctypes.util
import platform
import resource

from atcm_jax.runtime import release_freed_memory


def _rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20


def test_freed_heap_is_given_back():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        # no malloc_trim: the call says so and does nothing
        assert release_freed_memory() is False
        return
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    libc.malloc.restype = ctypes.c_void_p
    libc.malloc.argtypes = [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    n, size = 2000, 60_000                  # below glibc's mmap threshold: on the heap
    blocks = [libc.malloc(size) for _ in range(n)]
    for b in blocks:
        ctypes.memset(b, 1, size)           # touched: resident
    try:
        # every other block freed: free chunks between used ones, which free() keeps
        for b in blocks[::2]:
            libc.free(b)
        held = _rss_mib()
        assert release_freed_memory() is True
        assert held - _rss_mib() > 0.3 * (n // 2) * size / 2 ** 20
    finally:
        for b in blocks[1::2]:
            libc.free(b)
