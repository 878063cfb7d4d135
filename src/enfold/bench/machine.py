"""What a wall time was measured on: the CPU's name and the share of CPU time the host took (steal).

On a virtual machine the hypervisor may run other guests on this one's cores; Linux counts that time as `steal` in
/proc/stat. A stage that took twice as long while half the CPU was stolen is not slower code, so the demo and the
study record the steal share beside each stage's wall time."""

from __future__ import annotations

import dataclasses
import platform
import time
from pathlib import Path

PROC_STAT = Path("/proc/stat")
PROC_CPUINFO = Path("/proc/cpuinfo")


def cpu_name(cpuinfo: Path = PROC_CPUINFO) -> str:
    """The CPU's model name (/proc/cpuinfo) with its family and model numbers where given (two CPUs of one name, e.g.
    "AMD EPYC" on two generations, ran this project's stages at 1.5-2x apart), or what `platform` knows off Linux."""
    fields: dict[str, str] = {}
    try:
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())  # the first processor's values
    except OSError:
        pass
    if name := fields.get("model name"):
        family, model = fields.get("cpu family"), fields.get("model")
        return f"{name} (family {family}, model {model})" if family and model else name
    return platform.processor() or platform.machine()


@dataclasses.dataclass(frozen=True)
class CpuTimes:
    """All CPUs' time since boot, in clock ticks: the part the host took (steal) and the whole."""

    steal: int
    total: int

    @classmethod
    def now(cls, stat: Path = PROC_STAT) -> CpuTimes | None:
        """The aggregate `cpu` line of /proc/stat; None where there is none (not Linux, or a kernel without steal)."""
        try:
            first = stat.read_text().splitlines()[0].split()
        except (OSError, IndexError):
            return None
        # cpu user nice system idle iowait irq softirq steal [guest guest_nice]: guest time is already in user
        if first[0] != "cpu" or len(first) < 9:
            return None
        ticks = [int(value) for value in first[1:9]]
        return cls(steal=ticks[7], total=sum(ticks))


def steal_share(before: CpuTimes | None, after: CpuTimes | None) -> float | None:
    """The share of CPU time the host took between two readings (0 on bare metal); None if either is missing."""
    if before is None or after is None or after.total <= before.total:
        return None
    return (after.steal - before.steal) / (after.total - before.total)


@dataclasses.dataclass(frozen=True)
class Interval:
    """A stretch of wall time from its creation: how long it has run, and the host's share of the CPU meanwhile."""

    started: float = dataclasses.field(default_factory=time.perf_counter)
    cpu: CpuTimes | None = dataclasses.field(default_factory=CpuTimes.now)

    def seconds(self) -> float:
        return time.perf_counter() - self.started

    def steal(self) -> float | None:
        return steal_share(self.cpu, CpuTimes.now())
