"""BatchNorm whose channel statistics and parameter gradients are matrix products.

``BatchNorm`` is a drop-in for ``flax.linen.BatchNorm`` as the networks use it (NHWC input,
statistics over every axis but the last; the same variables: params ``scale`` and ``bias``,
batch_stats ``mean`` and ``var``; flax's running-average update and its "fast variance"
E[x^2] - E[x]^2, clipped at zero). It computes the same function; what differs is how: flax's
per-channel means are reductions over N, H and W, which XLA:CPU rewrites into a tree of windowed
reductions (``reduce-window`` with 32x32 windows and the channel innermost) that read memory in
strides of the channel count. In the paper train step those reductions, forward (the batch
statistics) and backward (the gradients of scale and bias and of the statistics), took about a
second of the two cores' time per step (a ``jax.profiler`` trace of ``bench/train_step.py``).
Here every channel sum is a product with a row of ones, ``ones[1,P] @ x[P,C]``, which XLA:CPU
runs as a streaming matrix product. Results agree with flax's to float rounding
(``tests/test_norm.py``). The normalisation carries a ``custom_vjp``, so forward-mode autodiff
does not pass through it; inside ``models.ops.conv.xla_convolutions()`` BatchNorm traces plain ops
(flax's reductions and no custom rule), as the convolution and the max pool do there.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn
from jax import lax

from fmdepth_jax.models.ops import conv

Dtype = jnp.dtype


def channel_sum(x: jax.Array, groups: int = 32) -> jax.Array:
    """Sum over every axis but the last, as a matrix product: x [..., C] -> [C] (float32 at least).

    The P = x.size / C rows are summed in ``groups`` interleaved partial sums of P / groups rows
    each (one product ``ones[1, P/G] @ x[P/G, G*C]`` over a free reshape, then G partial sums
    added): a single running sum over all P rows lost accuracy (relative error 1.2e-5 at the pose
    stem's P = 122,880 against 5e-7 for XLA's tree reduction), 32 groups matched or beat XLA's
    (4.3e-7). Linear, so its gradient is a broadcast.
    """
    c = x.shape[-1]
    rows = x.size // c
    while rows % groups:
        groups //= 2
    wide = x.reshape(rows // groups, groups * c)
    ones = jnp.ones((1, wide.shape[0]), x.dtype)
    partial = lax.dot_general(
        ones,
        wide,
        (((1,), (0,)), ((), ())),
        preferred_element_type=jnp.promote_types(x.dtype, jnp.float32),
    )[0]
    return partial.reshape(groups, c).sum(0)


def shift_scale(x: jax.Array, mean: jax.Array, a: jax.Array, bias: jax.Array) -> jax.Array:
    """(x - mean) * a + bias per channel, as flax computes it: x [..., C]; mean, a, bias [C]."""
    dt = x.dtype
    return ((x - mean.astype(dt)) * a.astype(dt) + bias.astype(dt)).astype(dt)


# ``shift_scale`` whose gradients of mean, a and bias are channel sums (autodiff's would be
# reductions over N, H, W: module docstring).
normalize = jax.custom_vjp(shift_scale)


def _normalize_fwd(x, mean, a, bias):
    return shift_scale(x, mean, a, bias), (x, mean, a, bias)


def _normalize_bwd(residuals, g):
    x, mean, a, bias = residuals
    g_sum = channel_sum(g)
    da = channel_sum(g * (x - mean.astype(x.dtype)))
    return (
        (g * a.astype(g.dtype)).astype(x.dtype),
        (-a * g_sum).astype(mean.dtype),
        da.astype(a.dtype),
        g_sum.astype(bias.dtype),
    )


normalize.defvjp(_normalize_fwd, _normalize_bwd)


def batch_moments(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean and biased variance per channel of x [..., C] (float32 at least): ([C], [C]).

    flax's fast variance: E[x^2] - E[x]^2, clipped at zero against round-off. Inside
    ``conv.xla_convolutions()`` the means are flax's reductions.
    """
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    if conv.fast_paths_enabled():
        channel_mean = lambda y: channel_sum(y) / (y.size // y.shape[-1])
    else:
        channel_mean = lambda y: y.mean(tuple(range(y.ndim - 1)))
    mean, mean2 = channel_mean(xf), channel_mean(xf * xf)
    return mean, jnp.maximum(0.0, mean2 - mean * mean)


class BatchNorm(nn.Module):
    """``flax.linen.BatchNorm`` over the last axis (module docstring); x [..., C] -> same shape.

    momentum: running average ``ra = momentum * ra + (1 - momentum) * batch`` (flax's convention:
    torch's 0.1 is 0.9 here); the variance averaged is the unbiased one, as torch's. use_running_average: normalise with the running statistics (no
    update) instead of the batch's.
    """

    momentum: float = 0.99
    epsilon: float = 1e-5
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, use_running_average: bool = False) -> jax.Array:
        features = x.shape[-1]
        ra_mean = self.variable(
            "batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), (features,)
        )
        ra_var = self.variable(
            "batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), (features,)
        )
        scale = self.param("scale", nn.initializers.ones, (features,), self.param_dtype)
        bias = self.param("bias", nn.initializers.zeros, (features,), self.param_dtype)
        if use_running_average:
            mean, var = ra_mean.value, ra_var.value
        else:
            mean, var = batch_moments(x)
            if not self.is_initializing():
                ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
                # torch keeps the unbiased variance (n / (n - 1)) in its running average
                n = x.size // features
                unbiased = var * (n / max(n - 1, 1))
                ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * unbiased
        dtype = self.dtype or jnp.result_type(x, scale)
        # plain ops inside conv.xla_convolutions(): forward-mode autodiff passes there
        apply = normalize if conv.fast_paths_enabled() else shift_scale
        return apply(x.astype(dtype), mean, scale * lax.rsqrt(var + self.epsilon), bias)
