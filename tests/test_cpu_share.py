"""The thread choice from what the machine gives (issue 49): the rule, the measurements it reads, the governor."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from causal_act.training.trainer import metrics_until
from causal_act.utils.cpu_share import CpuShare, ThreadChoice, ThreadGovernor, busy_cores, cgroup_quota, threads_for


@pytest.mark.parametrize("cores, busy, quota, threads, passive", [
    (2, 0.0, None, 2, False),   # alone: every core, OpenMP's own (spinning) waiting, as torch's default
    (2, 0.1, None, 2, False),   # a little background noise is not competition
    (2, 1.0, None, 1, False),   # one busy process: one thread (spinning is harmless alone on a core)
    (2, 0.6, None, 1, False),   # most of a core taken: one thread
    (2, 2.0, None, 1, False),   # a second training: still one thread, never none
    (4, 1.0, None, 3, True),    # three threads beside a busy core: they share the machine, so they sleep when idle
    (0.83, 0.0, 0.83, 1, False),  # a cgroup quota under one core
    (1.6, 0.0, 1.6, 1, False),  # 1.6 cores of quota: one thread (two would be throttled)
])
def test_threads_follow_the_free_cores(cores, busy, quota, threads, passive):
    affinity = 2 if cores <= 2 else 4
    choice = threads_for(CpuShare(cores=cores, busy=busy, affinity=affinity, quota=quota))
    assert (choice.threads, choice.passive) == (threads, passive)
    assert "threads:" in choice.describe()


def test_a_quota_is_read_from_the_cgroup_files(tmp_path):
    assert cgroup_quota(tmp_path) is None  # no cpu.max anywhere: no quota
    (tmp_path / "cpu.max").write_text("50000 100000\n")
    assert cgroup_quota(tmp_path) == 0.5
    (tmp_path / "cpu.max").write_text("max 100000\n")
    assert cgroup_quota(tmp_path) is None


def _spin(nice: int) -> subprocess.Popen:
    code = "import os, time\nos.nice(%d)\nend = time.time() + 30\nwhile time.time() < end: pass\n" % nice
    return subprocess.Popen([sys.executable, "-c", code])


def _all_but(pid: int) -> set[int]:
    """Every process now except `pid`: what busy_cores should leave out to see that one alone."""
    return {int(e.name) for e in os.scandir("/proc") if e.name.isdigit()} - {pid}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_busy_process_counts_whole_at_our_priority_and_hardly_when_nicer():
    # Each loop measured alone (every other process left out), so the machine's other work does not blur it.
    measured = {}
    for nice in (0, 19):
        loop = _spin(nice)
        try:
            time.sleep(0.3)  # let it start spinning
            measured[nice] = busy_cores(1.0, exclude=_all_but(loop.pid), samples=20)
        finally:
            loop.kill()
            loop.wait()
    assert measured[0] > 0.5  # runnable whenever looked at (less when the machine is full and it waits its turn)
    assert measured[19] < 0.05  # a nice-19 thread weighs 15 / 1024 of ours: it hardly competes


def _choice(threads: int, cores: float = 2.0) -> ThreadChoice:
    return ThreadChoice(threads, False, CpuShare(cores=cores, busy=0.0, affinity=2, quota=None))


def test_the_governor_drops_a_thread_when_steps_slow_down_and_takes_it_back_later():
    probes = []

    def probe(max_threads):
        probes.append(max_threads)
        return _choice(answers.pop(0))

    answers = [1, 2]
    gov = ThreadGovernor(_choice(2), window=5, slower=1.5, recheck=30, probe=probe)
    changes = [gov.step(0.2) for _ in range(20)]
    assert changes == [None] * 20 and probes == []  # steady: nobody is asked
    changes = [gov.step(0.6) for _ in range(5)]
    assert changes[-1] == 1 and probes == [2]  # 3x slower: look again; someone competes
    changes = [gov.step(0.3) for _ in range(30)]
    assert 2 in changes and len(probes) == 2  # at one thread, looked at again after `recheck` steps: free again
    assert [c["to"] for c in gov.changes] == [1, 2]


def test_a_slowdown_that_threads_do_not_explain_becomes_the_new_normal():
    calls = []
    gov = ThreadGovernor(_choice(2), window=5, slower=1.5, recheck=10_000,
                         probe=lambda m: calls.append(m) or _choice(2))
    for t in [0.2] * 5 + [0.5] * 25:
        assert gov.step(t) is None
    assert len(calls) == 1  # asked once, not at every window after


def test_a_thread_change_is_its_own_kind_of_metrics_line():
    lines = [{"step": 50, "loss": 1.0}, {"step": 50, "threads": 1, "from": 2, "to": 1},
             {"step": 50, "val_loss": 2.0}, {"step": 60, "loss": 0.5}]
    assert metrics_until(lines, 50) == lines[:3]
