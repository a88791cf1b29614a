"""How many CPU threads a job should run, from what the machine actually gives it (issue 49).

A laptop always runs something else. torch's default (one thread per physical core, OpenMP threads spinning while
they wait) is the fastest when a job has the machine alone, and collapses when it does not: beside one busy
process at the same priority, two spinning threads on two cores made a training step 3x slower than one thread
(15x beside a mixed load). So the job looks before it starts:

- the cores it may run on: its CPU affinity, capped by a cgroup CPU quota (`cpu.max`, v2; `cpu.cfs_quota_us`, v1);
- the cores other processes want: their runnable threads, sampled over a short window (/proc), each weighted by
  how much it competes with this job: a thread at our priority or above counts whole, a nicer one by the kernel's
  share of its weight against ours (a nice-19 process takes ~1.5% beside a nice-0 one: it hardly counts);

and runs ``floor(free cores + 0.25)`` threads, at least one, at most the cores it may use, with OpenMP's default
waiting when it has those cores to itself and PASSIVE waiting when it shares them (`choose_threads`). A training
then watches its own step time (`ThreadGovernor`): a step much slower than its best says the machine changed, so
it looks again and changes its thread count (torch.set_num_threads; OpenMP's waiting is fixed at start). An
explicit ``--threads N`` is never changed. Reads /proc and /sys only: no torch, no dependency.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

# The kernel's CFS weights of nice -20..19 (kernel/sched/core.c, sched_prio_to_weight).
_NICE_WEIGHT = (88761, 71755, 56483, 46273, 36291, 29154, 23254, 18705, 14949, 11916, 9548, 7620, 6100, 4904, 3906,
                3121, 2501, 1991, 1586, 1277, 1024, 820, 655, 526, 423, 335, 272, 215, 172, 137, 110, 87, 70, 56, 45,
                36, 29, 23, 18, 15)
SAMPLE_SECONDS = 0.3  # the window over which other processes' CPU time is measured
ROUND_UP = 0.25  # a core that is 75% free counts as free
PASSIVE = {"OMP_WAIT_POLICY": "PASSIVE"}


@dataclass(frozen=True)
class CpuShare:
    """What this process may use: `cores` (affinity and quota) and `busy` (cores other processes want, weighted by
    how much they compete with it)."""

    cores: float
    busy: float
    affinity: int
    quota: float | None  # cores the cgroup quota allows, None without a quota

    @property
    def free(self) -> float:
        return max(0.0, self.cores - self.busy)


@dataclass(frozen=True)
class ThreadChoice:
    threads: int
    passive: bool  # OpenMP threads sleep while waiting (they share their cores)
    share: CpuShare

    def describe(self) -> str:
        quota = f", quota {self.share.quota:.2f}" if self.share.quota is not None else ""
        return (f"threads: {self.threads} ({'passive' if self.passive else 'spinning'} OpenMP waiting): "
                f"{self.share.affinity} core(s) allowed{quota}, others want {self.share.busy:.1f}")


def cgroup_quota(root: Path = Path("/sys/fs/cgroup")) -> float | None:
    """Cores this process's cgroup may use (its CPU quota / period), or None without a quota."""
    try:
        rel = next((line.split(":", 2)[2].strip() for line in Path("/proc/self/cgroup").read_text().splitlines()
                    if line.startswith("0::")), "/")
    except OSError:
        rel = "/"
    quotas = []
    here = root / rel.lstrip("/")
    for folder in (here, *here.parents):  # every ancestor's limit applies
        if not str(folder).startswith(str(root)):
            break
        try:
            quota, period = (folder / "cpu.max").read_text().split()
            if quota != "max":
                quotas.append(int(quota) / int(period))
        except (OSError, ValueError):
            pass
    try:  # cgroup v1
        q = int((root / "cpu" / "cpu.cfs_quota_us").read_text())
        p = int((root / "cpu" / "cpu.cfs_period_us").read_text())
        if q > 0:
            quotas.append(q / p)
    except (OSError, ValueError):
        pass
    return min(quotas) if quotas else None


def _runnable_tasks(exclude: set[int]) -> list[int]:
    """The nice value of every task (thread) of every other process that is running or waiting to run now."""
    nices = []
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit() or int(entry.name) in exclude:
            continue
        try:
            tasks = os.scandir(f"/proc/{entry.name}/task")
            for task in tasks:
                stat = Path(task.path, "stat").read_text()
                fields = stat[stat.rindex(")") + 2:].split()  # after "tid (comm) ": state, ppid, ...
                if fields[0] == "R":
                    nices.append(int(fields[16]))
        except (OSError, ValueError, IndexError):  # the process ended while we read it
            continue
    return nices


def _own_family() -> set[int]:
    """This process and its descendants (its workers are not competition)."""
    me = os.getpid()
    parents = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                stat = Path(entry.path, "stat").read_text()
                parents[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    family, frontier = {me}, {me}
    while frontier:
        frontier = {pid for pid, parent in parents.items() if parent in frontier} - family
        family |= frontier
    return family


def busy_cores(seconds: float = SAMPLE_SECONDS, exclude: set[int] | None = None, samples: int = 10) -> float:
    """Cores other processes want: the mean number of their runnable threads over `samples` looks in `seconds`
    (what they would run, not what they got: on a saturated machine the two differ), each weighted by its CFS
    weight against ours (capped at one: a thread at our priority or above counts whole)."""
    exclude = _own_family() if exclude is None else exclude
    ours = _NICE_WEIGHT[os.getpriority(os.PRIO_PROCESS, 0) + 20]
    total = 0.0
    for i in range(samples):
        total += sum(min(1.0, _NICE_WEIGHT[max(-20, min(19, nice)) + 20] / ours) for nice in _runnable_tasks(exclude))
        if i < samples - 1:
            time.sleep(seconds / samples)
    return total / samples


def _allowed() -> tuple[int, float | None, float]:
    affinity = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    quota = cgroup_quota()
    return affinity, quota, min(float(affinity), quota) if quota is not None else float(affinity)


def cpu_share(seconds: float = SAMPLE_SECONDS) -> CpuShare:
    affinity, quota, cores = _allowed()
    return CpuShare(cores=cores, busy=busy_cores(seconds), affinity=affinity, quota=quota)


def allowed_workers() -> int:
    """Single-threaded worker processes (rollouts) to run: the cores this process may use (affinity, quota).
    Others' load does not lower it: one-thread workers do not stall each other as OpenMP teams do, and beside a
    busy process two of them still get more CPU than one."""
    return max(1, math.floor(_allowed()[2] + ROUND_UP))


def threads_for(share: CpuShare, max_threads: int | None = None) -> ThreadChoice:
    """The rule: floor(free + ROUND_UP) threads, within [1, cores (and max_threads)]; passive waiting when the
    threads share their cores with others (or a quota), spinning when they have them to themselves."""
    limit = max(1, math.floor(share.cores + ROUND_UP))
    if max_threads is not None:
        limit = min(limit, max_threads)
    threads = max(1, min(limit, math.floor(share.free + ROUND_UP)))
    shared = share.busy >= ROUND_UP or (share.quota is not None and share.quota < share.affinity)
    return ThreadChoice(threads=threads, passive=shared and threads > 1, share=share)


def choose_threads(max_threads: int | None = None, seconds: float = SAMPLE_SECONDS) -> ThreadChoice:
    return threads_for(cpu_share(seconds), max_threads)


_INITIAL: list[ThreadChoice] = []


def initial_thread_choice() -> ThreadChoice:
    """This process's choice at its start, made once: a command makes it before torch loads (to set OpenMP's
    waiting, `apply_wait_policy`), and the trainer then uses the same."""
    if not _INITIAL:
        _INITIAL.append(choose_threads())
    return _INITIAL[0]


def apply_wait_policy(choice: ThreadChoice) -> None:
    """Set OpenMP's waiting for this process and what it spawns: only before torch (OpenMP) is first loaded,
    and never over a user's own OMP_WAIT_POLICY."""
    if choice.passive and "OMP_WAIT_POLICY" not in os.environ:
        os.environ.update(PASSIVE)


class ThreadGovernor:
    """Watches a loop's step times and re-chooses the thread count when they say the machine changed.

    `step(seconds)` after each step returns a new thread count when one should be set (else None): when the
    median of the last `window` steps is over `slower` x the best such median at the current thread count (someone
    started competing), or every `recheck` steps at fewer threads than cores (someone may have stopped)."""

    def __init__(self, choice: ThreadChoice, window: int = 20, slower: float = 1.5, recheck: int = 500,
                 probe=choose_threads):
        self.threads, self.window, self.slower = choice.threads, window, slower
        self.recheck, self.probe = recheck, probe
        self.max_threads = max(1, math.floor(choice.share.cores + ROUND_UP))
        self.recent: list[float] = []
        self.best: dict[int, float] = {}
        self.since_check = 0
        self.changes: list[dict] = []

    def step(self, seconds: float) -> int | None:
        self.recent.append(seconds)
        self.since_check += 1
        if len(self.recent) < self.window:
            return None
        median = sorted(self.recent)[len(self.recent) // 2]
        self.recent.clear()
        best = self.best.setdefault(self.threads, median)
        self.best[self.threads] = min(best, median)
        slow = median > self.slower * best
        if not slow and not (self.threads < self.max_threads and self.since_check >= self.recheck):
            return None
        self.since_check = 0
        choice = self.probe(self.max_threads)
        if choice.threads == self.threads:  # slower for another reason: that is the new normal at this count
            self.best[self.threads] = median
            return None
        self.changes.append({"from": self.threads, "to": choice.threads, "step_s": round(median, 4),
                             "busy": round(choice.share.busy, 2)})
        self.threads = choice.threads
        return choice.threads
