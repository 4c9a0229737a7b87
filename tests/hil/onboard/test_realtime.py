"""The loop's real-time priority is its own: nothing it starts inherits it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

#: in a child process (the test's own process keeps its policy): the loop's request, then
#: a thread, a forked child and a forkserver worker started afterwards report their policy
PROBE = """
import json, multiprocessing, os, threading
from concurrent.futures import ProcessPoolExecutor
from hil.onboard.loop import try_realtime

got = try_realtime(5)
out = {"got": got, "loop": os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK}
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getscheduler(0)))
t.start(); t.join()
out["thread"] = seen[0]
r, w = os.pipe()
pid = os.fork()
if pid == 0:
    os.write(w, str(os.sched_getscheduler(0)).encode()); os._exit(0)
os.waitpid(pid, 0)
out["fork"] = int(os.read(r, 32))
with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("forkserver")) as pool:
    out["forkserver"] = pool.submit(os.sched_getscheduler, 0).result(timeout=60)
print(json.dumps(out))
"""


def test_threads_and_processes_started_after_the_loop_asks_for_real_time_are_ordinary() -> None:
    """The loop thread runs SCHED_FIFO; the ground link's and design's threads, the design
    worker's forkserver and any forked child run SCHED_OTHER (inherited, a design's
    seconds of solving ran at the loop's own priority and could hold the cores it needs)."""
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    done = subprocess.run(
        [sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    if not out["got"].startswith("SCHED_FIFO"):
        pytest.skip(f"SCHED_FIFO not permitted here: {out['got']}")
    assert out["loop"] == os.SCHED_FIFO, out
    assert (out["thread"], out["fork"], out["forkserver"]) == (os.SCHED_OTHER,) * 3, out


#: in a child: threads waiting (8 MB stacks reserved, a few kB touched) and one that has
#: allocated in its own malloc arena (64 MB reserved), then the loop's request
LOCK_PROBE = """
import json, threading
from hil.onboard.loop import try_realtime

def status():
    out = {}
    for line in open("/proc/self/status"):
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmLck", "VmSize"):
            out[key] = int(value.split()[0]) / 1024
    return out

stop = threading.Event()
def allocate():
    keep = [bytearray(1000) for _ in range(2000)]
    stop.wait()
threads = [threading.Thread(target=stop.wait) for _ in range(4)]
threads.append(threading.Thread(target=allocate))
for t in threads:
    t.start()
before = status()
got = try_realtime(5)
after = status()
stop.set()
for t in threads:
    t.join()
print(json.dumps({"got": got, "before": before, "after": after}))
"""


def test_locking_memory_keeps_what_is_resident_and_does_not_fill_reserved_space() -> None:
    """mlockall(MCL_CURRENT | MCL_FUTURE) made every mapping resident: the reserved, never
    touched thread stacks and malloc arenas (and Rerun's 1 GB regions) became RAM, 2.9 GB
    measured on hil run. With MCL_ONFAULT pages are locked as they are touched: the
    resident set stays where it was, while the locked ranges (VmLck) cover the mappings."""
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    done = subprocess.run(
        [sys.executable, "-c", LOCK_PROBE], capture_output=True, text=True, timeout=120, env=env
    )
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    if "memory locked" not in out["got"]:
        pytest.skip(f"mlockall not permitted here: {out['got']}")
    before, after = out["before"], out["after"]
    assert "on fault" in out["got"], out
    assert after["VmLck"] > 0.9 * after["VmSize"], out  # every range locked ...
    assert after["VmRSS"] < before["VmRSS"] + 16.0, out  # ... none of it filled
    assert after["VmSize"] > before["VmRSS"] + 5 * 8.0, out  # there was space to fill
