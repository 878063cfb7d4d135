"""The machine a wall time was measured on: the CPU (name, family, model) and the host's share of it (steal)."""

from __future__ import annotations

import pytest

from enfold.bench.machine import CpuTimes, cpu_name, steal_share
from enfold.demo import steal_summary, stolen


def _stat(path, user: int, idle: int, steal: int) -> None:
    # cpu user nice system idle iowait irq softirq steal guest guest_nice, then one line per CPU
    path.write_text(f"cpu  {user} 0 10 {idle} 0 0 0 {steal} 0 0\ncpu0 1 0 0 1 0 0 0 0 0 0\n")


def test_steal_share_is_the_hosts_part_of_the_cpu_time_between_two_readings(tmp_path):
    stat = tmp_path / "stat"
    _stat(stat, user=100, idle=50, steal=40)
    before = CpuTimes.now(stat)
    assert before == CpuTimes(steal=40, total=200)
    _stat(stat, user=160, idle=70, steal=120)  # 60 user + 20 idle + 80 stolen ticks since
    assert steal_share(before, CpuTimes.now(stat)) == pytest.approx(0.5)
    assert steal_share(before, before) is None  # no time passed
    assert steal_share(None, before) is None


def test_no_steal_reading_where_the_kernel_gives_none(tmp_path):
    assert CpuTimes.now(tmp_path / "missing") is None
    old = tmp_path / "old"
    old.write_text("cpu  1 2 3 4\n")  # a kernel before steal was counted
    assert CpuTimes.now(old) is None


def test_reports_weigh_the_steal_by_wall_time():
    stages = {
        "collect": {"seconds": 300.0, "cpu_steal": 0.5},
        "train": {"seconds": 100.0, "cpu_steal": 0.1},
        "copied": {"reused": True},  # another process's stage: no time, no steal
    }
    assert "took 40% of the CPU time during the 2 stages" in steal_summary(stages)
    assert stolen(stages["collect"]) == ", 50% of the CPU taken by the host"
    assert stolen({"cpu_steal": 0.01}) == ""  # below 5% it is not worth a word
    assert steal_summary({"copied": {"reused": True}}).startswith("CPU steal: not measured")


def test_cpu_name_tells_two_generations_of_one_name_apart(tmp_path):
    block = "processor\t: {n}\nvendor_id\t: AuthenticAMD\ncpu family\t: {f}\nmodel\t\t: {m}\nmodel name\t: AMD EPYC\n\n"
    info = tmp_path / "cpuinfo"
    info.write_text(block.format(n=0, f=25, m=17) + block.format(n=1, f=26, m=2))  # only the first CPU's block is read
    assert cpu_name(info) == "AMD EPYC (family 25, model 17)"
    info.write_text("processor\t: 0\nmodel name\t: Some CPU\n")  # no family or model given: the name alone
    assert cpu_name(info) == "Some CPU"
