"""Review: the metrics recomputed from a log's state channels equal the flight's (also without metadata, also
truncated), and the figures are drawn."""

from __future__ import annotations

import io
import json
import struct
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.image import imread
from mcap.reader import make_reader
from mcap.opcode import Opcode
from mcap.writer import IndexType, Writer

from offboard import cli, console
from offboard.log import reader
from offboard.log.reader import FlightData, recover
from offboard.log.schema import LogSample
from offboard.log.writer import FlightLog
from offboard.metrics import FlightSamples, LinkSamples, compute_metrics, relative_difference
from offboard.review import (build_figures, equilibrium_of, flight_range, load, metrics_of, power_text, review,
                             review_overlay)
from tests.flight_data import MISSION_TABLE, circle_jet, flight

FIGURES = ("path_3d.png", "error.png", "inputs.png", "tension.png", "estimates.png", "summary.png")


def write(path: Path, samples: list[LogSample], table: dict = MISSION_TABLE) -> dict:
    """Write a log as a flight does and return the metrics computed at write time."""
    with FlightLog.open(path, table, desired_path_m=circle_jet(np.linspace(0.0, 12.0, 100))[0]) as log:
        log.event(None, "info", "armed")
        for sample in samples:
            log.record(sample)
        metrics = log.metrics()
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
    assert data.truncated_at_s == samples[kept - 1].t


@pytest.mark.slow
def test_reviewing_a_truncated_log_says_where_it_ends(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """The console summary of a cut-off log, and of its recovered copy, says "truncated at t = ..."; a whole
    log's does not."""
    path = fly_log[0]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    end = load(cut).t[-1]
    assert cli.main(["review", str(path)]) == 0
    assert "truncated" not in capsys.readouterr().out
    assert cli.main(["review", str(cut)]) == 0
    assert f"truncated at t = {end:.3f} s" in capsys.readouterr().out
    found = recover(cut, tmp_path / "fixed.mcap")
    assert not found.complete and load(tmp_path / "fixed.mcap").truncated_at_s == end
    assert cli.main(["review", str(cut), "--recover", str(tmp_path / "again.mcap")]) == 0
    assert f"truncated at t = {end:.3f} s" in capsys.readouterr().out
    figures = built(cut)
    try:
        assert all(f"(truncated at t = {end:.3f} s)" in fig.get_suptitle() for fig in figures.values())
    finally:
        for fig in figures.values():
            plt.close(fig)


@pytest.mark.slow
def test_figures_are_written(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path) -> None:
    review(fly_log[0], plots_dir=tmp_path)
    for name in FIGURES:
        image = imread(tmp_path / name)
        assert image.shape[0] > 300 and image.shape[1] > 500, name
        assert image[..., :3].std() > 0.05, name  # not blank


def test_a_decimated_load_is_the_whole_one_on_a_grid(fly_log: tuple[Path, list[LogSample], dict],
                                                    tmp_path: Path) -> None:
    """load(points=N) keeps the records on a grid of N steps of the mission's duration, each one as a whole load
    reads it, and the events; it refuses to give metrics; the summary figure draws from it with
    the flight's metrics."""
    path, _, at_flight = fly_log
    whole, grid = load(path), load(path, points=200)
    step = MISSION_TABLE["sim"]["duration_s"] / 200
    assert grid.decimated and not whole.decimated
    assert np.all(np.diff(grid.t) >= step - 1e-3) and np.all(np.diff(grid.t) <= step + 5e-3)
    index = np.searchsorted(whole.t, grid.t)
    assert np.array_equal(whole.t[index], grid.t)
    for name in ("z", "jet", "u", "xi", "tension_true", "tension_predicted", "slack"):
        np.testing.assert_array_equal(getattr(whole, name)[index], getattr(grid, name))
    assert grid.failsafe == whole.failsafe and grid.complete == whole.complete
    with pytest.raises(ValueError, match="decimated"):
        metrics_of(grid)
    copy = tmp_path / path.name
    copy.write_bytes(path.read_bytes())
    figure = cli.summary_figure(copy, at_flight)
    assert figure == copy.with_suffix(".png")
    image = imread(figure)
    assert image.shape[:2] == (1050, 1800) and image[..., :3].std() > 0.05  # 18 x 10.5 in at 100 dpi


def top_level_records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each record outside the chunks of an MCAP file."""
    at, found = 8, []
    while at + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, at)
        found.append((opcode, at, at + 9 + length))
        at += 9 + length
    return found


def walked(path: Path, points: int | None, monkeypatch: pytest.MonkeyPatch) -> FlightData:
    """load() with every chunk walked record by record (its message indexes not used)."""
    with monkeypatch.context() as patch:
        patch.setattr(reader, "_chunk", lambda records, index, keep, known: reader._inner(records, keep, known))
        return load(path, points=points)


def assert_same_load(a: FlightData, b: FlightData) -> None:
    for name in ("t", "z", "jet", "u", "xi", "d_true", "D_true", "tension_true", "tension_predicted", "slack"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert (a.failsafe, a.complete, a.mission, a.columns.t) == (b.failsafe, b.complete, b.mission, b.columns.t)


@pytest.mark.parametrize("points", [None, 200])
def test_a_read_through_the_message_indexes_is_the_walk(fly_log: tuple[Path, list[LogSample], dict],
                                                          tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                          points: int | None) -> None:
    """load() reads a chunk through its message indexes (all but the first chunk, whose channels it learns): the
    same records as walking every chunk, on the flight's log and on a copy by mcap's Writer without message
    indexes; an index entry that points at the wrong place sends its chunk back to the walk."""
    path = fly_log[0]
    calls = []
    chunk = reader._chunk
    monkeypatch.setattr(reader, "_chunk", lambda *args: calls.append(args[1]) or chunk(*args))
    assert_same_load(load(path, points=points), walked(path, points, monkeypatch))
    assert len(calls) > 10 and all(calls)  # every chunk came with its message indexes
    copy = tmp_path / "no_message_index.mcap"
    with open(path, "rb") as stream, open(copy, "wb") as out:
        summary = make_reader(stream).get_summary()
        assert summary is not None
        writer = Writer(out, chunk_size=4096, index_types=IndexType.CHUNK | IndexType.METADATA)
        writer.start()
        schemas = {sid: writer.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        channels = {cid: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id])
                    for cid, c in summary.channels.items()}
        stream.seek(0)
        for _, meta in zip(range(1), make_reader(stream).iter_metadata()):  # the mission first, as a flight's
            writer.add_metadata(meta.name, meta.metadata)
        stream.seek(0)
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    assert Opcode.MESSAGE_INDEX not in {opcode for opcode, _, _ in top_level_records(copy.read_bytes())}
    assert_same_load(load(copy, points=points), load(path, points=points))
    data = bytearray(path.read_bytes())
    index_at = [start for opcode, start, _ in top_level_records(bytes(data)) if opcode == Opcode.MESSAGE_INDEX]
    for start in index_at[3:len(index_at) // 2:7]:  # the first pair's offset: one byte on
        struct.pack_into("<Q", data, start + 9 + 6 + 8, struct.unpack_from("<Q", data, start + 9 + 6 + 8)[0] + 1)
    damaged = tmp_path / "damaged_index.mcap"
    damaged.write_bytes(bytes(data))
    assert_same_load(load(damaged, points=points), load(path, points=points))


def test_a_log_cut_inside_a_chunks_message_indexes_keeps_the_chunk(fly_log: tuple[Path, list[LogSample], dict],
                                                                   tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A crash while a chunk's message indexes were being written leaves the chunk whole: it is read."""
    path = fly_log[0]
    data = path.read_bytes()
    records = top_level_records(data)
    chunks = [k for k, (opcode, _, _) in enumerate(records) if opcode == Opcode.CHUNK]
    k = chunks[len(chunks) // 2]
    assert records[k + 1][0] == records[k + 2][0] == Opcode.MESSAGE_INDEX
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: records[k + 2][1] + 5])  # inside the chunk's second message index
    before = tmp_path / "before.mcap"
    before.write_bytes(data[: records[k][1] + 3])  # inside the chunk itself
    for points in (None, 200):
        assert_same_load(load(cut, points=points), walked(cut, points, monkeypatch))
        assert len(load(cut, points=points).columns.t) > len(load(before, points=points).columns.t)


def test_the_figures_texts_are_plain(fly_log: tuple[Path, list[LogSample], dict], tmp_path: Path,
                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """No text of the figures goes through mathtext (its parser's first use is a third of a second of the summary
    that `fly` draws): the log axis' tick labels and the symbols are plain Unicode."""
    import matplotlib.mathtext

    def refuse(self: object, s: str, *args: object, **kwargs: object) -> None:
        raise AssertionError(f"mathtext parse of {s!r}")

    monkeypatch.setattr(matplotlib.mathtext.MathTextParser, "parse", refuse)
    path, _, at_flight = fly_log
    copy = tmp_path / path.name
    copy.write_bytes(path.read_bytes())
    assert cli.summary_figure(copy, at_flight) == copy.with_suffix(".png")
    review(path, plots_dir=tmp_path / "plots")
    review_overlay([path, path], tmp_path / "overlay")
    assert all((tmp_path / "plots" / name).stat().st_size > 10_000 for name in FIGURES)


def test_log_axis_tick_labels() -> None:
    assert [power_text(x) for x in (1e-3, 2e-3, 0.1, 0.5, 1.0, 3.0, 10.0, 50.0, 100.0, 3e4)] == [
        "10⁻³", "2×10⁻³", "10⁻¹", "5×10⁻¹", "1", "3", "10", "50", "10²", "3×10⁴"]


def test_summary_labels_name_the_symbols(fly_figures: dict) -> None:
    """The summary's panels say what they draw, in the paper's symbols (plain text)."""
    axes = fly_figures["summary"].axes
    assert [ax.get_title() for ax in axes[3:]] == ["Cable tension", "estimate d̂_T", "estimate D̂_T", "estimate d̂_τ",
                                                   "estimate D̂_τ"]
    assert legend_texts(axes[1])[:2] == ["load ‖p − p*‖ (m)", "state ‖z − z*₊‖ (SI)"]
    assert "u*₊ of (7b)" in legend_texts(axes[2])
    assert [t.get_text() for t in axes[1].get_yticklabels() if t.get_text()]  # the log axis is labelled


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


def built(path: Path) -> dict:
    return build_figures(load(path))


@pytest.fixture(scope="module")
def fly_figures(fly_log: tuple[Path, list[LogSample], dict]):
    """The review figures of the 24-s flight, open (closed after the module)."""
    figures = built(fly_log[0])
    yield figures
    for fig in figures.values():
        plt.close(fig)


@pytest.fixture(scope="module")
def short_flight(tmp_path_factory: pytest.TempPathFactory):
    """A 5-s flight that starts exactly on its trajectory (error 0 at t = 0): its samples and figures."""
    samples = flight(5.0, rng=np.random.default_rng(7), link=False, t_start=0.0)
    first = samples[0]
    z = first.z.copy()
    z[0:3] = first.p_star[0]
    samples[0] = LogSample(t=first.t, z=z, p_star=first.p_star, u_enu=first.u_enu, xi=first.xi)
    path = tmp_path_factory.mktemp("short") / "short.mcap"
    write(path, samples)
    figures = built(path)
    yield samples, figures
    for fig in figures.values():
        plt.close(fig)


def y_tick_labels_shown(ax) -> bool:
    return ax.yaxis.get_tick_params()["labelleft"] and all(t.label1.get_visible() for t in ax.yaxis.get_major_ticks())


def test_every_estimate_panel_shows_its_own_y_scale(fly_figures: dict) -> None:
    """estimates.png: four panels with their own y ranges, none shared, each with its tick labels; the time axis
    is shared, labelled once below."""
    axes = fly_figures["estimates"].axes
    assert len(axes) == 4
    assert all(y_tick_labels_shown(ax) for ax in axes)
    assert not any(a.get_shared_y_axes().joined(a, b) for a in axes for b in axes if a is not b)
    assert len({ax.get_ylim() for ax in axes}) > 1  # not one range: each panel reads against its own labels
    assert [ax.get_xlabel() for ax in axes] == ["", "", "time t (s)", "time t (s)"]
    assert all(a.get_shared_x_axes().joined(a, b) for a in axes for b in axes)
    for name in ("inputs", "summary"):  # the other panels with their own scales keep their labels too
        assert all(y_tick_labels_shown(ax) for ax in fly_figures[name].axes if ax.name == "rectilinear"), name


def test_flight_range_skips_the_start_on_the_trajectory() -> None:
    error = np.array([1e-16, 1e-5, 1e-3, 0.1, 0.05, 0.02, 0.03])
    assert flight_range(error) == (0.02, 0.1)
    assert flight_range(np.array([2.0, 1.0, 1e-4])) == (1e-4, 2.0)  # converging: every decade of it
    assert flight_range(np.zeros(3)) is None


def test_the_error_axis_covers_the_flight_not_its_start(short_flight) -> None:
    """A flight that starts exactly on its trajectory: the log axis spans the flight's errors, from at most half
    the smallest once under way to at least twice the largest, not down to the start's 1e-12."""
    samples, figures = short_flight
    error = np.array([np.linalg.norm(s.z[0:3] - s.p_star[0]) for s in samples])
    assert error[0] == 0.0
    for ax in (figures["error"].axes[0], figures["summary"].axes[1]):
        low, high = ax.get_ylim()
        assert ax.get_yscale() == "log" and ax.get_title() == "Tracking error"
        assert 1e-6 < low <= error[1:].min() / 2 and high >= 2 * error.max()


def legend_texts(ax) -> list[str]:
    return [text.get_text() for text in ax.get_legend().get_texts()]


def test_the_rms_label_says_what_it_averaged(fly_log: tuple[Path, list[LogSample], dict], fly_figures: dict,
                                             short_flight) -> None:
    """RMS over the last 20 s, or over the whole of a shorter flight: the error plot and the console say which."""
    samples, figures = short_flight
    rms = compute_metrics(independent_samples(samples), wall_s=1.0)["rms_error_last_m"]
    assert f"RMS, last 5 s of 5 s: {rms:.3g} m" in legend_texts(figures["error"].axes[0])
    long_rms = fly_log[2]["rms_error_last_m"]
    assert f"RMS, last 20 s of 24 s: {long_rms:.3g} m" in legend_texts(fly_figures["error"].axes[0])
    out = io.StringIO()
    console.summary(fly_log[2], stream=out)
    assert "RMS, last 20 s of 24 s" in out.getvalue()
    out = io.StringIO()
    console.summary({"duration_s": 5.0, "rms_error_last_m": rms}, stream=out)
    assert "RMS, last 5 s of 5 s" in out.getvalue()
