"""A station killed with SIGKILL leaves nothing behind, and the next one starts where it was.

Real processes: ``gcs serve`` with its simulated drone and its estimator process, killed with
SIGKILL (it can stop nothing itself); its children must be gone, the simulated drone within 2 s,
and a station started on the same ports must fly. A port some other process holds is named, with
the process, in one error line.
"""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from gcs.eval.station import ServeProcess, free_ports
from tests.test_lifeline import wait_gone

pytestmark = pytest.mark.slow

SIM_GONE_WITHIN_S = 2.0
# The estimator process holds on by the parent-death signal from the start of its own code, after
# it has imported OpenCV and the EKF (a second or two, more on a loaded machine).
ESTIMATORS_GONE_WITHIN_S = 10.0


def test_a_station_killed_with_sigkill_takes_its_children_and_the_next_one_starts_on_its_ports():
    first = ServeProcess(record=False)
    first.start()
    try:
        processes = first.status()["processes"]
        assert processes["simulator"] is not None and processes["estimators"] is not None
        first.process.kill()
        first.process.wait()
        sim_s = wait_gone(processes["simulator"], SIM_GONE_WITHIN_S)
        estimators_s = wait_gone(processes["estimators"], ESTIMATORS_GONE_WITHIN_S)
        print(f"simulated drone gone {sim_s:.2f} s, estimators {estimators_s:.2f} s after the SIGKILL")
        second = ServeProcess(record=False, port=first.port)
        second.start()  # ready: link up, frames through the pipeline
        try:
            assert second.sim_port_base == first.sim_port_base
            assert second.status()["link"]["connected"]
        finally:
            second.stop()
    finally:
        first.stop()


def test_a_held_drone_port_is_named_with_its_holder_in_one_line():
    base = free_ports(9)
    squatter = subprocess.Popen([sys.executable, "-m", "gcs", "sim", "--port-base", str(base + 2)],
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert "ports" in squatter.stdout.readline()  # listening
        station = ServeProcess(record=False, port=base)
        started = time.monotonic()
        with pytest.raises(Exception) as failed:
            station.start()
        message = str(failed.value)
        assert f"127.0.0.1:{base + 2}/udp is held by pid {squatter.pid}" in message, message
        assert "Traceback" not in message, message
        assert "exited with 2" in message
        assert time.monotonic() - started < 30
    finally:
        squatter.kill()
        squatter.wait()
        squatter.stdout.close()
