"""The networks' 2-D convolution: ``lax.conv_general_dilated`` with faster CPU paths.

``conv_general_dilated`` is a drop-in for the function of the same name that ``flax.linen.Conv``
calls (its ``conv_general_dilated`` attribute); it computes the same convolution, differently:
- 1x1 kernels are a matrix product (``dot_general`` over channels after the stride's subsampling).
  With the library's compiler options (``fmdepth_jax.runtime.compiler``: YNNPACK off), XLA:CPU's 1x1
  convolution is as fast as the matmul forward and for the input gradient but not for the kernel
  gradient (a 6x48x160x256->64 layer, ms forward / input / kernel gradient: 9.9 / 28.4 / 63.3 as a
  convolution, 11.0 / 27.6 / 28.6 as a matmul; with YNNPACK the convolution took 55 / 51 / 226),
  and half of a ResNet-50's FLOPs are 1x1. The matmul and both its gradients carry the batching
  rule below (``channel_matmul``): per-sample kernels give separate matmuls on CPU, where XLA's
  batched matmul was up to 1.7x slower (4 samples, 32x96x64->64, forward and gradients: 15.3 ms
  batched, 7.5 ms with the rule).
- 3x3 stride-1 kernels over large maps on CPU are Winograd's F(4x4, 3x3) (``models.ops.winograd``:
  36 products per 16 outputs and channel pair instead of 144, for the forward and both gradients),
  where it measured faster (``winograd_block``); ``direct_3x3()`` turns it off.
- Other kernels are XLA's forward, input-gradient and kernel-gradient convolutions behind a
  ``custom_vjp``, so that each of the three carries the batching rule below. (An im2col matmul
  for the kernel gradient was tried and removed: it only beat XLA's kernel gradient while XLA:CPU
  ran convolutions through YNNPACK, which ``fmdepth_jax.runtime.compiler`` now turns off; without it XLA's
  kernel gradient was 1.4-2.9x faster than the im2col matmul at the decoder's and encoder's 3x3
  shapes.)
- Per-sample kernels (``jax.vmap`` over parameters, as online refinement does: each test sample
  has its own copy of the networks) turn XLA's batching of a convolution into a grouped
  convolution, which XLA:CPU runs several times slower than the separate convolutions. A
  ``custom_vmap`` rule on the three convolutions (forward, input gradient, kernel gradient) runs
  them as separate per-sample convolutions on CPU (unrolled, since convolutions inside compiled
  loops are slow there too) and keeps XLA's batching on other platforms (``lax.platform_dependent``,
  decided when the computation is lowered). A batch of inputs with one shared kernel is folded into
  the convolution's own batch.
Arguments outside what the networks use (dilation, groups, layouts other than NHWC/HWIO) go to
``lax.conv_general_dilated`` unchanged.

Autodiff: reverse mode (``jax.grad``, ``jax.vjp``) of first order, under ``jit``, ``vmap`` and
``scan``. Both paths are ``custom_vjp`` functions, so forward mode (``jax.jvp``,
``jax.jacfwd``) and second derivatives through the networks are not available on these paths;
for those, trace inside ``with conv.xla_convolutions():``, which makes every call trace plain
``lax.conv_general_dilated`` (a trace-time switch: a function jitted before keeps the
implementation it was traced with). Benchmarks use it for the baseline.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax import lax

from fmdepth_jax.models.ops import winograd

_LAYOUT = ("NHWC", "HWIO", "NHWC")

_use_fast_paths = True
_use_fast_convolutions = True
_use_winograd = True

# Winograd F(4x4, 3x3) where a 3x3 stride-1 convolution has at least this many outputs per channel
# (N*H*W) and both channel counts reach WINOGRAD_MIN_CHANNELS. Forward + both gradients, ms, direct
# against F(4x4) (docs/performance.md): [2,48,160,256->256] 386 / 177, [2,24,80,128->128] 31 / 14,
# [2,24,80,256->256] 102 / 83; below: [2,12,40,256->256] 28 / 47, [2,6,20,512->512] 30 / 139 (the
# kernel's transform and small products outweigh the saving).
WINOGRAD_MIN_OUTPUTS = 3840
WINOGRAD_MIN_CHANNELS = 16


def fast_paths_enabled() -> bool:
    """False inside ``xla_convolutions()`` (read at trace time, also by ``models.ops.pooling`` and
    ``models.ops.norm``)."""
    return _use_fast_paths


@contextlib.contextmanager
def xla_convolutions():
    """Within the block, the networks trace plain XLA ops: ``conv_general_dilated`` traces
    ``lax.conv_general_dilated`` itself, ``models.ops.pooling.max_pool`` traces ``reduce_window``
    and ``models.ops.norm.BatchNorm`` flax's reductions without its custom gradient."""
    global _use_fast_paths
    previous, _use_fast_paths = _use_fast_paths, False
    try:
        yield
    finally:
        _use_fast_paths = previous


@contextlib.contextmanager
def plain_convolutions():
    """Within the block, ``conv_general_dilated`` traces ``lax.conv_general_dilated`` itself (no
    ``custom_vjp`` or ``custom_vmap``), and the decoders' convolutions of upsampled maps and the
    nearest upsampling trace their literal forms (``fast_convolutions_enabled``), while pooling and
    normalisation keep their paths: a form that an exporter knowing lax's operations but not those
    wrappers can convert (the ONNX export)."""
    global _use_fast_convolutions
    previous, _use_fast_convolutions = _use_fast_convolutions, False
    try:
        yield
    finally:
        _use_fast_convolutions = previous


@contextlib.contextmanager
def direct_3x3():
    """Within the block, 3x3 convolutions trace XLA's convolution instead of Winograd's
    (``winograd_block`` gives None): the baseline of that choice's benchmarks and tests."""
    global _use_winograd
    previous, _use_winograd = _use_winograd, False
    try:
        yield
    finally:
        _use_winograd = previous


def winograd_block(x_shape, w_shape, strides, pads) -> int | None:
    """The Winograd block size m for a convolution of an NHWC input of ``x_shape`` with an HWIO
    kernel of ``w_shape``, or None for XLA's convolution: 3x3 stride-1 kernels with at least
    ``WINOGRAD_MIN_OUTPUTS`` outputs per channel and ``WINOGRAD_MIN_CHANNELS`` channels in and out,
    traced for a CPU (elsewhere the libraries choose their own algorithms)."""
    if not (_use_winograd and tuple(w_shape[:2]) == (3, 3) and tuple(strides) == (1, 1)):
        return None
    if not all(isinstance(d, int) for d in x_shape):  # symbolic (jax.export): no size to judge
        return None
    out_h = x_shape[1] + sum(pads[0]) - 2
    out_w = x_shape[2] + sum(pads[1]) - 2
    if min(out_h, out_w) < 1 or x_shape[0] * out_h * out_w < WINOGRAD_MIN_OUTPUTS:
        return None
    if min(w_shape[2], w_shape[3]) < WINOGRAD_MIN_CHANNELS or jax.default_backend() != "cpu":
        return None
    return 4


def fast_convolutions_enabled() -> bool:
    """False inside ``xla_convolutions()`` or ``plain_convolutions()`` (read at trace time, also by
    ``models.ops.upsample`` and ``models.resnet.ConvOverUpsampled``)."""
    return _use_fast_paths and _use_fast_convolutions


def _pads(
    padding, window: Sequence[int], x_hw: Sequence[int], strides: Sequence[int]
) -> tuple[tuple[int, int], ...]:
    if isinstance(padding, str):
        return tuple(lax.padtype_to_pads(tuple(x_hw), tuple(window), tuple(strides), padding))
    return tuple((int(lo), int(hi)) for lo, hi in padding)


def _is_plain_nhwc(x, w, dimension_numbers) -> bool:
    expected = lax.conv_dimension_numbers(x.shape, w.shape, _LAYOUT)
    if dimension_numbers is None:
        return False
    given = (
        dimension_numbers
        if isinstance(dimension_numbers, lax.ConvDimensionNumbers)
        else lax.conv_dimension_numbers(x.shape, w.shape, dimension_numbers)
    )
    return tuple(given) == tuple(expected)


def conv_general_dilated(
    lhs,
    rhs,
    window_strides,
    padding,
    lhs_dilation=None,
    rhs_dilation=None,
    dimension_numbers=None,
    feature_group_count: int = 1,
    batch_group_count: int = 1,
    precision=None,
    preferred_element_type=None,
):
    """``lax.conv_general_dilated`` (same arguments and result), faster on CPU (module docstring).

    The fast paths take NHWC inputs [N,H,W,Cin] and HWIO kernels [kh,kw,Cin,Cout] without
    dilation or groups and return [N,Ho,Wo,Cout]; anything else is passed to lax unchanged.
    """
    plain = (
        fast_convolutions_enabled()
        and lhs.ndim == 4
        and _is_plain_nhwc(lhs, rhs, dimension_numbers)
        and all(d == 1 for d in (lhs_dilation or (1, 1)))
        and all(d == 1 for d in (rhs_dilation or (1, 1)))
        and feature_group_count == 1
        and batch_group_count == 1
        and preferred_element_type is None
    )
    if not plain:
        return lax.conv_general_dilated(
            lhs,
            rhs,
            window_strides,
            padding,
            lhs_dilation=lhs_dilation,
            rhs_dilation=rhs_dilation,
            dimension_numbers=dimension_numbers,
            feature_group_count=feature_group_count,
            batch_group_count=batch_group_count,
            precision=precision,
            preferred_element_type=preferred_element_type,
        )
    strides = tuple(int(s) for s in window_strides)
    pads = _pads(padding, rhs.shape[:2], lhs.shape[1:3], strides)
    if rhs.shape[:2] == (1, 1):
        return pointwise_conv(lhs, rhs, strides, pads, precision)
    return spatial_conv(lhs, rhs, strides, pads, precision)


def pointwise_conv(x, w, strides: tuple[int, int], pads, precision=None):
    """1x1 convolution as a matmul: x [N,H,W,Cin], w [1,1,Cin,Cout] -> [N,Ho,Wo,Cout]."""
    if any(p != (0, 0) for p in pads):
        x = jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))
    if strides != (1, 1):
        x = x[:, :: strides[0], :: strides[1]]
    return channel_matmul(x, w[0, 0], precision)


def channel_matmul(x, w2, precision=None):
    """x [N,H,W,Cin] @ w2 [Cin,Cout] over channels -> [N,H,W,Cout], with the per-sample-kernel
    batching rule on the product and on both of its gradients (vmapped over kernels: separate
    matmuls on CPU, where XLA's batched matmul was up to 1.7x slower without YNNPACK)."""
    return _per_sample_bilinear(x, w2, ("matmul", None, None, precision))


# ------------------------------------------------------------------------------------------------
# The matmul and kh x kw > 1 convolutions: one custom_vjp whose product and gradients each carry a
# per-sample-kernel batching rule.
# ------------------------------------------------------------------------------------------------
def _apply(spec, x, w):
    """The bilinear op of ``spec``: ("matmul", None, None, precision), ("conv", strides, pads,
    precision) or ("winograd", m, pads, precision) (NHWC x HWIO)."""
    kind, strides, pads, precision = spec
    if kind == "winograd":
        block_size = strides  # the spec's second field
        return winograd.conv3x3(_zero_pad(x, pads), w, block_size)
    if kind == "matmul":
        # Over rows of a 2-D view: contracting the 4-D x over N,H,W (its kernel gradient) made
        # XLA:CPU copy x into a channel-major transpose before the product.
        rows = x.reshape(-1, x.shape[-1])
        out = lax.dot_general(rows, w, (((1,), (0,)), ((), ())), precision=precision)
        return out.reshape(x.shape[:-1] + (w.shape[-1],))
    return lax.conv_general_dilated(
        x, w, strides, pads, dimension_numbers=_LAYOUT, precision=precision
    )


def _zero_pad(x, pads):
    if all(p == (0, 0) for p in pads):
        return x
    return jnp.pad(x, ((0, 0), pads[0], pads[1], (0, 0)))


def _winograd_gradients(spec):
    """(input_grad(dy, w), kernel_grad(x, dy)) of a ("winograd", m, pads, _) spec, in Winograd's
    form themselves (``models.ops.winograd``)."""
    _, m, pads, _ = spec
    (top, bottom), (left, right) = pads

    def input_grad(dy1, w1):
        padded = winograd.input_gradient(dy1, w1, m)
        return padded[:, top : padded.shape[1] - bottom, left : padded.shape[2] - right]

    def kernel_grad(x1, dy1):
        return winograd.kernel_gradient(_zero_pad(x1, pads), dy1, m)

    return input_grad, kernel_grad


def _per_sample(op, axis_size: int, in_batched: Sequence[bool], *args):
    """custom_vmap rule body: op applied per sample, unrolled on CPU, XLA's batching elsewhere."""
    args = [
        a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)
    ]

    def unrolled(*batched):
        return jnp.stack([op(*(a[i] for a in batched)) for i in range(axis_size)])

    def native(*batched):
        return jax.vmap(op)(*batched)

    return lax.platform_dependent(*args, cpu=unrolled, default=native)


def _fold_batch(op, batched, *args):
    """op(x_batched [B,N,...], shared...) with the vmapped axis folded into the conv's own batch."""
    b, n = batched.shape[:2]
    out = op(batched.reshape((b * n,) + batched.shape[2:]), *args)
    return out.reshape((b, n) + out.shape[1:])


def _with_rule(op, fold_first: bool):
    """``op`` as a custom_vmap function; ``fold_first``: op is linear per sample in its first
    argument (the conv's batch), so a batched first argument with a shared second one folds."""
    fun = jax.custom_batching.custom_vmap(op)

    @fun.def_vmap
    def rule(axis_size, in_batched, *args):
        if fold_first and in_batched[0] and not any(in_batched[1:]):
            return _fold_batch(op, *args), True
        return _per_sample(op, axis_size, in_batched, *args), True

    return fun


def spatial_conv(x, w, strides: tuple[int, int], pads, precision=None):
    """kh x kw convolution (NHWC, HWIO; module docstring): x [N,H,W,Cin], w [kh,kw,Cin,Cout]."""
    pads = tuple(map(tuple, pads))
    m = winograd_block(x.shape, w.shape, strides, pads)
    if m is not None:
        return _per_sample_bilinear(x, w, ("winograd", m, pads, precision))
    return _per_sample_bilinear(x, w, ("conv", tuple(strides), pads, precision))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _per_sample_bilinear(x, w, spec):
    return _with_rule(functools.partial(_apply, spec), fold_first=True)(x, w)


def _bilinear_fwd(x, w, spec):
    return _per_sample_bilinear(x, w, spec), (x, w)


def _transposed_gradients(spec, x, w):
    """(input_grad(dy, w), kernel_grad(x, dy)) of a "matmul" or "conv" spec: the transposes of
    ``_apply`` in each argument; x and w give the shapes."""

    def input_grad(dy1, w1):  # dy1 [N,Ho,Wo,Cout] -> [N,H,W,Cin]
        struct = jax.ShapeDtypeStruct((dy1.shape[0],) + x.shape[1:], x.dtype)
        return jax.linear_transpose(lambda xx: _apply(spec, xx, w1), struct)(dy1)[0]

    def kernel_grad(x1, dy1):  # x1 [N,H,W,Cin], dy1 [N,Ho,Wo,Cout] -> w's shape
        struct = jax.ShapeDtypeStruct(w.shape, w.dtype)
        return jax.linear_transpose(lambda ww: _apply(spec, x1, ww), struct)(dy1)[0]

    return input_grad, kernel_grad


def _bilinear_bwd(spec, residuals, dy):
    x, w = residuals  # per sample, as the rules see them
    if spec[0] == "winograd":
        input_grad, kernel_grad = _winograd_gradients(spec)
    else:
        input_grad, kernel_grad = _transposed_gradients(spec, x, w)
    dx = _with_rule(input_grad, fold_first=True)(dy, w)
    dw = _with_rule(kernel_grad, fold_first=False)(x, dy)
    return dx, dw


_per_sample_bilinear.defvjp(_bilinear_fwd, _bilinear_bwd)
