"""The compiled-function cache: stored graphs load back as the Functions they were (bit for bit), a damaged or
unwritable cache falls back to building, and a stored Function's library is found again without its C."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from offboard.kernel import compiled

BUILDS: list[tuple[int, ...]] = []


def _polynomial(degree: int) -> ca.Function:
    """A small Function whose graph depends on its argument; each build is counted."""
    BUILDS.append((degree,))
    x, c = ca.SX.sym("x", 3), ca.SX.sym("c", 2)
    y = ca.vertcat(*(c[0] * x[i] ** degree + ca.sin(c[1] * x[i]) for i in range(3)))
    return ca.Function(f"poly_{degree}", [x, c], [y, ca.norm_2(y)], compiled.GRAPH_OPTIONS)


@pytest.fixture()
def cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))
    BUILDS.clear()
    return tmp_path


def outputs(function: ca.Function, x: np.ndarray, c: np.ndarray) -> list[np.ndarray]:
    return [np.asarray(o).ravel() for o in function(x, c)]


def test_a_stored_graph_loads_back_as_the_one_built(cache: Path, rng: np.random.Generator) -> None:
    poly = compiled.stored(_polynomial)
    built = poly(3)
    loaded = poly(3)
    assert BUILDS == [(3,)] and len(list(cache.glob("_polynomial_*.casadi"))) == 1
    assert loaded.n_instructions() == built.n_instructions()
    for _ in range(20):
        x, c = rng.normal(size=3), rng.normal(size=2)
        for a, b in zip(outputs(built, x, c), outputs(loaded, x, c)):
            np.testing.assert_array_equal(a, b)
    poly(4)  # other arguments: another graph, another file
    assert BUILDS == [(3,), (4,)] and len(list(cache.glob("_polynomial_*.casadi"))) == 2


def test_a_source_edit_builds_afresh(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    poly = compiled.stored(_polynomial)
    poly(2)
    monkeypatch.setattr(compiled, "source_key", lambda: "an-edited-source")
    poly(2)
    assert BUILDS == [(2,), (2,)] and len(list(cache.glob("_polynomial_*.casadi"))) == 2


def test_a_damaged_file_is_built_again_and_replaced(cache: Path) -> None:
    poly = compiled.stored(_polynomial)
    poly(5)
    (saved,) = cache.glob("_polynomial_*.casadi")
    saved.write_bytes(saved.read_bytes()[:100])  # cut short, as a full disk leaves it
    assert poly(5).name() == "poly_5" and BUILDS == [(5,), (5,)]
    assert poly(5).name() == "poly_5" and BUILDS == [(5,), (5,)]  # the replaced file loads


def test_an_unwritable_cache_still_gives_the_function(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("a file where the cache directory should be")
    monkeypatch.setenv(compiled.CACHE_ENV, str(blocker))
    BUILDS.clear()
    poly = compiled.stored(_polynomial)
    assert poly(6).name() == "poly_6" and poly(6).name() == "poly_6" and BUILDS == [(6,), (6,)]
    assert blocker.read_text() == "a file where the cache directory should be"


def test_a_stored_functions_library_is_found_again_without_its_c(cache: Path, monkeypatch: pytest.MonkeyPatch,
                                                                 rng: np.random.Generator) -> None:
    if compiled.compiler() is None:
        pytest.skip("no C compiler here")
    function = compiled.stored(_polynomial)(7)
    fast, is_compiled = compiled.compile_function(function, cache)
    assert is_compiled
    (alias,) = [p for p in cache.glob("poly_7_*.so") if p.is_symlink()]
    assert alias.resolve().parent == cache.resolve() and alias.resolve().exists()

    def no_codegen(*args: object, **kwargs: object) -> None:
        raise AssertionError("the C was generated again")

    monkeypatch.setattr(compiled.ca, "CodeGenerator", no_codegen)
    assert compiled.build_library(function, cache, compiled._STORED_TAGS[id(function)][1]) == alias
    x, c = rng.normal(size=3), rng.normal(size=2)
    for a, b in zip(outputs(fast, x, c), outputs(function, x, c)):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-14)
