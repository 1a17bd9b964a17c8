"""bench_forward_models smoke run: every figure present and positive (no timing assertion)."""

from __future__ import annotations

from ppuu.bench.forward import bench_forward_models


def test_quick_bench_reports_every_figure():
    out = bench_forward_models(presets=("tiny",), variants=("cfm", "dfm-km"), quick=True)
    cfm, dfm = out["results"]["tiny"]["cfm"], out["results"]["tiny"]["dfm-km"]
    for key in ("step_b1_ms", "rollout3_b1_ms", "step_b2_ms", "rollout3_b2_ms",
                "rollout3_b1_grad_to_actions_ms",
                "train_step_deterministic_ms", "train_step_latent_ms"):
        assert cfm[key] > 0, key
    assert "rollout3_b1_grad_to_actions_ms" not in dfm and dfm["rollout3_b2_ms"] > 0
    assert cfm["parameters"] > dfm["parameters"] > 0 and out["horizon"] == 3
