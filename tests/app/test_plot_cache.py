"""Plots drawn on demand (app/plot_cache.py) in a fit directory the worker's writer made: once
per file however many ask at once, again when the file is lost, a clear 404 without the data."""

from __future__ import annotations

import os
import threading
import time

import pytest
from service_helpers import synthetic_run

from app import plot_cache, scratch
from app.errors import NotFound
from optim.fit import FitOptions, fit_runs
from optim.plots import PLOT_DATA_FILE, read_plot_names
from optim.report import write_report

QUICK = FitOptions(particles=10, iterations=8, restarts=1, cross_validate=False, compare=())


@pytest.fixture(scope="module")
def fit_dir(tmp_path_factory):
    """A finished fit's directory as the worker leaves it: reports and plot data, no plots."""
    runs = [synthetic_run(f"BR10{s:03d}", 10000, s, seed=s) for s in (60, 100)]
    out = tmp_path_factory.mktemp("fits") / "f1"
    write_report(fit_runs(runs, QUICK), runs, out, plots=False, plot_data=True)
    assert not (out / "plots").exists()
    return out


@pytest.fixture
def counted(monkeypatch):
    """The real drawing, counted."""
    calls: list[str] = []
    draw = plot_cache._draw

    def counting(fit_dir, file_name):
        calls.append(file_name)
        time.sleep(0.2)  # keep the first draw going while the others arrive
        return draw(fit_dir, file_name)

    monkeypatch.setattr(plot_cache, "_draw", counting)
    return calls


def test_concurrent_requests_for_one_plot_draw_it_once(fit_dir, counted):
    barrier = threading.Barrier(4)
    results: list[plot_cache.Plot] = []

    def ask():
        barrier.wait()
        results.append(plot_cache.plot_file(fit_dir, "fit_BR10060.png"))

    threads = [threading.Thread(target=ask) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert counted == ["fit_BR10060.png"]
    assert len(results) == 4 and len({r.path for r in results}) == 1
    assert sum(r.drawn_s is not None for r in results) == 1  # the others waited, then read it
    assert results[0].path.read_bytes().startswith(b"\x89PNG")
    assert len(plot_cache._LOCKS) == 0  # no lock left behind
    # the scratch file was renamed into place: nothing else in the cache
    assert sorted(p.name for p in (fit_dir / "plots").iterdir()) == ["fit_BR10060.png"]


def test_other_plots_draw_meanwhile_and_each_once(fit_dir, counted):
    names = [f"{n}.{fmt}" for n in read_plot_names(fit_dir / PLOT_DATA_FILE)
             for fmt in ("png", "svg")]
    for p in (fit_dir / "plots").glob("*"):
        p.unlink()
    threads = [threading.Thread(target=plot_cache.plot_file, args=(fit_dir, n))
               for n in names * 2]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert sorted(counted) == sorted(names)
    assert sorted(p.name for p in (fit_dir / "plots").iterdir()) == sorted(names)


def test_a_lost_plot_is_drawn_again_the_same(fit_dir, counted):
    first = plot_cache.plot_file(fit_dir, "coefficients.svg")
    content = first.path.read_bytes()
    assert plot_cache.plot_file(fit_dir, "coefficients.svg").drawn_s is None  # kept
    first.path.unlink()
    again = plot_cache.plot_file(fit_dir, "coefficients.svg")
    assert again.drawn_s is not None and again.path.read_bytes() == content
    assert counted.count("coefficients.svg") <= 2


def test_scratch_files_of_an_interrupted_draw_are_removed(fit_dir):
    plots = fit_dir / "plots"
    plots.mkdir(exist_ok=True)
    # a draw of a process that no longer exists on this host, and one of this process
    dead = plots / "peaks_vs_speed.png.partial-999999999.1@nohost"
    dead_here = plots / f"peaks_vs_speed.png.partial-{scratch.tag().replace('.', '9.', 1)}"
    mine = plots / f"coefficients.png.partial-{scratch.tag()}-other"
    for p in (dead, dead_here, mine):
        p.write_bytes(b"half a plot")
    old = time.time() - 7200
    os.utime(dead, (old, old))
    (plots / "load_transfer_BR10060.png").unlink(missing_ok=True)
    plot_cache.plot_file(fit_dir, "load_transfer_BR10060.png", abandoned_after_s=3600)
    assert not dead.exists() and not dead_here.exists()  # too old; its writer is gone
    assert mine.exists()  # this process is alive and the file is young
    mine.unlink()


def test_without_its_plot_data_a_plot_not_drawn_is_a_clear_not_found(tmp_path, fit_dir):
    bare = tmp_path / "f2"
    bare.mkdir()
    with pytest.raises(NotFound, match="f2's plot fit_BR10060.png .* gone .* fit again"):
        plot_cache.plot_file(bare, "fit_BR10060.png")
    (bare / PLOT_DATA_FILE).write_bytes((fit_dir / PLOT_DATA_FILE).read_bytes()[:100])
    with pytest.raises(NotFound, match="cannot be read"):
        plot_cache.plot_file(bare, "fit_BR10060.png")
    # a plot already drawn is still served
    (bare / "plots").mkdir()
    (bare / "plots" / "fit_BR10060.png").write_bytes(b"\x89PNG drawn before")
    assert plot_cache.plot_file(bare, "fit_BR10060.png").path == bare / "plots" / "fit_BR10060.png"
