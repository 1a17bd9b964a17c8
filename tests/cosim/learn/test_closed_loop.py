"""Closed-loop validation while a policy trains (cosim.learn.closed_loop): val-split egos, real episodes."""

from __future__ import annotations

import pytest
import torch

from cosim.errors import InputError
from cosim.learn.closed_loop import ClosedLoopConfig, ClosedLoopValidator, summarise
from cosim.learn.egos import EgoList, SplitConfig, recomputed_split, split_egos, write_test_egos
from cosim.runtime.results import EpisodeKey, EpisodeResult
from ppuu.dataset_store import SPLITS
from ppuu.models.policy import PolicyNet, policy_config
from ppuu.train.synthetic import NORMALISER

SLOT = "0500-0515"


@pytest.fixture(scope="module")
def ego_file(slot_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("egos") / "test-egos.json"
    write_test_egos(None, out, data_dir=slot_dir, command="test", recompute=SplitConfig(slots=(SLOT,)))
    return out


def test_split_egos_are_the_val_split_and_never_test_egos(ego_file, slot_dir, world):
    data, egos = split_egos("val", 100, ego_file, slot_dir)
    episodes, split = recomputed_split(world, SplitConfig(slots=(SLOT,)))
    val_ids = {int(v) for v in episodes[split == SPLITS.index("val"), 1]}
    ids = [e.vehicle_id for e in egos]
    assert ids and set(ids) <= val_ids & set(world.episode_vehicles(SLOT).tolist())
    assert not set(ids) & {e.vehicle_id for e in EgoList.load(ego_file).egos[SLOT]}
    assert [e.start_frame for e in egos] == sorted(e.start_frame for e in egos)
    # A smaller pick is a deterministic subset, from the middle of the slot rather than its start.
    _, two = split_egos("val", 2, ego_file, slot_dir)
    assert two == split_egos("val", 2, ego_file, slot_dir)[1] and set(two) <= set(egos)
    if len(egos) > 2:
        assert two[0] != egos[0]
    with pytest.raises(InputError, match="split"):
        split_egos("validation", 1, ego_file, slot_dir)


def test_validator_drives_the_policy_deterministically_without_changing_it(ego_file, slot_dir):
    torch.manual_seed(0)
    policy = PolicyNet(policy_config("tiny"), NORMALISER).train()
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    cfg = ClosedLoopConfig(episodes=2, max_steps=15, every=100, egos_file=str(ego_file), data=str(slot_dir))
    validator = ClosedLoopValidator("cfm-km-pl", cfg)
    assert len(validator.egos) == 2
    assert validator(50, policy) == {}  # not due
    first = validator(100, policy)
    assert first["closed_loop_episodes"] == 2 and "closed_loop_errors" not in first
    assert first["closed_loop_success"] + first["closed_loop_failure"] + first["closed_loop_timeout"] == 1.0
    assert first["closed_loop_distance_m"] > 0
    assert validator(7, policy, final=True) == first  # the same weights: the same outcomes
    assert policy.training and all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    with pytest.raises(InputError, match="not a policy method"):
        ClosedLoopValidator("idm", cfg)


def test_summary_counts_errors_and_names_them():
    key = EpisodeKey(SLOT, 1, "cfm-pl")
    ok = EpisodeResult.failed(key, "boom")
    s = summarise([ok])
    assert s["closed_loop_failure"] == 0 and s["closed_loop_errors"] == ["boom"]
    with pytest.raises(InputError):
        ClosedLoopConfig(episodes=0)


def test_expert_shadow_measures_the_policy_against_the_experts_own_drive(ego_file, slot_dir, tmp_path):
    from cosim.runtime.episode import Episode
    from cosim.runtime.specs import ControllerSpec, file_hash
    from ppuu.control.baselines import ExpertController
    from ppuu.models.policy import save_policy

    torch.manual_seed(0)
    policy = PolicyNet(policy_config("tiny"), NORMALISER)
    head = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():  # a constant normalised output (0.5, -0.2): executed as 0.5 * std + mean
        head.weight.zero_()
        head.bias.copy_(torch.tensor([0.5, -0.2]))
    const = policy.clamp_and_denormalise(torch.tensor([[0.5, -0.2]]))[0].double().numpy()
    cfg = ClosedLoopConfig(episodes=2, max_steps=20, egos_file=str(ego_file), data=str(slot_dir), shadow=True)
    validator = ClosedLoopValidator("dfm-km-pl", cfg)
    out = validator.shadow(policy)
    expert_actions = []

    class Recorder(ExpertController):
        def act(self, obs):
            a = super().act(obs)
            expert_actions.append(a[0])
            return a

    for ego in validator.egos:
        key = validator._key(ego, ControllerSpec("expert"))
        Episode(validator.world, key, Recorder(), validator.episode_config).run()
    mean = sum(expert_actions) / len(expert_actions)
    assert out["shadow_steps"] == len(expert_actions) == 40
    assert out["shadow_accel_bias"] == pytest.approx(const[0] - mean[0], abs=1e-9)
    assert out["shadow_turn_bias"] == pytest.approx(const[1] - mean[1], abs=1e-9)
    assert out["shadow_accel_rmse"] >= abs(out["shadow_accel_bias"])
    assert set(validator(0, policy, final=True)) >= {"closed_loop_success", "shadow_accel_bias"}
    # The validation's records name the weights they judged, as an evaluation's key does (the bytes of a
    # checkpoint are a function of its weights, so a save of the same policy has the same hash).
    save_policy(tmp_path / "same", policy, provenance={"method": "dfm-km-pl"})
    assert {r.checkpoint for r in validator.run(policy)} == {file_hash(tmp_path / "same.safetensors")}


def test_summary_counts_every_outcome_in_one_bucket():
    """Review item (b): `log_exhausted` was in no bucket (success + failure + timeout < 1 without an
    error).  It is a timeout, as in cosim.eval.tables / cosim.eval.reporting: the episode was not failed."""
    import dataclasses

    from cosim.runtime.results import OUTCOMES

    key = EpisodeKey(SLOT, 1, "cfm-pl")
    base = EpisodeResult.failed(key, "")
    results = [dataclasses.replace(base, outcome=o, error="") for o in OUTCOMES if o != "error"]
    s = summarise(results)
    assert s["closed_loop_success"] + s["closed_loop_failure"] + s["closed_loop_timeout"] == pytest.approx(1)
    ex = summarise([dataclasses.replace(base, outcome="log_exhausted", error="")])
    assert ex["closed_loop_timeout"] == 1 and ex["closed_loop_failure"] == 0
