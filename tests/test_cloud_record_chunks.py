"""The cloud's record chunks stay under the wire's payload limit, however large the fleet."""

from __future__ import annotations

import numpy as np

from cloud_service.service import CloudService
from common import harness
from common.protocol import MAX_PAYLOAD_BYTES
from common.records import json_safe
from common.scenario import load_builtin
from common.transport import LocalBus


def test_record_chunk_of_a_large_fleet_fits_one_payload():
    sc = load_builtin("swarm100")
    service = CloudService(LocalBus().transport(), sc)
    n, N = service._chunk_steps, sc.n_uavs
    assert 1 <= n < 250  # 250 steps of 100 UAVs would be ~1.9 MB
    z = np.zeros((n, N, 3))
    rec = harness.CloudRecord(tick_seq=0, step0=0, n=n, uavs=N, u=z, targets=z, twin_p=np.zeros((n + 1, N, 3)),
                              twin_v=np.zeros((n + 1, N, 3)), sent=np.zeros((n, N), bool))
    assert len(rec.encode()) <= MAX_PAYLOAD_BYTES
    harness.decode_cloud_record(rec.encode())  # and the recorder accepts it
    service.close()


def test_report_json_has_no_nan():
    assert json_safe({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": 2.5}}) == {
        "a": None, "b": [1.0, None], "c": {"d": 2.5}}
