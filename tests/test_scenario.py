"""Scenario model: built-ins load, bad files fail with a message naming the field."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap

import pytest

from common import scenario as sm
from common.scenario import ScenarioError


def test_builtins_load_with_paper_values():
    flock = sm.load_builtin("flock6")
    assert (flock.n_uavs, flock.steps, flock.dt) == (6, 5000, 0.01)
    assert flock.region.is_plane and flock.region.lo[2] == 5.0
    assert (flock.control.r_d, flock.control.r_s, flock.control.kc1) == (1.5, 0.5, 3.0)
    assert flock.snn.neurons * flock.steps == 750_000
    deploy = sm.load_builtin("deploy15")
    assert (deploy.n_uavs, deploy.steps) == (15, 1000)
    assert deploy.snn.neurons * deploy.steps == 100_000
    assert deploy.control.kv == (2.0, 2.0, 3.5)


def test_random_start_is_seeded_and_spaced():
    sc = sm.load_builtin("deploy15")
    a, b = sc.start_positions(), sc.start_positions()
    assert (a == b).all()
    c = sc.with_seed(sc.seed + 1).start_positions()
    assert not (a == c).all()
    d = ((a[:, None] - a[None]) ** 2).sum(-1) ** 0.5
    d[range(len(a)), range(len(a))] = 99
    assert d.min() >= sc.start.min_spacing


def test_roundtrip_through_toml_text():
    sc = sm.load_builtin("flock6").with_seed(42)
    text = sm.dumps(sc)
    again = sm.loads(text)
    assert again == sc


def _toml(**replace):
    text = sm.builtin_text("flock6")
    for old, new in replace.items():
        assert old.replace("_", " ") in text or old in text
        text = text.replace(old, new)
    return text


@pytest.mark.parametrize(
    "old,new,expect",
    [
        ("r_s = 0.5", "r_s = -1", "control.r_s: must be > 0"),
        ("r_s = 0.5", "r_s = 2.0", "control.r_d: must be > control.r_s"),
        ("n_uavs = 6", "n_uavs = 6.5", "n_uavs: must be a whole number"),
        ("neurons = 150", 'neurons = "many"', "snn.neurons: must be a whole number"),
        ('kind = "paper"', 'kind = "sometimes"', "schedule.kind: must be one of"),
        ("kc2 = 1.0", "kc2 = 1.0\nkc3 = 2.0", "control: unknown field(s) kc3"),
        ("dt = 0.01", "dt = nan", "dt: must be finite"),
        ("kp = [1.0, 1.0, 1.0]", "kp = [1.0, 1.0]", "control.kp: must be a list of 3 numbers"),
    ],
)
def test_bad_values_name_the_field(old, new, expect):
    text = sm.builtin_text("flock6")
    assert old in text
    with pytest.raises(ScenarioError) as info:
        sm.loads(text.replace(old, new, 1), source="bad.toml")
    assert expect in str(info.value)
    assert str(info.value).startswith("bad.toml: ")


def test_explicit_start_count_must_match():
    text = sm.builtin_text("flock6").replace("n_uavs = 6", "n_uavs = 5")
    with pytest.raises(ScenarioError, match="start.positions: has 6 points but n_uavs = 5"):
        sm.loads(text)


def test_not_toml_and_unknown_builtin():
    with pytest.raises(ScenarioError, match="not valid TOML"):
        sm.loads("name = [", source="x.toml")
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        sm.load_builtin("nope")


def test_cli_bad_scenario_file_exits_nonzero_without_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(textwrap.dedent(sm.builtin_text("flock6").replace("r_s = 0.5", "r_s = -1")))
    proc = subprocess.run([sys.executable, "-m", "deploy.cli.main", "sim", "--scenario-file", str(bad), "--quiet"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "control.r_s: must be > 0" in proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    missing = subprocess.run([sys.executable, "-m", "deploy.cli.main", "sim", "--scenario-file",
                              str(tmp_path / "missing.toml")], capture_output=True, text=True, timeout=60)
    assert missing.returncode == 2 and "cannot read scenario file" in missing.stderr


def test_snn_scales_follow_the_envelope_unless_set():
    """The decoder scale and the learning threshold derive from u_max, the gains, dt and N (the
    built-in files set neither); a file may set them; an overridden envelope re-derives them."""
    sc = sm.load_builtin("deploy15")
    sigma = sc.snn.decoder_scale
    assert sigma == sm.derived_decoder_scale(sc.control, sc.dt, sc.snn.neurons)
    assert sc.snn.error_threshold == sm.derived_error_threshold(sigma) == math.sqrt(3) * sigma
    assert sc.snn.mode == "predict"
    # twice the envelope, twice the scale; twice the neurons, half of it
    assert sc.with_overrides(control={"u_max": 10.0}).snn.decoder_scale == pytest.approx(2 * sigma)
    assert sc.with_overrides(snn={"neurons": 200}).snn.decoder_scale == pytest.approx(sigma / 2)
    # high gains: the law's jerk bound asks for more slew than the envelope's swing
    fast = sc.with_overrides(control={"kv": [8.0, 8.0, 8.0]}).snn.decoder_scale
    assert fast == pytest.approx(math.sqrt(2 * math.pi) * sc.dt * 5 * (8 * 5 + 1 * 2) / 100)
    fixed = sc.with_overrides(snn={"decoder_scale": 0.01, "error_threshold": 0.2})
    assert (fixed.snn.decoder_scale, fixed.snn.error_threshold) == (0.01, 0.2)
    assert fixed.with_overrides(control={"u_max": 9.0}).snn.decoder_scale == 0.01  # set, so kept
