"""The stress scenario: its records say which weights drove the ego."""

from __future__ import annotations

import json

from cosim.eval.scenarios import StressConfig, run_stress
from cosim.runtime.specs import validate_controller
from cosim.runtime.world import get_world
from ppuu.models.policy import shipped_policy


def test_stress_records_carry_the_checkpoint_hash_of_each_policy_seed():
    world = get_world(None)
    cfg = StressConfig(duration=3.0)  # 1 s of control after the 2-s context: enough for a record
    hashes = []
    for seed in (1, 2):
        spec = validate_controller(f"cfm-km-pl@{shipped_policy('cfm-km-pl', seed)}")
        _, result, _ = run_stress(world, spec, cfg)
        assert result.error == ""
        assert result.checkpoint == spec.checkpoint != ""
        assert json.loads(result.to_json())["checkpoint"] == spec.checkpoint
        hashes.append(result.key_id())
    assert hashes[0] != hashes[1]  # two seeds never share a key (resume keeps both)
