"""Freed heap memory goes back to the system after a checkpoint (glibc)."""

import subprocess
import sys
import textwrap

import pytest

from panotaichi.memory import _libc


@pytest.mark.skipif(_libc() is None, reason="the C library has no malloc_trim (not glibc)")
def test_release_free_memory_hands_freed_blocks_back():
    # In a fresh process: 160 MB in 64 KB blocks (below glibc's mmap threshold, so on the heap),
    # all freed but every 50th. glibc keeps the holes between the survivors; the trim returns them.
    script = textwrap.dedent(
        """
        import ctypes, sys
        from panotaichi.memory import release_free_memory
        def rss():
            for line in open("/proc/self/status"):
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
        libc = ctypes.CDLL("libc.so.6")
        libc.malloc.restype = ctypes.c_void_p
        blocks = [libc.malloc(64 << 10) for _ in range(2560)]
        for b in blocks:
            ctypes.memset(b, 1, 64 << 10)
        kept = blocks[::50]
        for i, b in enumerate(blocks):
            if i % 50:
                libc.free(ctypes.c_void_p(b))
        before = rss()
        assert release_free_memory()
        print(before, rss())
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    before, after = map(float, out.split())
    assert before - after > 100  # MB of the 157 freed
