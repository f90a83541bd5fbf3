"""The quality gates: each one fails on what it guards against, names itself and says what to try."""

from __future__ import annotations

import pytest

from fitngp.errors import QualityGateFailed
from fitngp.fitting.config import FieldConfig, FitConfig
from fitngp.fitting.gates import field_gate_failures, fit_gate_failures, raise_on

GOOD = {"steps": 800, "stopped_by": "max_steps", "held_out_psnr": 27.5, "occupied_fraction": 0.08}


def test_a_good_field_passes_every_gate():
    assert field_gate_failures(GOOD, FieldConfig()) == []


@pytest.mark.parametrize("bad, gate", [
    ({"steps": 14, "stopped_by": "time_cap"}, "field.gate_min_step_fraction"),
    ({"held_out_psnr": 13.0}, "field.gate_min_psnr_db"),
    ({"occupied_fraction": 0.62}, "field.gate_max_occupied"),
])
def test_each_field_gate_catches_its_failure(bad, gate):
    fails = field_gate_failures({**GOOD, **bad}, FieldConfig())
    assert [f[0] for f in fails] == [gate]
    with pytest.raises(QualityGateFailed) as e:
        raise_on(fails, "field")
    assert e.value.gate == gate and gate in str(e.value) and e.value.hint


def test_a_time_cap_says_so_and_a_gate_can_be_turned_off():
    (fail,) = field_gate_failures({**GOOD, "steps": 14, "stopped_by": "time_cap"}, FieldConfig(budget_s=171))
    assert "14 of its 800 steps before the wall-clock cap of 171 s" in fail[1]
    assert field_gate_failures({**GOOD, "steps": 14}, FieldConfig(gate_min_step_fraction=0)) == []


def test_fit_gates_refuse_nothing_found_and_unexplained_matter():
    assert [f[0] for f in fit_gate_failures(0, 5, 5, FitConfig())] == ["fit.gate_min_objects"]
    assert fit_gate_failures(5, 5, 0, FitConfig()) == []
    assert fit_gate_failures(0, 0, 0, FitConfig(gate_min_objects=0)) == []
    fails = fit_gate_failures(2, 6, 4, FitConfig(gate_min_explained=0.5))
    assert [f[0] for f in fails] == ["fit.gate_min_explained"] and "33%" in fails[0][1]
