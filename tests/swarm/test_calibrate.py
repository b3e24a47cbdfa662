"""swarm calibrate's fit (swarm.apps.calibrate.fit), on ages a known reliable model made: the
real stack's run is tests/e2e/test_namespaces.py's."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm import config
from swarm.apps import calibrate

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
pytestmark = pytest.mark.slow  # a fit searches a few thousand models: seconds each


#: Messages a link of the summaries below carried (the fit models as many a stream): few, so
#: that a fit takes a second or two.
N = 1000


def _summary(ages: dict[str, float]) -> dict:
    """A calibration run's summary whose agents all met ``ages`` on the sense links (and
    missed ``ages["missing"]`` of the messages, where it is given)."""
    arrival: dict = {"age_s": {q: ages[q] for q in ("p50", "p90", "p99")}}
    if "missing" in ages:
        arrival["missing_fraction"] = ages["missing"]
    return {"ticks": N, "links": {"sense": {str(i): {"arrival": arrival} for i in (2, 3, 4)}}}


@pytest.mark.parametrize("truth", [
    # (many fast retransmits and a few timeouts: the retransmits fixture below)
    {"latency": 0.0005, "rto": 0.05, "fast_share": 0.0, "fast_retransmit": 0.001},
    # a median of a tick and a tail of a timeout: only with the messages behind it lost
    {"latency": 0.0005, "rto": 0.3, "fast_share": 0.5, "fast_retransmit": 0.002, "queue": 0},
], ids=["timeouts-only", "queue"])
def test_the_fit_finds_a_model_that_meets_the_ages_it_was_given(truth: dict) -> None:
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    dt = cfg["run"]["dt"]
    measured = calibrate._quantiles(0.05, dt, 1, **truth, n=N)
    (fitted,) = calibrate.fit(cfg, [_summary(measured)]).values()
    assert fitted["model"] == "reliable" and fitted["dropout"] == 0.05
    for q in ("p50", "p99"):  # in the emulator's resolution: under a tick is a tick
        got, want = max(fitted["fitted"][q], dt), max(measured[q], dt)
        assert abs(got / want - 1) <= 0.3, (q, fitted, measured)
    table = calibrate.fragment("paper.toml", cfg, {"sense": fitted}, 5.0)
    loaded = config.load(PAPER, [f"links.sense.{k}={fitted[k]}" for k in
                                 ("latency", "dropout", *calibrate.RELIABLE_KEYS)
                                 if fitted[k] is not None]
                         + ["links.sense.model=reliable"])
    assert loaded["links"]["sense"]["fast_share"] == fitted["fast_share"]
    assert loaded["links"]["sense"].get("queue") == fitted["queue"]
    assert f"fast_share = {fitted['fast_share']!r}" in table
    assert ("queue = " in table) == (fitted["queue"] is not None)


def test_several_runs_are_fitted_at_their_median_quantiles() -> None:
    """--runs: the real stack's quantiles move by more than 30 % from run to run, so the fit
    takes the runs' median; a class missing from a run is not fitted."""
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    runs = [{"p50": 0.0005, "p90": 0.001, "p99": p99} for p99 in (0.4, 0.2, 0.6)]
    (fitted,) = calibrate.fit(cfg, [_summary(r) for r in runs]).values()
    assert fitted["measured"]["p99"] == 0.4
    assert fitted["runs"] == [{**r, "missing": None} for r in runs]
    table = calibrate.fragment("paper.toml", cfg, {"sense": fitted}, 5.0, 3)
    assert "3 run(s)" in table and "each run's p99: 400.00, 200.00, 600.00 ms" in table
    assert calibrate.fit(cfg, [_summary(runs[0]), {"links": {}}]) == {}


@pytest.fixture(scope="module")
def retransmits() -> tuple[dict, dict, float]:
    """Ages of many fast retransmits and a few timeouts, every message arrived, and the fit
    of them: (measured, fitted, dt)."""
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    dt = cfg["run"]["dt"]
    measured = calibrate._quantiles(0.05, dt, 1, 0.0005, 0.2, 0.9, 0.002, n=N)
    (fitted,) = calibrate.fit(cfg, [_summary(measured)]).values()
    return measured, fitted, dt


def test_a_single_timeout_cannot_meet_fast_retransmits_and_timeouts_at_once(
        retransmits: tuple[dict, dict, float]) -> None:
    """Why the fit has fast_share: those ages are out of reach of every rto alone."""
    measured, fitted, dt = retransmits
    best = min(calibrate._error(calibrate._quantiles(0.05, dt, 1, 0.0005, rto, n=N), measured,
                                dt)
               for rto in calibrate.RTO_GRID)
    assert calibrate._error(fitted["fitted"], measured, dt) < best / 10


def test_the_fit_loses_no_more_than_the_real_stack_did(
        retransmits: tuple[dict, dict, float]) -> None:
    """A queue can meet a tail by losing most messages: for those ages, the fit without the
    missing share chose a model that lost 85 % of them. Told that none was missing, it finds
    one that loses none and meets the ages."""
    measured, fitted, dt = retransmits
    assert measured["missing"] == 0.0 and fitted["measured"]["missing"] == 0.0
    assert fitted["fitted"]["missing"] < 0.01, fitted
    for q in ("p50", "p99"):
        got, want = max(fitted["fitted"][q], dt), max(measured[q], dt)
        assert abs(got / want - 1) <= 0.3, (q, fitted, measured)


def test_a_command_never_sent_is_not_the_command_link_s_loss() -> None:
    """A realtime agent sends no command for a measurement it skipped: of 1000 seqs, 400
    never came, but the agent sent 600 and the world received them all. The fit is told
    that nothing was lost (lost_fraction), not that 40 % went missing. Where one agent's
    count is absent, the share missing is all there is to go on, for every agent, and the
    fragment says it counts commands never sent."""
    arrival = {"age_s": {"p50": 0.001, "p90": 0.002, "p99": 0.2}, "missing_fraction": 0.4}
    joined = {**arrival, "sender_sent": 600, "lost_fraction": 0.0}
    summary = {"ticks": N, "links": {"command": {str(i): {"arrival": joined} for i in (1, 2)}}}
    assert calibrate.measured_ages(summary, "command") == {**arrival["age_s"], "missing": 0.0}
    summary["links"]["command"]["2"]["arrival"] = arrival
    assert calibrate.measured_ages(summary, "command") == {
        **arrival["age_s"], "missing": 0.4, "never_sent_counted": True}
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    fitted = calibrate.fit(cfg, [summary])
    assert fitted["command"]["measured"]["never_sent_counted"] is True
    assert "40.0 % missing, never sent included" in calibrate.fragment("paper.toml", cfg,
                                                                       fitted, 5.0)
