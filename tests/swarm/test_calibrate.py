"""swarm calibrate's fit (swarm.apps.calibrate.fit), on ages a known reliable model made: the
real stack's run is tests/e2e/test_namespaces.py's."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarm import config
from swarm.apps import calibrate

PAPER = Path(__file__).resolve().parents[2] / "configs" / "paper.toml"
pytestmark = pytest.mark.slow  # a fit searches a few thousand models: seconds each


def _summary(ages: dict[str, float]) -> dict:
    """A calibration run's summary whose agents all met ``ages`` on the sense links."""
    return {"links": {"sense": {str(i): {"arrival": {"age_s": ages}} for i in (2, 3, 4)}}}


@pytest.mark.parametrize("truth", [
    {"latency": 0.0005, "rto": 0.2, "fast_share": 0.9, "fast_retransmit": 0.002},
    {"latency": 0.0005, "rto": 0.05, "fast_share": 0.0, "fast_retransmit": 0.001},
], ids=["fast-retransmits", "timeouts-only"])
def test_the_fit_finds_a_model_that_meets_the_ages_it_was_given(truth: dict) -> None:
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    dt = cfg["run"]["dt"]
    measured = calibrate._quantiles(0.05, dt, 1, **truth)
    (fitted,) = calibrate.fit(cfg, _summary(measured)).values()
    assert fitted["model"] == "reliable" and fitted["dropout"] == 0.05
    for q in ("p50", "p99"):  # in the emulator's resolution: under a tick is a tick
        got, want = max(fitted["fitted"][q], dt), max(measured[q], dt)
        assert abs(got / want - 1) <= 0.3, (q, fitted, measured)
    table = calibrate.fragment("paper.toml", cfg, {"sense": fitted}, 5.0)
    loaded = config.load(PAPER, [f"links.sense.{k}={fitted[k]}" for k in
                                 ("latency", "dropout", "rto", "fast_share", "fast_retransmit")]
                         + ["links.sense.model=reliable"])
    assert loaded["links"]["sense"]["fast_share"] == fitted["fast_share"]
    assert f"fast_share = {fitted['fast_share']!r}" in table


def test_a_single_timeout_cannot_meet_fast_retransmits_and_timeouts_at_once() -> None:
    """Why the fit has fast_share: ages of many fast retransmits and a few timeouts are out
    of reach of every rto alone."""
    cfg = config.load(PAPER, ["network.namespaces=true", "network.loss=0.05"])
    dt = cfg["run"]["dt"]
    measured = calibrate._quantiles(0.05, dt, 1, 0.0005, 0.2, 0.9, 0.002)
    best = min(calibrate._error(calibrate._quantiles(0.05, dt, 1, 0.0005, rto), measured, dt)
               for rto in calibrate.RTO_GRID)
    (fitted,) = calibrate.fit(cfg, _summary(measured)).values()
    assert calibrate._error(fitted["fitted"], measured, dt) < best / 10
