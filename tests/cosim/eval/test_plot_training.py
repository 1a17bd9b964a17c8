"""scripts/plot_training.py (cosim.cli.plot_training): loss curves of forward-model and policy runs."""

from __future__ import annotations

import csv

from cosim.cli import plot_training


def _write(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _forward_run(d):
    d.mkdir()
    _write(d / "log.csv", ["step", "phase", "loss", "image_mse", "state_mse", "kl", "grad_norm", "seconds"],
           [[k, "latent" if k >= 6 else "deterministic", 1.0 / (k + 1), 0.1, "nan", "nan", 1, k]
            for k in range(10)] + [[10, "latent", "nan", "nan", "nan", "nan", "nan", 10]])
    _write(d / "val.csv", ["step", "phase", "image_mse", "vehicle_mse", "copy_last_vehicle_mse"],
           [[5, "deterministic", 0.3, 0.2, 0.05], [10, "latent", 0.2, 0.1, 0.05]])
    return d


def _policy_run(d):
    d.mkdir()
    _write(d / "log.csv", ["step", "lr", "loss", "cost", "seconds"],
           [[k, 1e-3, 0.5 - 0.01 * k, "nan" if k < 3 else 0.4, k] for k in range(8)])
    _write(d / "val.csv", ["step", "cost", "extra"], [[4, 0.3, "{}"], [8, 0.25, "{}"]])
    return d


def test_plots_forward_and_policy_runs(tmp_path, capsys):
    fm, pl = _forward_run(tmp_path / "fm"), _policy_run(tmp_path / "pl")
    run = plot_training.read_run(fm / "log.csv")
    assert run["kind"] == "forward" and run["name"] == "fm" and run["val"]["vehicle_mse"] == [0.2, 0.1]
    assert plot_training.read_run(pl)["kind"] == "policy"
    out = tmp_path / "figs" / "curves.png"
    assert plot_training.main([str(fm), str(pl), "--out", str(out), "--smooth", "3", "--title", "t"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert capsys.readouterr().out.strip() == str(out)


def test_running_mean_skips_non_finite_values():
    nan = float("nan")
    got = plot_training.running_mean([nan, 1.0, 3.0, nan, 5.0], 2)
    assert got[0] != got[0] and got[1:] == [1.0, 2.0, 2.0, 4.0]


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert plot_training.main([str(tmp_path / "none"), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no log.csv" in err
    (tmp_path / "log.csv").write_text("a,b\n1,2\n")
    assert plot_training.main([str(tmp_path / "log.csv"), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a training log" in capsys.readouterr().err
    assert plot_training.main([str(_policy_run(tmp_path / "p")), "--out", "x.png", "--smooth", "0"]) == 2
    assert not (tmp_path / "x.png").exists()
