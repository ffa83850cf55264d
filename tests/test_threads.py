"""`--threads 0`: a run takes the cores other processes leave idle (phoenix.threads)."""

from __future__ import annotations

import os
from pathlib import Path

from phoenix.threads import auto_threads, busy_cores, resolve_threads


def _stat(path: Path, user: int, idle: int, iowait: int = 0) -> None:
    # /proc/stat's first line: user nice system idle iowait irq softirq steal guest guest_nice
    path.write_text(f"cpu  {user} 0 0 {idle} {iowait} 0 0 0 0 0\ncpu0 0 0 0 0 0 0 0 0 0 0\n")


def test_threads_leave_the_busy_cores_to_whoever_holds_them():
    assert auto_threads(busy=0.0, cores=2) == 2
    assert auto_threads(busy=0.9, cores=2) == 1  # one core held by another job
    assert auto_threads(busy=1.6, cores=2) == 1  # never fewer than one
    assert auto_threads(busy=11.0, cores=2) == 1
    assert auto_threads(busy=2.2, cores=8) == 6


def test_busy_cores_are_read_from_the_change_in_proc_stat(tmp_path, monkeypatch):
    stat = tmp_path / "stat"
    _stat(stat, user=1000, idle=1000)
    # Between the two reads, half of all the jiffies were busy (the sleep is where the other
    # processes run; here the file changes during it).
    monkeypatch.setattr("phoenix.threads.time.sleep", lambda _: _stat(stat, user=1100, idle=1080, iowait=20))
    monkeypatch.setattr("phoenix.threads.os.cpu_count", lambda: 2)
    assert abs(busy_cores(stat=stat) - 1.0) < 1e-9


def test_an_unreadable_proc_stat_falls_back_to_the_load_average(tmp_path, monkeypatch):
    monkeypatch.setattr("phoenix.threads.os.getloadavg", lambda: (0.7, 0.0, 0.0))
    monkeypatch.setattr("phoenix.threads.os.cpu_count", lambda: 2)
    assert busy_cores(stat=tmp_path / "missing") == 0.7


def test_the_real_machine_gives_a_usable_count():
    assert 1 <= auto_threads() <= (os.cpu_count() or 1)


def test_a_run_takes_the_threads_it_asks_for_and_zero_means_the_idle_cores(monkeypatch):
    assert resolve_threads(3) == 3
    monkeypatch.setattr("phoenix.threads.busy_cores", lambda: 0.9)
    monkeypatch.setattr("phoenix.threads.os.cpu_count", lambda: 2)
    assert resolve_threads(0) == 1
