"""Review: the metrics recomputed from a log's state channels equal the flight's (also without metadata, also
truncated), and the figures are drawn."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread
from mcap.reader import make_reader
from mcap.writer import Writer

from offboard.log.schema import LogSample
from offboard.log.writer import FlightLog
from offboard.metrics import FlightSamples, LinkSamples, compute_metrics, relative_difference
from offboard.review import equilibrium_of, load, review, review_overlay
from tests.flight_data import MISSION_TABLE, circle_jet, flight

FIGURES = ("path_3d.png", "error.png", "inputs.png", "tension.png", "estimates.png", "summary.png")


def write(path: Path, samples: list[LogSample], table: dict = MISSION_TABLE) -> dict:
    """Write a log as a flight does and return the metrics computed at write time."""
    with FlightLog.open(path, table, desired_path_m=circle_jet(np.linspace(0.0, 12.0, 100))[0]) as log:
        log.event(None, "info", "armed")
        for sample in samples:
            log.record(sample)
        metrics = compute_metrics(log.flight_samples(), wall_s=log.wall_s)
        log.write_metrics(metrics)
    return metrics


def independent_samples(samples: list[LogSample]) -> FlightSamples:
    """The metrics' samples built straight from the in-memory samples, not through the log."""
    link = None
    if samples[0].link is not None:
        link = LinkSamples(np.array([s.link.setpoints_sent for s in samples], dtype=float),
                           np.array([s.link.telemetry_gaps for s in samples], dtype=float),
                           np.array([np.nan if s.link.loop_period_s is None else s.link.loop_period_s
                                     for s in samples]),
                           tuple(s.link.failsafe for s in samples))
    known = samples[0].tension_true is not None
    return FlightSamples(
        t_s=np.array([s.t for s in samples]), load_position_m=np.array([s.z[0:3] for s in samples]),
        desired_position_m=np.array([s.p_star[0] for s in samples]), estimates_final=samples[-1].xi,
        tension_n=np.array([s.tension_true for s in samples]) if known else None,
        d_true=samples[-1].d_true, D_true=samples[-1].D_true, link=link)


def strip_metadata(src: Path, dst: Path) -> None:
    """Copy a log without any metadata record (no mission, no versions, no stored metrics)."""
    with open(src, "rb") as stream, open(dst, "wb") as out:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        writer = Writer(out)
        writer.start()
        schema_ids = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channel_ids = {cid: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for cid, c in summary.channels.items()}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            writer.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()


@pytest.fixture(scope="module")
def fly_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[LogSample], dict]:
    path = tmp_path_factory.mktemp("review") / "fly.mcap"
    samples = flight(24.0, rng=np.random.default_rng(5), failsafe_at=23.5)
    return path, samples, write(path, samples)


def test_review_equals_the_flights_metrics(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path) -> None:
    path, samples, at_flight = fly_log
    out = tmp_path / "m.json"
    again = review(path, metrics_out=out)
    assert relative_difference(again, at_flight) <= 1e-9
    assert again == at_flight  # in fact bit for bit: the log's JSON floats round-trip exactly
    assert json.loads(out.read_text()) == at_flight
    with open(path, "rb") as stream:
        stored = {m.name: m.metadata for m in make_reader(stream).iter_metadata()}
    assert json.loads(stored["metrics"]["json"]) == at_flight
    assert at_flight["failsafe"] == "link lost" and at_flight["telemetry_gaps"] == 1
    assert at_flight["slack_s"] == pytest.approx(0.2, abs=1e-9) and at_flight["min_tension_n"] == -0.05
    # and the same numbers come from the samples themselves, without the log
    direct = compute_metrics(independent_samples(samples), wall_s=again["wall_s"])
    assert relative_difference(direct, again) <= 1e-9


@pytest.mark.slow
def test_review_without_metadata(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path) -> None:
    path, _, at_flight = fly_log
    bare = tmp_path / "bare.mcap"
    strip_metadata(path, bare)
    with open(bare, "rb") as stream:
        assert list(make_reader(stream).iter_metadata()) == []
    assert relative_difference(review(bare, plots_dir=tmp_path / "plots"), at_flight) <= 1e-9
    assert isinstance(equilibrium_of(load(bare)), str)  # u_{*+} needs the mission: u is drawn alone
    assert all((tmp_path / "plots" / name).stat().st_size > 10_000 for name in FIGURES)


def test_review_of_a_flight_without_truth_or_link(tmp_path: Path) -> None:
    plain = [LogSample(t=s.t, z=s.z, p_star=s.p_star, u_enu=s.u_enu, xi=s.xi)
             for s in flight(5.0, rng=np.random.default_rng(6), link=False)]
    at_flight = write(tmp_path / "plain.mcap", plain)
    again = review(tmp_path / "plain.mcap")
    assert again == at_flight
    assert again["min_tension_n"] is None and again["slack_s"] is None and again["d_true"] is None
    assert "setpoints_sent" not in again
    assert relative_difference(compute_metrics(independent_samples(plain), wall_s=again["wall_s"]), again) <= 1e-9


def test_review_of_a_truncated_log(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path) -> None:
    path, samples, _ = fly_log
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])  # mid-file: the footer, the index and a chunk are gone
    data = load(cut)
    assert not data.complete
    kept = len(data.t)
    assert 0 < kept < len(samples) and list(data.t) == [s.t for s in samples[:kept]]
    again = review(cut)
    direct = compute_metrics(independent_samples(samples[:kept]), wall_s=again["wall_s"])
    assert relative_difference(direct, again) <= 1e-9


@pytest.mark.slow
def test_figures_are_written(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path) -> None:
    review(fly_log[0], plots_dir=tmp_path)
    for name in FIGURES:
        image = imread(tmp_path / name)
        assert image.shape[0] > 300 and image.shape[1] > 500, name
        assert image[..., :3].std() > 0.05, name  # not blank


def test_equilibrium_from_the_logged_jet_matches_the_mission_trajectory(
        fly_log: tuple[Path, list[LogSample], dict]) -> None:
    from offboard.control import flatness
    from offboard.kernel import mission
    from offboard.kernel import trajectory
    from offboard.kernel.model import Params

    data = load(fly_log[0])
    z_star, u_star = equilibrium_of(data)  # type: ignore[misc]
    cfg = mission.from_table(MISSION_TABLE)
    params = Params(cfg.vehicle.mass_kg, cfg.load.mass_kg, cfg.load.cable_length_m)
    z_ref, u_ref = flatness.equilibrium(trajectory.from_mission(cfg.trajectory), params, cfg.wind.load_force_n,
                                        cfg.wind.vehicle_force_n, data.t)
    np.testing.assert_allclose(u_star, u_ref, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(z_star, z_ref, rtol=1e-9, atol=1e-9)


def test_overlay(tmp_path: Path) -> None:
    paths = []
    for seed in range(3):
        paths.append(tmp_path / f"sweep{seed}.mcap")
        write(paths[-1], flight(4.0 + 2 * seed, rng=np.random.default_rng(seed), link=False))
    written = review_overlay(paths, tmp_path / "overlay")
    assert [p.name for p in written] == ["overlay_error.png", "overlay_estimates.png"]
    assert all(imread(p).shape[1] > 500 for p in written)
