"""scripts/table2.py on a small dataset: every timing row, the opt-in settings' rows and the ratios."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # builds a dataset, loads five models, runs CFM-KM MPC: ~1-2 min
def test_table2_times_every_row_and_the_opt_in_settings(slot_dir, tmp_path, load_script):
    from cosim.learn.dataset_build import BuildConfig, build

    data = tmp_path / "ds"
    build(BuildConfig(slots=("0500-0515",), out=data, data_dir=Path(slot_dir), max_vehicles=60,
                      progress=False))
    out = tmp_path / "t2.json"
    rc = load_script("table2").main(["--data", str(data), "--episodes", "1", "--steps", "2", "--mpc-steps",
                                     "2", "--predict-every", "2", "--examples", "0", "--bench", "--out",
                                     str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    timing = res["timing_ms_per_step"]
    suffixes = ("", ", min_pixel 0.01", ", predict every 2", ", predict every 2, min_pixel 0.01")
    for s in suffixes:
        for base in ("dfm-km-mpc", "dfm-km-mpc (cfm-km fm, zero actions)"):
            t = timing[base + s]
            assert t["ms"] > 0 and t["cpu_ms"] > 0
            # A predict-every-K row is timed over whole K-step cycles (here 2 steps of 1 episode).
            assert t["steps"] == 2
    assert res["spread"] == {} and res["predict_every"] == 2 and res["min_pixel"] == 0.01
    b = res["bench"]
    for key in ("same_fm", "same_fm_predict_every_2_min_pixel_0.01", "predict_every_2"):
        for unit in ("", "_cpu"):
            assert b[f"dfm_over_cfm_km_mpc_{key}{unit}"] > 0
