"""Tests for swarm.apps.plot on synthetic run directories (no simulation needed)."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from swarm.apps import animation, plot
from swarm.apps.rundir import RunFileError

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NAMES = ["trajectories.png", "distances.png", "errors.png"]
R = 0.3


def make_run(run_dir: Path, n: int, *, barrier: str = "divergent_flow", collide: bool = False,
             steps: int = 401, duration: float = 10.0, summary: bool = True,
             name: str = "synthetic") -> Path:
    """Write a run dir: a static leader, a chain with edges of length 1 along x, each follower
    moving from the wrong side of its neighbour to its slot. ``collide`` sends agent 2 straight
    through the leader (d_2 < 0, the barrier-off picture); otherwise it swerves around it."""
    t = np.linspace(0.0, duration, steps)
    parent = np.arange(-1, n - 1)
    p_star = np.zeros((n, 3))
    for i in range(1, n):
        p_star[i] = p_star[parent[i]] + [1.0, 0.0, 0.0]
    start = p_star.copy()
    start[1:, 0] -= 2.0  # followers start one edge behind their neighbour
    start[1:, 2] += 0.1 * np.arange(1, n)
    s = (1.0 - np.exp(-t / 2.0))[:, None, None]  # 0 -> 1, converging
    p = start + s * (p_star - start)
    if not collide:
        p[:, 1:, 1] += 1.0 * np.sin(np.pi * s[:, :, 0]) * (1 - s[:, :, 0])  # detour around
    v = np.gradient(p, t, axis=0)
    u = np.gradient(v, t, axis=0)
    e = p[:, 1:] - p[:, parent[1:]]
    dist = np.linalg.norm(e, axis=-1)
    d = dist - R
    d_dot = np.gradient(d, t, axis=0)
    phi = d_dot / np.where(np.abs(d) > 1e-3, d, 1e-3)
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez(run_dir / "trajectory.npz", t=t, p=p, v=v, u=u, d=d, phi=phi,
             p_star=np.broadcast_to(p_star, p.shape).copy(), parent=parent, r=np.array(R))
    if summary:
        (run_dir / "summary.json").write_text(json.dumps({
            "collided": bool(d.min() <= 0),
            "min_d": {str(i + 2): float(d[:, i].min()) for i in range(n - 1)},
            "config": {"run": {"name": name}, "controller": {"barrier": barrier}},
        }))
    return run_dir


def check_png(path: Path, min_bytes: int = 10_000) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert len(data) > min_bytes, f"{path} is only {len(data)} bytes"
    width, height = struct.unpack(">II", data[16:24])  # IHDR chunk
    assert width > 400 and height > 300, f"{path} is {width}x{height}"


@pytest.fixture
def pair(tmp_path: Path) -> tuple[Path, Path]:
    """A 4-agent barrier run and its collided barrier-off overlay."""
    return (make_run(tmp_path / "df", 4),
            make_run(tmp_path / "none", 4, barrier="none", collide=True))


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """Capture the figures instead of rendering them, so tests can inspect axes cheaply."""
    captured: dict[str, Any] = {}

    def save(fig: Any, path: Path, tight: bool = False) -> Path:
        captured[Path(path).name] = fig
        return path

    monkeypatch.setattr(plot, "_save", save)
    yield captured
    plot.plt.close("all")


def legend_texts(fig: Any) -> list[str]:
    return [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().texts]


@pytest.mark.parametrize("with_overlay", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_plot_run_writes_three_pngs_n4(pair: tuple[Path, Path], tmp_path: Path,
                                       with_overlay: bool) -> None:
    run, overlay = pair
    out = tmp_path / "figs" / ("overlay" if with_overlay else "single")
    paths = plot.plot_run(run, overlay=overlay if with_overlay else None, out_dir=out)
    assert [p.name for p in paths] == plot.figure_names(overlay if with_overlay else None)
    assert all(p.parent == out for p in paths)
    for p in paths:
        check_png(p)
    assert plot.plt.get_fignums() == [], "plot_run left figures open"


@pytest.mark.slow
def test_plot_run_n20_defaults_to_run_dir(tmp_path: Path) -> None:
    run = make_run(tmp_path / "df20", 20)
    overlay = make_run(tmp_path / "none20", 20, barrier="none", collide=True)
    paths = plot.plot_run(run, overlay=overlay)
    assert paths == [run / name for name in plot.figure_names(overlay)]
    assert [p.name for p in paths] == [n.replace(".png", "-vs-none20.png") for n in NAMES]
    for p in paths:
        check_png(p)


def test_missing_trajectory_raises(tmp_path: Path) -> None:
    empty = tmp_path / "empty_run"
    empty.mkdir()
    with pytest.raises(RunFileError, match="empty_run: no trajectory.npz"):
        plot.plot_run(empty)
    run = make_run(tmp_path / "df", 4)
    with pytest.raises(RunFileError, match="empty_run: no trajectory.npz"):
        plot.plot_run(run, overlay=empty)


@pytest.mark.slow
def test_distance_range_shows_overlay_crossing(pair: tuple[Path, Path],
                                               figures: dict[str, Any]) -> None:
    run, overlay = pair
    d_overlay = np.load(overlay / "trajectory.npz")["d"]
    assert d_overlay.min() < -0.1  # the fixture really collides
    plot.plot_run(run, overlay=overlay)
    ax = figures["distances-vs-none.png"].axes[0]
    low, high = ax.get_ylim()
    assert low < d_overlay.min() and high > 0
    texts = legend_texts(figures["distances-vs-none.png"])
    assert any(t.startswith("divergent_flow") for t in texts)
    assert any(t.startswith("none") and "collided" in t for t in texts)
    # Each edge's legend entry carries both minima, the overlay's one being negative.
    assert any(f"{d_overlay[:, 0].min():.3g}" in t for t in texts)


@pytest.mark.slow
def test_titles_and_labels_from_summary_or_dir_name(tmp_path: Path,
                                                    figures: dict[str, Any]) -> None:
    run = make_run(tmp_path / "bare_run", 4, summary=False)
    plot.plot_run(run)
    title = figures["distances.png"].axes[0].get_title()
    assert "bare_run" in title and "unknown" in title
    named = make_run(tmp_path / "dir", 4, name="paper_fig5", barrier="divergent_flow")
    plot.plot_run(named)
    title = figures["trajectories.png"].axes[0].get_title()
    assert "paper_fig5" in title and "divergent_flow" in title


@pytest.mark.slow
def test_large_n_has_no_per_agent_legend(tmp_path: Path, figures: dict[str, Any]) -> None:
    run = make_run(tmp_path / "df20", 20)
    overlay = make_run(tmp_path / "none20", 20, barrier="none", collide=True)
    plot.plot_run(run, overlay=overlay)
    for name in plot.figure_names(overlay):
        texts = legend_texts(figures[name])
        assert not any(t.startswith("agent ") for t in texts), name
        assert len(texts) <= 12, (name, texts)
    ax = figures["distances-vs-none20.png"].axes[0]
    # Band mode: a min line per run (plus median lines and markers), not one line per edge.
    assert len(ax.get_lines()) < 19


@pytest.mark.slow
def test_small_n_legend_names_agents(pair: tuple[Path, Path], figures: dict[str, Any]) -> None:
    plot.plot_run(*pair)
    texts = legend_texts(figures["trajectories-vs-none.png"])
    assert [t for t in texts if t.startswith("agent ")] == [
        "agent 1 (leader)", "agent 2", "agent 3", "agent 4"]


@pytest.mark.slow
def test_long_series_are_downsampled(tmp_path: Path, figures: dict[str, Any]) -> None:
    run = make_run(tmp_path / "long", 4, steps=20001, duration=20.0)
    plot.plot_run(run)
    for name in NAMES:
        for ax in figures[name].axes:
            for line in ax.get_lines():
                assert len(line.get_xdata()) <= plot.MAX_POINTS + 10, name


@pytest.mark.slow
def test_diverged_overlay_with_nan_and_inf_still_plots(tmp_path: Path) -> None:
    run = make_run(tmp_path / "df", 4)
    overlay = make_run(tmp_path / "none", 4, barrier="none", collide=True)
    arrays = dict(np.load(overlay / "trajectory.npz"))
    for key in ("p", "v", "d"):
        arrays[key][200:] = np.nan
    arrays["p"][150] = np.inf
    arrays["d"][:, 2] = np.nan  # one edge never finite
    np.savez(overlay / "trajectory.npz", **arrays)
    for p in plot.plot_run(run, overlay=overlay, out_dir=tmp_path / "figs"):
        check_png(p)


def test_mismatched_overlay_is_rejected(tmp_path: Path) -> None:
    run = make_run(tmp_path / "df", 4)
    with pytest.raises(ValueError, match="same formation"):
        plot.plot_run(run, overlay=make_run(tmp_path / "other", 5))


@pytest.mark.slow
def test_every_figure_of_a_failed_run_says_it_is_not_the_whole_run(tmp_path: Path,
                                                                  monkeypatch) -> None:
    run = make_run(tmp_path / "df", 4, steps=101)
    summary = json.loads((run / "summary.json").read_text())
    summary.update(failure="world failed: AgentLost: agent 1 is gone", complete=False,
                   ticks_expected=401)
    (run / "summary.json").write_text(json.dumps(summary))
    said: list[str] = []
    titles: list[str] = []
    real = plot._title
    monkeypatch.setattr(plot, "_title", lambda *a: titles.append(real(*a)) or titles[-1])
    plot.plot_run(run, out_dir=tmp_path / "figs", say=said.append)
    monkeypatch.undo()
    assert len(titles) == 3 and all(t.endswith("\nNOT THE WHOLE RUN: 101 of 401 ticks "
                                               "recorded, the run failed") for t in titles)
    assert said == [f"warning: {run}: not the whole run: 101 of 401 ticks recorded, the run "
                    f"failed (world failed: AgentLost: agent 1 is gone). Its figures hold "
                    f"only the ticks recorded"]
    whole = make_run(tmp_path / "whole", 4, steps=101)
    assert not plot.load_run(whole).incomplete and "WHOLE" not in plot._title(
        "Distances", plot.load_run(whole), None)


def test_bad_shape_names_the_array(tmp_path: Path) -> None:
    run = make_run(tmp_path / "df", 4)
    arrays = dict(np.load(run / "trajectory.npz"))
    arrays["d"] = arrays["d"][:, :2]
    np.savez(run / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match=r"trajectory.npz: d: expected shape"):
        plot.plot_run(run)


def test_downsampling_keeps_extremes() -> None:
    idx = plot._sample_index(20001, keep=[12345])
    assert len(idx) <= plot.MAX_POINTS + 2 and 12345 in idx and idx[-1] == 20000
    t = np.arange(20001.0)
    y = np.ones(20001)
    y[7777] = -5.0  # a one-sample dip that striding would miss
    tb, lo = plot._bucket(t, y, np.nanmin)
    assert len(tb) <= plot.MAX_POINTS and lo.min() == -5.0


def test_relative_state_errors_vanish_on_the_desired_formation(tmp_path: Path) -> None:
    run = plot.load_run(make_run(tmp_path / "df", 4, steps=2001, duration=40.0))
    e_err, nu_err = plot.relative_state_errors(run)
    assert e_err.shape == nu_err.shape == (2001, 3)
    # Every follower starts 2 m behind its slot, so only edge 2 (to the fixed leader) is off
    # by 2 m; the other edges are off only by the 0.1 m height steps.
    np.testing.assert_allclose(e_err[0], [np.hypot(2.0, 0.1), 0.1, 0.1])
    assert e_err[-1].max() < 1e-6 and nu_err[-1].max() < 1e-6
    np.testing.assert_allclose(plot.tracking_error(run)[:, 0], 0.0)  # leader on p*_1


@pytest.mark.slow
def test_an_overlay_never_replaces_the_runs_own_figures(pair: tuple[Path, Path],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    def save(fig: Any, path: Path, tight: bool = False) -> Path:  # a file per figure, quickly
        Path(path).write_text(fig.axes[0].get_title() or fig.texts[0].get_text())
        plot.plt.close(fig)
        return path

    monkeypatch.setattr(plot, "_save", save)
    run, overlay = pair
    own = {p.name: p.read_bytes() for p in plot.plot_run(run)}
    drawn = plot.plot_run(run, overlay=overlay)
    assert {p.name for p in drawn}.isdisjoint(own)
    assert {name: (run / name).read_bytes() for name in own} == own


def test_a_run_without_ticks_is_one_clear_error(tmp_path: Path) -> None:
    run = make_run(tmp_path / "df", 4)
    arrays = dict(np.load(run / "trajectory.npz"))
    for key in ("t", "p", "v", "u", "d", "phi", "p_star"):
        arrays[key] = arrays[key][:0]
    np.savez(run / "trajectory.npz", **arrays)
    with pytest.raises(ValueError, match="recorded no tick; there is nothing to draw"):
        plot.plot_run(run)


@pytest.mark.slow
def test_trajectory_legend_and_drawing_order(pair: tuple[Path, Path],
                                             figures: dict[str, Any]) -> None:
    """Without an overlay the legend says 'final position'; with one, dashed lines come after
    (over) the solid ones, which are drawn lighter; the start rings come after the end disks,
    so a static leader shows both."""
    run, overlay = pair
    plot.plot_run(run)
    texts = legend_texts(figures["trajectories.png"])
    assert "final position" in texts and not any("solid run" in t for t in texts)
    plot.plot_run(run, overlay=overlay)
    fig = figures["trajectories-vs-none.png"]
    assert "final position, solid run" in legend_texts(fig)
    lines = fig.axes[0].get_lines()
    styles = [line.get_linestyle() for line in lines]
    assert styles == ["-"] * 4 + ["--"] * 4
    assert all(line.get_alpha() < 1 for line in lines[:4])
    disks_then_rings = [len(c.get_facecolors()) > 0 for c in fig.axes[0].collections]
    assert disks_then_rings[-3:-1] == [True, False]  # end disks, start rings, then p* crosses


@pytest.mark.slow
def test_error_axes_hold_every_curve_of_an_overlay(pair: tuple[Path, Path],
                                                   figures: dict[str, Any]) -> None:
    run, overlay = pair
    plot.plot_run(run, overlay=overlay)
    for ax in figures["errors-vs-none.png"].axes:
        low = ax.get_ylim()[0]
        for line in ax.get_lines():
            y = np.asarray(line.get_ydata(), dtype=float)
            y = y[np.isfinite(y) & (y > 0)]
            assert not len(y) or y.min() >= low, (ax.get_title(loc="left"), y.min(), low)


@pytest.mark.slow
def test_band_legends_take_the_bands_colour(tmp_path: Path, figures: dict[str, Any]) -> None:
    from matplotlib.colors import to_rgb

    plot.plot_run(make_run(tmp_path / "df16", 16))
    for name in ("distances.png", "errors.png"):
        fig = figures[name]
        legend = next(ax.get_legend() for ax in fig.axes if ax.get_legend())
        swatch = next(h for h in legend.legend_handles if "min-max" in h.get_label())
        band = next(c for ax in fig.axes for c in ax.collections
                    if len(c.get_facecolors()) and c.get_facecolors()[0][3] < 0.5)
        assert to_rgb(swatch.get_facecolor()) == pytest.approx(to_rgb(band.get_facecolors()[0]))


@pytest.mark.slow
def test_animate_writes_a_gif(tmp_path: Path) -> None:
    from PIL import Image

    run = make_run(tmp_path / "df", 4, steps=101)
    path = animation.animate_run(run, tmp_path / "a.gif", frames=4, dpi=30)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames >= 3
    assert plot.plt.get_fignums() == []


def test_plot_command_errors_are_one_line(pair: tuple[Path, Path], tmp_path: Path,
                                          capsys) -> None:
    from swarm.apps import cli

    run, _ = pair
    other = make_run(tmp_path / "five", 5)
    assert cli.command().main(["plot", str(run), "--overlay", str(other)],
                              standalone_mode=False) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --overlay") and "has 5 agents" in err
    assert len(err.strip().splitlines()) == 1
