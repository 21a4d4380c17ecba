"""fmdepth_jax.runtime.compiler: jax.jit with the library's XLA options, and the ways to turn them off."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fmdepth_jax.runtime import compiler


def _dot_and_reduce(a, b):
    return jnp.sum(jnp.tanh(a @ b), axis=-1)


ARGS = (
    jnp.linspace(-1, 1, 256 * 128).reshape(256, 128),
    jnp.linspace(1, -1, 128 * 64).reshape(128, 64),
)


def _uses_ynn(jitted) -> bool:
    return "__ynn_fusion" in jitted.lower(*ARGS).compile().as_text()


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="YNNPACK is XLA:CPU's")
def test_library_jit_compiles_without_ynnpack():
    if not _uses_ynn(jax.jit(_dot_and_reduce)):
        pytest.skip("this jaxlib does not use YNNPACK fusions by default")
    assert not _uses_ynn(compiler.jit(_dot_and_reduce))
    with compiler.xla_defaults():
        assert _uses_ynn(compiler.jit(_dot_and_reduce))
    assert not _uses_ynn(compiler.jit(_dot_and_reduce))  # switch restored


def test_same_values_as_jax_jit():
    np.testing.assert_allclose(
        compiler.jit(_dot_and_reduce)(*ARGS), jax.jit(_dot_and_reduce)(*ARGS), rtol=1e-5, atol=1e-5
    )


def test_options_switches(monkeypatch):
    monkeypatch.delenv(compiler.ENV_DEFAULTS, raising=False)
    assert compiler.options() == compiler.OPTIONS
    with compiler.xla_defaults():
        assert compiler.options() == {}
    monkeypatch.setenv(compiler.ENV_DEFAULTS, "1")
    assert compiler.options() == {}
    monkeypatch.setenv(compiler.ENV_DEFAULTS, "0")
    assert compiler.options() == compiler.OPTIONS


def test_decorator_forms():
    @functools.partial(compiler.jit, static_argnames="power")
    def f(x, power):
        return x**power

    @compiler.jit
    def g(x):
        return x + 1

    assert float(f(jnp.float32(3.0), power=2)) == 9.0
    assert float(g(jnp.float32(1.0))) == 2.0


@pytest.mark.skipif(jax.default_backend() != "cpu", reason="YNNPACK is XLA:CPU's")
def test_explicit_options_are_merged_with_the_library_options_and_win(tmp_path):
    # Another option is added to the library's: XLA dumps the program, and YNNPACK stays off.
    merged = compiler.jit(_dot_and_reduce, compiler_options={"xla_dump_to": str(tmp_path)})
    assert not _uses_ynn(merged)
    assert any(tmp_path.iterdir()), "the explicit xla_dump_to option was not passed to XLA"
    # The same option as the library's: the caller's value wins (YNNPACK's dot fusions back on).
    override = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}
    assert _uses_ynn(compiler.jit(_dot_and_reduce, compiler_options=override))
