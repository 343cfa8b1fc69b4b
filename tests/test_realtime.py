"""Real-time scheduling of the transport threads (onboard/runtime/realtime.py), with the real scheduler."""
import os
import shutil
import subprocess
import sys
import threading
import time

import pytest

from onboard.config import ZenohConfig
from onboard.runtime.realtime import ZENOH_THREAD, RealtimeSection, zenoh_thread_policies
from onboard.runtime.transport import keys, open_session

from .conftest import REPO, may_use_fifo


needs_fifo = pytest.mark.skipif(not may_use_fifo(), reason="this process may not use SCHED_FIFO (no CAP_SYS_NICE, "
                                                            "RLIMIT_RTPRIO 0)")


@needs_fifo
def test_a_section_runs_the_thread_at_the_priority_and_restores_it_after():
    section = RealtimeSection(7, "the test thread")
    seen = []

    def body():
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        for _ in range(2):  # re-usable: entered once per frame by the replay tool
            with section as refused:
                seen.append((refused, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
                child = threading.Thread(target=lambda: seen.append(("child", os.sched_getscheduler(0))))
                child.start()
                child.join()
            seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))

    t = threading.Thread(target=body)
    t.start()
    t.join()
    normal = (os.SCHED_OTHER, 0)
    inside = (None, os.SCHED_FIFO, 7)
    assert seen == [normal, inside, ("child", os.SCHED_FIFO), normal, inside, ("child", os.SCHED_FIFO), normal]


def test_no_priority_changes_nothing():
    with RealtimeSection(None) as refused:
        assert refused is None
        assert os.sched_getscheduler(0) == os.SCHED_OTHER


@pytest.mark.skipif(shutil.which("setpriv") is None or os.geteuid() != 0,
                    reason="needs root and setpriv to run a child without CAP_SYS_NICE")
def test_without_the_privilege_a_clear_warning_once_and_normal_priority():
    """A child without CAP_SYS_NICE and with RLIMIT_RTPRIO 0 (the default for a user): the section warns once,
    naming what to grant, does not try again, and the thread runs on at normal priority."""
    code = (
        "import logging, os\n"
        "logging.basicConfig(level=logging.WARNING, format='%(message)s')\n"
        "from onboard.runtime.realtime import RealtimeSection\n"
        "s = RealtimeSection(10, 'the publishing loop')\n"
        "for _ in range(3):\n"
        "    with s as refused:\n"
        "        print('policy', os.sched_getscheduler(0), 'refused', refused is not None, flush=True)\n"
    )
    r = subprocess.run(["setpriv", "--inh-caps=-sys_nice", "--bounding-set=-sys_nice", "prlimit", "--rtprio=0",
                        sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == [f"policy {os.SCHED_OTHER} refused True"] * 3
    warnings = [line for line in r.stderr.splitlines() if "normal priority" in line]
    assert len(warnings) == 1
    assert warnings[0].startswith("the publishing loop: normal priority, not real-time: SCHED_FIFO 10 is not permitted")
    assert "CAP_SYS_NICE" in warnings[0] and "LimitRTPRIO=10" in warnings[0]


@needs_fifo
def test_a_session_with_a_priority_runs_every_zenoh_thread_at_it_and_leaves_the_caller_normal():
    """Zenoh's runtimes are the process's: the first session (normal priority) makes their threads, the second one
    (priority 12) must raise those that are there, and the threads made later inherit it."""
    listen = open_session(ZenohConfig(listen=["tcp/127.0.0.1:17457"], realtime_priority=None))
    talk = open_session(ZenohConfig(connect=["tcp/127.0.0.1:17457"], realtime_priority=12))
    k = keys("rtdrone")
    threads = []
    sub = listen.declare_subscriber(k["status"], lambda s: threads.append(open("/proc/thread-self/comm").read()))
    try:
        pub = talk.declare_publisher(k["status"])
        deadline = time.time() + 5
        while not threads and time.time() < deadline:  # traffic: the receiving threads exist once a sample is in
            pub.put(b"x")
            time.sleep(0.05)
        assert threads
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
        policies = zenoh_thread_policies()
        assert policies == {"SCHED_FIFO 12": sum(policies.values())}
        assert policies["SCHED_FIFO 12"] >= 4  # at least a network, a receiving, a sending and an accepting thread
    finally:
        sub.undeclare()
        talk.close()
        listen.close()


def test_zenoh_thread_names():
    assert all(ZENOH_THREAD.fullmatch(n) for n in ("rx-0", "tx-1", "acc-0", "app-12", "net-0"))
    assert not any(ZENOH_THREAD.fullmatch(n) for n in ("python", "rx-", "Watchdog Confir", "onboard-rx-0"))
