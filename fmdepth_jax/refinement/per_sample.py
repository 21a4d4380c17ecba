"""Online refinement (docs/method.md §7): optimise the training objective on each test sample.

For one test sample (target, temporal neighbours and, in MS mode, the stereo partner: a pipeline
batch dict with leading batch 1, un-augmented) ``refine`` runs K Adam steps of
``system.batch_objective`` — the very function the train step differentiates — on that sample
alone and returns the refined parameters. Because parameters are a pytree and the loop is a pure
``lax.scan``, the same loop (``refine_with_losses``) is ``jax.vmap``ped over many test samples at once
(``refine_batch``: each sample gets its own copy of the parameters and its own optimiser state),
and ``refine_split`` refines a whole test split chunk by chunk: on accelerators in one compiled
call per chunk (``refine_chunk``: scan over steps, vmap over samples); on CPU, where XLA runs
convolutions inside compiled loops slowly and vmapping gains nothing, one sample at a time with
the steps dispatched from Python (``refine_chunk_host``, ``default_strategy``). Every form
computes the same thing.

Choices, and why:
- Only DepthNet and PoseNet are updated; FeatureNet is frozen (docs/method.md §7), so the
  feature-metric term keeps its fixed phi and FeatureNet's own losses are not computed (``feature_mode`` is set
  to "frozen" for the refinement objective even for a jointly trained run: those terms do not
  depend on depth or pose parameters, so leaving them out changes no gradient, only the reported
  total).
- BatchNorm uses the running statistics and dropout is off (``train=False``), and the statistics
  are never updated. The reference kept the networks in training mode, i.e. BN normalised with
  the statistics of the single test image (and of 2 stacked pose pairs). With batch 1 those are
  degenerate: the parameters would be refined for a normalisation that the final prediction (in
  inference mode, with running statistics) does not use, and dropout would add noise to 20 steps
  of a one-sample problem. ``train=True`` reproduces the reference's choice for comparison (batch
  statistics and dropout during the steps; running statistics still untouched).
- Adam (``optax.adam(lr)``, no clipping, no schedule) with a fresh state per sample: every test
  sample starts from the trained parameters, so results do not depend on the order of the split.
- A non-finite loss or gradient skips that update (as in the train step), so one bad sample
  cannot turn its prediction into NaNs.
- Randomness (dropout with ``train=True``, the 1e-5 auto-masking noise of M mode) comes from
  ``fold_in(rng, step)`` of the sample's key; ``refine_batch`` and ``refine_split`` give sample
  ``i`` (its position in the batch / split) the key ``fold_in(rng, i)``, so a vmapped result is
  the sequential ``refine(sample_i, rng=fold_in(rng, i))`` and does not depend on ``chunk_size``,
  up to float rounding (batched and unbatched convolutions round differently). Adam amplifies
  that rounding over the steps, the more the larger lr: on the tiny test config the two forms'
  depths differ by ~1e-4 (relative) after 20 steps at lr 1e-4, by ~4e-7 at 1e-5.

Shapes: a *sample* is a dict with ``images``/``images_aug`` [1,F,H,W,3], ``pose_images_aug``
[1,F,Hp,Wp,3], ``K`` [1,3,3] and, in MS mode, ``stereo_T`` [1,4,4] (extra keys are ignored).
*Samples* are the same keys with a leading axis N instead of 1 (e.g. ``run.collect_test_set``).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from fmdepth_jax import system
from fmdepth_jax.runtime import compiler, logs

# The networks refinement updates; FeatureNet stays frozen.
TRAINABLE = ("depth", "pose")


def _input_keys(nets: system.Networks) -> tuple[str, ...]:
    return tuple(k for k in system.MODEL_INPUT_KEYS if k != "stereo_T" or nets.stereo)


def select_inputs(samples: dict, nets: system.Networks) -> dict:
    """The model-input keys of a sample / samples dict (ground truth and bookkeeping dropped)."""
    keys = _input_keys(nets)
    missing = [k for k in keys if k not in samples]
    if missing:
        raise KeyError(
            f"refinement input lacks {missing}; it has {sorted(samples)}. Pass a pipeline batch "
            f"(or run.collect_test_set output) for frame_ids {nets.frame_ids}."
        )
    return {k: samples[k] for k in keys}


def _frozen_feature(nets: system.Networks) -> system.Networks:
    return dataclasses.replace(nets, feature_mode="frozen")


def _check_one(sample: dict, nets: system.Networks) -> dict:
    sample = select_inputs(sample, nets)
    lead = {k: v.shape[0] for k, v in sample.items()}
    if any(n != 1 for n in lead.values()):
        raise ValueError(
            f"refine works on one sample (leading batch 1); got leading sizes {lead}. "
            "Use refine_batch / refine_split for many samples."
        )
    return sample


class RefineStep(NamedTuple):
    """The pieces of one refinement step, for loops written by hand (e.g. ``bench/refine.py``).

    - ``init(trainable) -> opt_state``: a fresh Adam state.
    - ``loss(trainable, feature_params, batch_stats, sample, key) -> scalar``: the objective.
    - ``update(trainable, opt_state, feature_params, batch_stats, sample, key)
      -> (trainable, opt_state, loss)``: one Adam step; a non-finite loss or gradient keeps the
      old parameters and state.
    ``trainable`` is ``{"depth", "pose"}``; ``key`` is the step's key (``fold_in(sample_key, k)``).
    """

    init: Callable
    loss: Callable
    update: Callable


def make_refine_step(nets: system.Networks, *, lr: float = 1e-4, train: bool = False) -> RefineStep:
    """The refinement objective and Adam update (module docstring), shared by every form."""
    nets_r = _frozen_feature(nets)
    tx = optax.adam(lr)

    def loss(trainable, feature_params, batch_stats, sample, key):
        total, _ = system.batch_objective(
            nets_r, dict(trainable, feature=feature_params), batch_stats, sample, key, train=train
        )
        return total.astype(jnp.float32)

    def update(trainable, opt_state, feature_params, batch_stats, sample, key):
        value, grads = jax.value_and_grad(loss)(trainable, feature_params, batch_stats, sample, key)
        finite = jnp.isfinite(value) & jnp.all(
            jnp.stack([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)])
        )
        grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grads)
        updates, new_opt = tx.update(grads, opt_state, trainable)
        new = optax.apply_updates(trainable, updates)
        keep = lambda a, b: jax.tree.map(lambda x, y: jnp.where(finite, x, y), a, b)
        return keep(new, trainable), keep(new_opt, opt_state), value

    return RefineStep(tx.init, loss, update)


def refine_with_losses(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    sample: dict,
    *,
    steps: int = 20,
    lr: float = 1e-4,
    rng: jax.Array,
    train: bool = False,
) -> tuple[dict, jax.Array]:
    """``refine`` that also returns the objective along the way, losses [steps + 1] float32.

    losses[k] is the objective at the parameters before update k: losses[0] at the trained model,
    losses[steps] at the returned parameters (one extra forward pass, which XLA drops when the
    losses are unused, e.g. in ``refine``).
    """
    sample = _check_one(sample, nets)
    fns = make_refine_step(nets, lr=lr, train=train)
    feature_params = params["feature"]
    trainable = {k: params[k] for k in TRAINABLE}

    def body(carry, k):
        p, opt_state = carry
        p, opt_state, value = fns.update(
            p, opt_state, feature_params, batch_stats, sample, jax.random.fold_in(rng, k)
        )
        return (p, opt_state), value

    if int(steps) > 0:
        (trainable, _), losses = jax.lax.scan(
            body, (trainable, fns.init(trainable)), jnp.arange(int(steps))
        )
    else:
        losses = jnp.zeros((0,), jnp.float32)
    final = fns.loss(
        trainable, feature_params, batch_stats, sample, jax.random.fold_in(rng, int(steps))
    )
    return dict(trainable, feature=feature_params), jnp.concatenate([losses, final[None]])


def refine(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    sample: dict,
    *,
    steps: int = 20,
    lr: float = 1e-4,
    rng: jax.Array,
    train: bool = False,
) -> dict:
    """Refined parameters of one test sample (pure, jit-able; see the module docstring).

    Args:
      nets: from ``system.build_networks``.
      params: ``{"depth", "pose", "feature"}`` of the trained model (a state's ``params``).
      batch_stats: the matching running statistics (never modified).
      sample: model inputs with leading batch 1 (module docstring).
      steps: K optimisation steps (the paper: 20). lr: Adam learning rate.
      rng: PRNG key (dropout with ``train=True``, auto-masking noise in M mode).
      train: BN/dropout mode during the steps (default False: running statistics, no dropout).
    Returns:
      params with refined ``depth`` and ``pose`` and the given ``feature`` (same structure).
    """
    if int(steps) == 0:
        _check_one(sample, nets)  # same input checks as with steps
        return params
    return refine_with_losses(
        nets, params, batch_stats, sample, steps=steps, lr=lr, rng=rng, train=train
    )[0]


def sample_keys(rng: jax.Array, indices: jax.Array) -> jax.Array:
    """Per-sample keys ``fold_in(rng, i)`` for integer positions ``indices`` [N] -> [N,...] keys."""
    return jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.asarray(indices, jnp.uint32))


def _add_batch_axis(samples: dict) -> dict:
    return {k: v[:, None] for k, v in samples.items()}


def _refine_each(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    samples: dict,
    keys: jax.Array,
    *,
    steps: int,
    lr: float | jax.Array,
    train: bool,
) -> tuple[dict, jax.Array]:
    """``refine_with_losses`` of N samples at once (vmap), sample i with key ``keys[i]``.

    ``samples``: model inputs with leading axis N. Returns (trainable: ``depth`` and ``pose`` with
    a leading axis N, losses [N, steps + 1]). The one body of ``refine_batch`` and of
    ``refine_chunk``'s fully vmapped form.
    """

    def one(sample, key):
        refined, losses = refine_with_losses(
            nets, params, batch_stats, sample, steps=steps, lr=lr, rng=key, train=train
        )
        return {k: refined[k] for k in TRAINABLE}, losses

    return jax.vmap(one)(_add_batch_axis(samples), keys)


def refine_batch(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    samples: dict,
    *,
    steps: int = 20,
    lr: float = 1e-4,
    rng: jax.Array,
    train: bool = False,
) -> dict:
    """``refine`` of N samples at once with ``jax.vmap``, each with its own parameter copy.

    Args:
      samples: model inputs with leading axis N (``images`` [N,F,H,W,3], ...); sample i is
        refined alone (as batch 1) with key ``fold_in(rng, i)``.
    Returns:
      params whose ``depth`` and ``pose`` leaves carry a leading axis N (sample i's refined
      networks at index i: ``sample_params(result, i)``) and whose ``feature`` is the shared,
      unbatched input (frozen, so not copied N times).
    """
    samples = select_inputs(samples, nets)
    n = jax.tree.leaves(samples)[0].shape[0]
    if int(steps) == 0:  # as refine: nothing to compute, the given networks for every sample
        trainable = {
            k: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), params[k])
            for k in TRAINABLE
        }
    else:  # the losses go unused: under jit, XLA drops their last forward pass
        trainable, _ = _refine_each(
            nets,
            params,
            batch_stats,
            samples,
            sample_keys(rng, jnp.arange(n)),
            steps=steps,
            lr=lr,
            train=train,
        )
    return dict(trainable, feature=params["feature"])


def sample_params(batched: dict, i: int) -> dict:
    """Sample i's parameters out of ``refine_batch``'s result (feature shared)."""
    return dict(
        {k: jax.tree.map(lambda x: x[i], batched[k]) for k in TRAINABLE}, feature=batched["feature"]
    )


def _without_final_loss(losses: jax.Array) -> jax.Array:
    """losses [..., steps + 1] with the last column NaN, built so that XLA can drop the forward
    pass that computed it (a slice of the concatenation; an in-place set keeps it)."""
    return jnp.concatenate([losses[..., :-1], jnp.full_like(losses[..., -1:], jnp.nan)], axis=-1)


def _refine_and_predict(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    sample: dict,
    key: jax.Array,
    *,
    steps: int,
    lr: float,
    train: bool,
    final_loss: bool,
) -> tuple[jax.Array, jax.Array]:
    """One sample (batch 1): (depth [H,W] after refinement, losses [steps + 1])."""
    refined, losses = refine_with_losses(
        nets, params, batch_stats, sample, steps=steps, lr=lr, rng=key, train=train
    )
    if not final_loss:
        losses = _without_final_loss(losses)
    depth = system.predict_depth(nets, refined, batch_stats, sample["images_aug"][:, 0])
    return depth[0], losses


@functools.partial(
    compiler.jit, static_argnames=("nets", "steps", "train", "vmap_width", "final_loss")
)
def refine_chunk(
    params: dict,
    batch_stats: dict,
    chunk: dict,
    keys: jax.Array,
    lr: float | jax.Array,
    *,
    nets: system.Networks,
    steps: int,
    train: bool = False,
    vmap_width: int | None = None,
    final_loss: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """Refines and predicts C samples in one compiled call: (depths [C,H,W], losses [C,steps+1]).

    ``chunk``: model inputs with leading axis C; ``keys`` [C] per-sample keys. The C samples are
    vmapped all at once (``vmap_width=None``) or in vmapped groups of ``vmap_width`` run one after
    the other inside the call (``lax.map``), which bounds the memory of the C parameter copies while
    keeping one dispatch per chunk; C must then be a multiple of ``vmap_width``. Jitted with the
    networks, ``steps`` and ``train`` static (``Networks`` is hashable) and ``lr`` traced, so
    repeated calls with the same shapes reuse one compilation, whatever the learning rate.
    ``final_loss=False`` skips the forward pass of the objective at the refined parameters (the
    last losses column is then NaN).
    """
    chunk = select_inputs(chunk, nets)
    if vmap_width is None:  # refine_batch's program, then the predictions
        trainable, losses = _refine_each(
            nets, params, batch_stats, chunk, keys, steps=steps, lr=lr, train=train
        )
        if not final_loss:
            losses = _without_final_loss(losses)
        predict = lambda p, image: system.predict_depth(
            nets, dict(p, feature=params["feature"]), batch_stats, image[None]
        )[0]
        return jax.vmap(predict)(trainable, chunk["images_aug"][:, 0]), losses
    body = functools.partial(
        _refine_and_predict, nets, steps=steps, lr=lr, train=train, final_loss=final_loss
    )
    one = lambda args: body(params, batch_stats, args[0], args[1])
    xs = (_add_batch_axis(chunk), keys)
    if vmap_width == 1:  # a plain loop inside the call: unbatched convolutions
        return jax.lax.map(one, xs)
    return jax.lax.map(one, xs, batch_size=vmap_width)


# ``refine_with_losses`` jitted with the networks, ``steps`` and ``train`` static (``lr`` is traced:
# changing it does not recompile).
refine_with_losses_jit = compiler.jit(
    refine_with_losses, static_argnums=0, static_argnames=("steps", "train")
)


# ----------------------------------------------------------------------------------------------
# The "host" loop: K jitted (vmapped) update calls per group of samples. XLA:CPU runs
# convolutions inside compiled loops (scan / while) several times slower than the same
# convolutions at the top level of a program (jax-ml/jax#12868; measured here: 5 steps of the
# default synthetic model take 3.3x longer in a lax.scan than as 5 calls of the jitted step), so on
# CPU the loop over steps stays in Python.
# ----------------------------------------------------------------------------------------------
def _map_samples(f, batched: tuple, shared: tuple = ()):
    """Applies f(*batched_i, *shared) to every sample of the leading axis of ``batched``.

    vmap, except for one sample, where the leading axis is dropped and re-added, so that one
    sample runs exactly the unbatched program (no batching rules, no per-sample stacking).
    """
    n = jax.tree.leaves(batched)[0].shape[0]
    if n == 1:
        out = f(*jax.tree.map(lambda x: x[0], batched), *shared)
        return jax.tree.map(lambda x: x[None], out)
    return jax.vmap(lambda *b: f(*b, *shared))(*batched)


@functools.partial(compiler.jit, static_argnames=("width",))
def _host_init(trainable: dict, *, width: int) -> tuple[dict, optax.OptState]:
    stacked = jax.tree.map(lambda x: jnp.broadcast_to(x, (width,) + x.shape), trainable)
    return stacked, jax.vmap(optax.adam(1.0).init)(stacked)  # Adam's state does not depend on lr


# Not donating the parameters and Adam state: on XLA:CPU donation made this call ~10 % slower
# (0.133 against 0.117 s per sample and step, default synthetic model, 4 samples vmapped).
@functools.partial(compiler.jit, static_argnames=("nets", "train"))
def _host_update(
    trainable, opt_state, feature_params, batch_stats, group, keys, step, lr, *, nets, train
):
    fns = make_refine_step(nets, lr=lr, train=train)
    step_keys = jax.vmap(lambda key: jax.random.fold_in(key, step))(keys)
    return _map_samples(
        lambda p, o, s, k, fp, bs: fns.update(p, o, fp, bs, s, k),
        (trainable, opt_state, _add_batch_axis(group), step_keys),
        (feature_params, batch_stats),
    )


@functools.partial(compiler.jit, static_argnames=("nets", "train", "final_loss"))
def _host_finish(
    trainable, feature_params, batch_stats, group, keys, step, *, nets, train, final_loss
):
    fns = make_refine_step(nets, train=train)

    def one(p, s, key, fp, bs):
        value = (
            fns.loss(p, fp, bs, s, jax.random.fold_in(key, step))
            if final_loss
            else jnp.float32(jnp.nan)
        )
        depth = system.predict_depth(nets, dict(p, feature=fp), bs, s["images_aug"][:, 0])
        return depth[0], value

    return _map_samples(
        one, (trainable, _add_batch_axis(group), keys), (feature_params, batch_stats)
    )


def refine_chunk_host(
    params: dict,
    batch_stats: dict,
    chunk: dict,
    keys: jax.Array,
    lr: float | jax.Array,
    *,
    nets: system.Networks,
    steps: int,
    train: bool = False,
    vmap_width: int | None = None,
    final_loss: bool = True,
) -> tuple[jax.Array, jax.Array]:
    """``refine_chunk`` with the loop over steps in Python: same inputs, outputs and math.

    The chunk is split into groups of ``vmap_width`` samples (None: one group); each group costs
    ``steps`` calls of a jitted update vmapped over the group (one sample: not vmapped) and one
    call for the final objective and the depth prediction.
    """
    chunk = {k: jnp.asarray(v) for k, v in select_inputs(chunk, nets).items()}  # on device once
    c = jax.tree.leaves(chunk)[0].shape[0]
    width = c if vmap_width is None else int(vmap_width)
    feature = params["feature"]
    start_params = {k: params[k] for k in TRAINABLE}
    lr = jnp.float32(lr)
    depths, losses = [], []
    for lo in range(0, c, width):
        group = {k: v[lo : lo + width] for k, v in chunk.items()}
        group_keys = keys[lo : lo + width]
        trainable, opt_state = _host_init(start_params, width=width)
        values = []
        for k in range(int(steps)):
            trainable, opt_state, value = _host_update(
                trainable,
                opt_state,
                feature,
                batch_stats,
                group,
                group_keys,
                k,
                lr,
                nets=nets,
                train=train,
            )
            values.append(value)
        depth, final = _host_finish(
            trainable,
            feature,
            batch_stats,
            group,
            group_keys,
            int(steps),
            nets=nets,
            train=train,
            final_loss=final_loss,
        )
        depths.append(depth)
        losses.append(jnp.stack(values + [final], axis=1))
    return jnp.concatenate(depths), jnp.concatenate(losses)


def default_strategy(backend: str | None = None) -> tuple[str, int | None]:
    """``(loop, vmap_width)`` that ``refine_split`` uses for "auto": ("host", 1) on CPU, else ("scan", None).

    On accelerators one compiled call per chunk (``lax.scan`` over steps, ``vmap`` over samples) is
    the fast form. On CPU, convolutions inside compiled loops are slow (see above), so the steps
    stay in Python. Vmapping over samples there gains nothing: ``fmdepth_jax.models.ops.conv`` runs
    per-sample kernels as separate convolutions and matmuls instead of XLA's grouped and batched
    ones, but the vmapped steps still ran at 0.86x the samples/s of a per-sample loop
    (``bench/refine.py``, default synthetic model, chunks of 4, 2-core CPU; 0.76-0.97x in earlier
    versions, 0.68x with grouped convolutions), while holding a parameter copy per sample. On CPU
    the default is therefore one sample at a time, steps dispatched from Python.
    """
    backend = backend or jax.default_backend()
    return ("host", 1) if backend == "cpu" else ("scan", None)


def refine_split(
    nets: system.Networks,
    params: dict,
    batch_stats: dict,
    samples: dict,
    *,
    chunk_size: int = 8,
    steps: int = 20,
    lr: float = 1e-4,
    rng: jax.Array | None = None,
    train: bool = False,
    loop: str = "auto",
    vmap_width: int | str | None = "auto",
    progress: bool = False,
    with_losses: bool = False,
):
    """Refines every sample of a split (each from the trained parameters) and predicts its depth.

    Args:
      samples: model inputs with leading axis N (numpy or jax; e.g. ``run.collect_test_set``).
      chunk_size: samples per chunk (up to C parameter copies live at once: size it to memory;
        the last chunk is padded with copies of the final sample so that shapes never change).
      steps, lr, train: as in ``refine``. rng: base key (default ``PRNGKey(0)``); sample i of the
        split uses ``fold_in(rng, i)``, so results do not depend on ``chunk_size``.
      loop: "scan" (``refine_chunk``: one compiled call per chunk), "host" (``refine_chunk_host``:
        the steps dispatched from Python) or "auto" (``default_strategy``).
      vmap_width: None vmaps the whole chunk, k vmaps groups of k one after the other, "auto"
        follows ``default_strategy`` (1 on CPU, None on accelerators).
      progress: print a progress line with an ETA on stderr.
      with_losses: also return the objective of every sample along the way.
    Returns:
      depths [N,H,W] float32 numpy (network resolution, as ``system.predict_depth``), and with
      ``with_losses`` a tuple (depths, losses [N,steps+1]) (``refine_with_losses``).
    """
    samples = {k: np.asarray(v, np.float32) for k, v in select_inputs(samples, nets).items()}
    n = next(iter(samples.values())).shape[0]
    if chunk_size < 1:
        raise ValueError(f"refine_split: chunk_size={chunk_size} must be positive")
    chunk_size = min(int(chunk_size), n)
    auto_loop, auto_width = default_strategy()
    loop = auto_loop if loop == "auto" else loop
    vmap_width = auto_width if vmap_width == "auto" else vmap_width
    if loop not in ("scan", "host"):
        raise ValueError(f"refine_split: loop={loop!r}; use 'scan', 'host' or 'auto'")
    if vmap_width is not None and chunk_size % vmap_width:
        raise ValueError(
            f"refine_split: chunk_size={chunk_size} must be a multiple of vmap_width={vmap_width}"
        )
    chunk_fn = refine_chunk if loop == "scan" else refine_chunk_host
    rng = jax.random.PRNGKey(0) if rng is None else rng
    depths, losses = [], []
    start = time.time()
    for lo in range(0, n, chunk_size):
        idx = np.arange(lo, min(lo + chunk_size, n))
        pad = chunk_size - idx.size
        take = np.concatenate([idx, np.full(pad, idx[-1])]) if pad else idx
        chunk = {k: v[take] for k, v in samples.items()}
        d, l = chunk_fn(
            params,
            batch_stats,
            chunk,
            sample_keys(rng, take),
            jnp.float32(lr),
            nets=nets,
            steps=int(steps),
            train=bool(train),
            vmap_width=vmap_width,
            final_loss=bool(with_losses),
        )
        depths.append(np.asarray(d)[: idx.size])
        losses.append(np.asarray(l)[: idx.size])
        if progress:
            logs.print_progress("refining", int(idx[-1]) + 1, n, start, "samples")
    depths = np.concatenate(depths)
    return (depths, np.concatenate(losses)) if with_losses else depths
