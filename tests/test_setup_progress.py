"""A long run's set-up shows its progress, and a long teaching loop its time estimate
(torch_aitl.app.setup_progress); a short one prints nothing of either."""

import io
import time

import pytest

from torch_aitl.app.setup_progress import SetupProgress, teaching_estimate
from torch_aitl.experiment import build_experiment


def test_a_long_set_up_names_each_part_it_is_in_and_says_when_it_is_done():
    out = io.StringIO()
    with SetupProgress(after=0.05, every=0.05, stream=out) as setup:
        setup("target")
        time.sleep(0.3)
        setup("initial fit")
        time.sleep(0.3)
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("set-up: target... ") and lines[0].endswith(" s")
    assert any(line.startswith("set-up: initial fit... ") for line in lines)
    assert lines[-1].startswith("set-up: done in ")


def test_a_short_set_up_or_progress_off_prints_nothing():
    for kw in ({"after": 5.0}, {"after": 0.01, "enabled": False}):
        out = io.StringIO()
        with SetupProgress(stream=out, every=0.01, **kw) as setup:
            setup("target")
            time.sleep(0.1)
        assert out.getvalue() == ""


def test_an_interrupted_set_up_prints_no_done_line():
    out = io.StringIO()
    with pytest.raises(KeyboardInterrupt):
        with SetupProgress(after=0.02, every=1.0, stream=out):
            time.sleep(0.1)
            raise KeyboardInterrupt
    assert "done" not in out.getvalue() and out.getvalue().startswith("set-up: world... ")


def test_build_experiment_reports_its_parts_in_order():
    parts = []
    build_experiment({"runs": 2, "steps": 2, "teacher": {"name": "agnostic"}}, progress=parts.append)
    assert parts == ["world", "target", "initial fit", "teacher"]


def test_the_teaching_estimate_only_for_minutes_of_work():
    assert teaching_estimate(0.3, 3, 297) is None  # 30 s more: the progress bar is enough
    line = teaching_estimate(3.0, 3, 297)  # 1 s per step: about 5 min more
    assert line == "teaching: about 5.0 min more (1 s per step over the first 3 steps; 297 steps left)"
    assert teaching_estimate(30.0, 3, 1000).startswith("teaching: about 2.8 h more")
    assert teaching_estimate(3.0, 0, 10) is None and teaching_estimate(3.0, 3, 0) is None
