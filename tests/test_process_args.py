"""Service process arguments: UAV ranges for edge host processes, clear errors."""

from __future__ import annotations

import subprocess
import sys

import pytest

from deploy.launcher.process import parse_uavs


@pytest.mark.parametrize("spec,ids", [("3", [3]), ("1-4", [1, 2, 3, 4]), ("1-2,5,7-8", [1, 2, 5, 7, 8]),
                                      ("2,2,1", [1, 2])])
def test_uav_specs(spec, ids):
    assert parse_uavs(spec) == ids


@pytest.mark.parametrize("spec", ["", "0", "5-3", "a", "1-b", "-2"])
def test_bad_uav_specs_are_refused(spec):
    with pytest.raises(ValueError, match="--uav"):
        parse_uavs(spec)


def test_edge_process_with_a_uav_outside_the_scenario_exits_2():
    proc = subprocess.run([sys.executable, "-m", "deploy.launcher.process", "edge", "--uav", "7", "--scenario",
                           "flock6", "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "scenario flock6 has UAVs 1..6" in proc.stderr
