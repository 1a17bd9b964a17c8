"""What a user sees while waiting and when a run cannot start (issue 20 items 2-3): one-line refusals of
--gui without a display and --backend ray without Ray, progress on stderr only when asked (or on a
terminal), the library's logging silenceable, episode lines written above the progress bar."""

from __future__ import annotations

import logging
import sys

import pytest

from cosim.cli import run_cosim

SLOT = "0500-0515"


def _one_line(text: str) -> str:
    assert text.strip().count("\n") == 0 and "Traceback" not in text, text
    return text.strip()


def test_gui_without_a_display_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr("cosim.runtime.world.get_world",
                        lambda *a, **k: pytest.fail("loaded data before refusing"))
    assert run_cosim.main(["--gui", "--controller", "expert", "--episodes", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("error: --gui needs a display") and "use --video" in line


def test_backend_ray_without_ray_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    monkeypatch.setattr("cosim.runtime.world.get_world",
                        lambda *a, **k: pytest.fail("loaded data before refusing"))
    assert run_cosim.main(["--backend", "ray", "--controller", "expert", "--episodes", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("error: --backend ray needs Ray")
    assert 'pip install -c constraints.txt -e ".[ray]"' in line and 'pip install "ray>=2.9"' in line


def test_recording_progress_on_stderr_only_when_asked(capsys):
    from cosim.record import record

    quick = "0400-0415"  # the slot with the shortest warm-up (120 s of simulation before recording)
    record(quick, minutes=0.1, seed=1, progress=True)
    err = capsys.readouterr().err
    assert f"record {quick}" in err and "sim s" in err
    record(quick, minutes=0.1, seed=1)
    assert capsys.readouterr().err == ""


class _Stop(Exception):
    pass


def test_first_use_recording_is_announced_and_silenceable(tmp_path, monkeypatch, caplog):
    """default_slot_path: an INFO line on the 'cosim' logger (the CLI shows it; a library user silences
    it like any logger), and a bar when stderr is a terminal (not here, under capture) or when asked."""
    from cosim import record as rec

    asked = []

    def fake_record(*a, progress=False, **k):
        asked.append(progress)
        raise _Stop

    monkeypatch.setenv(rec.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(rec.cache, "record", fake_record)
    caplog.set_level(logging.INFO, logger="cosim")
    with pytest.raises(_Stop):
        rec.default_slot_path(SLOT, minutes=0.1)
    assert any(r.name == "cosim.record" and f"recording slot {SLOT}" in r.getMessage()
               for r in caplog.records)
    with pytest.raises(_Stop):
        rec.default_slot_path(SLOT, minutes=0.1, progress=True)
    assert asked == [False, True]  # stderr is not a terminal under pytest's capture
    caplog.clear()
    caplog.set_level(logging.WARNING, logger="cosim")  # = logging.getLogger("cosim").setLevel(WARNING)
    with pytest.raises(_Stop):
        rec.default_slot_path(SLOT, minutes=0.1)
    assert not [r for r in caplog.records if r.name.startswith("cosim")]


def test_cli_shows_library_info_lines_on_stderr(capsys):
    from cosim.cli import configure_logging

    before = logging.getLogger("cosim").level
    try:
        configure_logging()
        configure_logging()  # once per process: a second call adds no second handler
        logging.getLogger("cosim.record").info("recording slot X")
        assert capsys.readouterr().err == "recording slot X\n"
    finally:
        log = logging.getLogger("cosim")
        log.handlers = [h for h in log.handlers if type(h).__name__ != "_TqdmHandler"]
        log.setLevel(before)
        logging.getLogger("ppuu").handlers = [h for h in logging.getLogger("ppuu").handlers
                                              if type(h).__name__ != "_TqdmHandler"]


def test_episode_lines_go_above_the_bar_and_the_bar_shows_steps(slot_dir, monkeypatch, capsys):
    """Each episode's line goes through tqdm.write (above the bar, not through it), and the sequential
    bar is given the running episode's step."""
    import tqdm

    import cosim.eval.evaluate as evaluate

    written, steps = [], []
    real_write = tqdm.tqdm.write
    monkeypatch.setattr(tqdm.tqdm, "write", classmethod(lambda cls, s, file=None, **k: (
        written.append(s), real_write(s, file=file, **k))[-1]))
    monkeypatch.setattr(evaluate, "step_postfix", lambda bar: lambda step, cap: steps.append((step, cap)))
    assert run_cosim.main(["--data", str(slot_dir), "--controller", "expert", "--episodes", "1",
                           "--max-steps", "5"]) == 0
    out = capsys.readouterr().out
    assert [s for s in written if s.startswith("  vehicle")] and all(
        line in "\n".join(written) for line in out.splitlines() if line.startswith("  vehicle"))
    assert steps and steps[-1][1] == 5 and max(s for s, _ in steps) <= 5
