"""jparking.hostmem: freed blocks stay in the process, so reusing them costs no page faults.

Each case runs in a fresh interpreter (the allocator settings are per process and must come
before threads start): a worker thread — as XLA's are — allocates, fills and frees a 64 MB block
several times, and the process reports the minor page faults of each round."""

import json
import subprocess
import sys

import pytest

if not sys.platform.startswith("linux"):
    pytest.skip("glibc malloc tuning is Linux-only", allow_module_level=True)

ROUNDS = 4
BLOCK = 64 << 20
PAGES = BLOCK // 4096

PROBE = f"""
import ctypes, json, resource, sys, threading
from jparking.hostmem import keep_freed_memory
applied = keep_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
faults = []
def work():
    for _ in range({ROUNDS}):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        p = libc.malloc({BLOCK})
        ctypes.memset(p, 1, {BLOCK})
        libc.free(p)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
t = threading.Thread(target=work); t.start(); t.join()
print(json.dumps({{"applied": applied, "faults": faults}}))
"""


def probe(mode: str) -> dict:
    env = {"JPARKING_HOST_MALLOC": mode, "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_kept_memory_is_reused_without_page_faults():
    tuned = probe("keep")
    assert tuned["applied"] is True
    # the first round maps the block; every later round reuses it
    assert tuned["faults"][0] > PAGES // 2
    assert max(tuned["faults"][1:]) < PAGES // 50, tuned


def test_default_allocator_faults_on_every_round():
    plain = probe("default")
    assert plain["applied"] is False
    # glibc's thread arenas hand 64 MB to mmap and unmap it on free: every round faults anew
    assert min(plain["faults"]) > PAGES // 2, plain


def test_unset_leaves_the_allocator_alone():
    env = {"PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    plain = json.loads(out.stdout.strip().splitlines()[-1])
    assert plain["applied"] is False and min(plain["faults"]) > PAGES // 2, plain


def test_bad_setting_names_the_variable():
    env = {"JPARKING_HOST_MALLOC": "huge", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", "from jparking.hostmem import keep_freed_memory; "
                          "keep_freed_memory()"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode != 0
    assert "JPARKING_HOST_MALLOC='huge'" in out.stderr and "'keep'" in out.stderr


RELEASE = """
import ctypes, json
from jparking.hostmem import keep_freed_memory, release_free_memory
keep_freed_memory()
def rss():
    return int(open("/proc/self/statm").read().split()[1]) * 4096
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = (ctypes.c_size_t,)
libc.free.argtypes = (ctypes.c_void_p,)
base = rss()
blocks = [libc.malloc(1 << 20) for _ in range(256)]  # 256 MB in 1 MB blocks, as a compiler frees them
for p in blocks:
    ctypes.memset(p, 1, 1 << 20)
for p in blocks:
    libc.free(p)
kept = rss()
released = release_free_memory()
print(json.dumps({"base": base, "kept": kept, "after": rss(), "released": released}))
"""


def test_release_hands_kept_memory_back():
    """With freed memory kept, the heap holds what was freed until release_free_memory()."""
    out = subprocess.run([sys.executable, "-c", RELEASE], env={"JPARKING_HOST_MALLOC": "keep", "PATH": "/usr/bin:/bin"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["released"] is True
    assert r["kept"] - r["base"] > 200 << 20, r  # freed, but still resident
    assert r["after"] - r["base"] < 20 << 20, r  # handed back
