"""What a run's outputs say about it: the force plot's title and marks, and a partial fitness."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rtforce import hil, plots
from rtforce.cli.cmd_hil import _summary
from rtforce.core.config import Config
from rtforce.hil import HilOptions
from rtforce.protocol import ControllerReport, Segment, SegmentResult
from rtforce.simulate import SwarmTraces

TS = 1e-3


@pytest.fixture
def drawn(monkeypatch) -> list:
    """The figures plot_response draws, kept instead of saved."""
    figures: list = []
    monkeypatch.setattr(plots, "_save", lambda fig, path: figures.append(fig))
    return figures


def _traces(force: np.ndarray, reference: np.ndarray) -> SwarmTraces:
    zeros = np.zeros_like(force)
    return SwarmTraces(
        force[None], zeros[None], zeros[None].astype(int), reference, np.zeros(1, bool), TS, zeros[None]
    )


def test_the_title_names_gains_bus_mode_and_a_partial_fitness():
    title = plots.response_title(
        "hil", "0.01, 0.1, 9.263", bus="socketcan:vcan0", mode="lockstep", fitness=12.5,
        note="partial: stopped by controller sensor_fault after 1.5 s of tracking",
    )  # fmt: skip
    for part in ("0.01, 0.1, 9.263", "socketcan:vcan0", "lockstep", "fitness 12.5", "partial: stopped by"):
        assert part in title


def test_the_force_plot_marks_band_excursions_and_stops(drawn):
    reference = np.full(1000, 5.0)
    force = np.full(1000, 5.0)
    force[400:410] = 8.0  # 3 N off: beyond the 2 N band after having been inside it
    plots.plot_response(
        _traces(force, reference), "unused.png", title="T", band=2.0, events=[(0.9, "stopped: x")]
    )
    ax_force = drawn[0].axes[0]
    assert ax_force.get_title() == "T"
    marked = next(line for line in ax_force.get_lines() if line.get_label() == "band excursion")
    assert np.allclose(marked.get_xdata(), np.arange(400, 410) * TS)
    stops = [line for line in ax_force.get_lines() if list(line.get_xdata()) == [0.9, 0.9]]
    assert len(stops) == 1
    assert any(text.get_text() == "stopped: x" for text in ax_force.texts)


def test_a_held_band_marks_no_excursion(drawn):
    reference = np.full(1000, 5.0)
    plots.plot_response(_traces(reference + 1.0, reference), "unused.png", title="T", band=2.0)
    assert "band excursion" not in [line.get_label() for line in drawn[0].axes[0].get_lines()]


def test_the_force_plot_shows_the_stiffness_estimate_on_a_panel_of_its_own(drawn):
    reference = np.full(1000, 5.0)
    k = np.where(np.arange(1000) < 100, 1000.0, 2500.0)
    std = np.where(np.arange(1000) < 100, np.inf, np.where(np.arange(1000) < 300, 100.0, 10.0))
    zeros = np.zeros(1000)
    traces = SwarmTraces(
        reference[None], zeros[None], zeros[None].astype(int), reference, np.zeros(1, bool), TS,
        k[None], std[None],
    )  # fmt: skip
    model = Config().model  # prior 1000, envelope [200, 5000], trusted within 1 %
    plots.plot_response(traces, "unused.png", title="T", band=2.0, events=[(0.9, "stopped: x")], model=model)
    ax_force, ax_k, _ = drawn[0].axes
    assert [ax.get_ylabel() for ax in drawn[0].axes] == ["force (N)", "stiffness (N/rad)", "voltage (V)"]
    assert ax_force.get_title() == "T"  # the title and the marks stay
    assert ax_k.get_shared_x_axes().joined(ax_force, ax_k)  # time-aligned with the force
    estimate = next(line for line in ax_k.get_lines() if line.get_label() == "estimate")
    np.testing.assert_array_equal(estimate.get_ydata(), k)
    labels = [text.get_text() for text in ax_k.get_legend().get_texts()]
    assert labels == ["±3 std", "estimate", "prior 1000", "envelope [200, 5000]"]
    band = next(c for c in ax_k.collections if c.get_label() == "±3 std")
    vertices = band.get_paths()[0].vertices
    assert vertices[:, 0].min() == pytest.approx(0.1) and vertices[:, 1].max() == pytest.approx(2800.0)
    assert [text.get_text() for text in ax_k.texts] == ["settled at 0.3 s"]  # 10 is 0.4 % of 2500
    for ax in drawn[0].axes:  # the stop is marked on every panel
        assert any(list(line.get_xdata()) == [0.9, 0.9] for line in ax.get_lines())


def _segment_result(samples: int) -> SegmentResult:
    reference = np.where(np.arange(samples) < 100, 0.0, 10.0)
    return SegmentResult(
        Segment("run", (0.01, 0.1, 9.263), samples, 0), 0, reference, reference - 0.5,
        np.zeros(samples), np.zeros(samples), np.zeros(samples), np.ones(samples, bool),
    )  # fmt: skip


def _report(fault: str) -> dict:
    controller = ControllerReport("a reason", fault, 1500, {}, {})
    segments = [_segment_result(1500)]
    return hil._build_report(Config(), HilOptions(), "virtual:x", segments, controller, None, None, 0)


def test_a_run_stopped_by_a_fault_labels_its_fitness_partial(tmp_path: Path, capsys):
    report = _report("force_timeout")
    assert report["fitness_partial"] is True
    assert report["fitness_note"] == "partial: stopped by controller force_timeout after 1.5 s of tracking"
    _summary(report, tmp_path)
    fitness_line = next(line for line in capsys.readouterr().out.splitlines() if "fitness" in line)
    assert "(partial: stopped by controller force_timeout" in fitness_line


def test_a_complete_run_has_a_whole_fitness():
    report = _report("none")
    assert report["fitness_partial"] is False and "fitness_note" not in report
    assert report["gains"] == {"mass": 0.01, "spring": 0.1, "damper": 9.263}


def test_simulate_titles_its_plot_and_marks_a_divergence(tmp_path: Path, drawn, capsys):
    from rtforce.cli.main import main

    config = tmp_path / "diverge.toml"
    config.write_text(
        "[fitness]\ndivergence_force = 100.0\n[safety]\nforce_limit = 800.0\nband_excursion = 0.0\n"
    )
    argv = ["simulate", "--gains", "0.01,0.01,1", "--no-hybrid", "--config", str(config)]
    assert main([*argv, "--plot", str(tmp_path / "f.png")]) == 0
    capsys.readouterr()
    ax_force = drawn[0].axes[0]
    title = ax_force.get_title()
    assert "M, K, B = 0.01, 0.01, 1" in title and "offline, hybrid off" in title
    assert "fitness 1e+09 (the penalty: diverged at" in title
    assert any(text.get_text() == "diverged: |F| > 100 N" for text in ax_force.texts)
    ax_k = drawn[0].axes[1]
    assert ax_k.get_ylabel() == "stiffness (N/rad)" and ax_k.get_ylim() == pytest.approx(
        (200 / 1.5, 5000 * 1.5)
    )


def test_simulate_marks_a_safety_stop_and_labels_its_fitness_partial(tmp_path: Path, drawn, capsys):
    from rtforce.cli.main import main

    config = tmp_path / "stop.toml"
    config.write_text(
        "[fitness]\ndivergence_force = 100.0\n[safety]\nforce_limit = 90.0\nband_excursion = 0.0\n"
    )
    argv = ["simulate", "--gains", "0.01,0.01,1", "--no-hybrid", "--config", str(config)]
    assert main([*argv, "--plot", str(tmp_path / "f.png")]) == 0
    capsys.readouterr()
    ax_force = drawn[0].axes[0]
    assert "(partial: stopped by sensor_fault at" in ax_force.get_title()
    assert any(text.get_text() == "stopped: sensor_fault" for text in ax_force.texts)
