"""Figures are written atomically: a PNG at its final name is whole, a failed one leaves nothing."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest

from pam_hybrid_control.analysis.plotting import save_figure


def test_save_figure_writes_a_whole_png_and_closes_the_figure(tmp_path):
    fig = plt.figure()
    fig.gca().plot([0, 1], [1, 0])
    path = save_figure(fig, tmp_path / "figs" / "plan.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in path.parent.iterdir()] == ["plan.png"]
    assert not plt.fignum_exists(fig.number)


def test_a_figure_that_fails_to_save_keeps_the_old_file_and_leaves_no_partial(tmp_path):
    target = tmp_path / "plan.png"
    target.write_bytes(b"old")
    fig = plt.figure()
    fig.gca().text(0.5, 0.5, r"$\notacommand$")  # mathtext fails when drawn
    with pytest.raises(ValueError):
        save_figure(fig, target)
    assert target.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["plan.png"]
    assert not plt.fignum_exists(fig.number)
