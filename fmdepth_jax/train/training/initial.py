"""The starting variables of a fresh run: random from the seed, then every configured weight
source (ImageNet encoders, a pre-trained FeatureNet, ``init_from``), each checked first."""

from __future__ import annotations

import jax
import ml_collections
from absl import logging

from fmdepth_jax import weights as weights_lib
from fmdepth_jax.runtime import compiler
from fmdepth_jax.system import Networks, init_variables, variable_shapes
from fmdepth_jax.train.training.compiled import _kept


def initial_weight_sources(
    config: ml_collections.ConfigDict,
) -> list[tuple[str, str, list | None, tuple]]:
    """``(field, path, targets, encoder_only_ok)`` of every configured weight source, in the order
    they are applied (later ones overwrite earlier ones): the ImageNet encoders (``init.*``), the
    pre-trained FeatureNet (``train.feature_init``), then ``init_from`` (every network it holds)."""
    frozen = ("feature",) if config.train.feature_mode == "frozen" else ()
    sources = [
        (f"init.{net}_encoder", config.init.get(f"{net}_encoder", ""), [(net, "encoder")], ())
        for net in ("depth", "pose", "feature")
    ]
    sources.append(("train.feature_init", config.train.feature_init, [("feature",)], frozen))
    sources.append(("init_from", config.init_from, None, frozen))
    return [s for s in sources if s[1]]


def initial_variables(
    config: ml_collections.ConfigDict, nets: Networks, *, sources: bool = True
) -> tuple[dict, dict]:
    """The starting ``(params, batch_stats)`` of a fresh run: random (from ``config.seed``), then
    every configured source (``sources=False``: random only, the template a resumed run restores into).

    Every source is read and checked against the parameter shapes (traced, not compiled) first,
    so a missing, wrong-kind or wrong-architecture file fails before anything is compiled; each
    print one line of what it filled (``fmdepth_jax.weights``).
    """
    d = config.data
    sizes = (int(d.height), int(d.width), int(d.pose_height), int(d.pose_width))

    def init(r):
        return init_variables(nets, r, *sizes)

    params, batch_stats = _kept(("shapes", nets) + sizes, lambda: variable_shapes(nets, d))
    lines = []
    for field, path, targets, encoder_only_ok in initial_weight_sources(config) if sources else ():
        params, batch_stats, line = weights_lib.fill(
            params,
            batch_stats,
            weights_lib.read(path),
            targets,
            what=field,
            encoder_only_ok=encoder_only_ok,
            announce=False,
        )
        lines.append(line)
    if sources:
        _warn_about_the_start(config, params)
    for line in lines:
        print(line, flush=True)
    if not any(
        isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves((params, batch_stats))
    ):
        return params, batch_stats
    fresh = _kept(("init", nets) + sizes, lambda: compiler.jit(init))(
        jax.random.PRNGKey(config.seed)
    )
    return jax.tree.map(
        lambda mine, new: new if isinstance(mine, jax.ShapeDtypeStruct) else mine,
        (params, batch_stats),
        fresh,
    )


def _warn_about_the_start(config: ml_collections.ConfigDict, params: dict) -> None:
    """One warning line for a start that is allowed but rarely meant: KITTI from scratch, or a frozen
    FeatureNet that nothing initialised (the feature-metric term would measure random features)."""

    def random_leaves(tree):
        return any(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves(tree))

    if config.data.name.startswith("kitti") and config.train.feature_mode != "autoencoder":
        scratch = [n for n in ("depth", "pose") if random_leaves(params[n]["encoder"])]
        if scratch:
            logging.warning(
                "%s encoder(s) start from random weights (no init.*_encoder or init_from): the "
                "paper starts from ImageNet ResNets (docs/data.md says where to get them).",
                " and ".join(scratch),
            )
    elif config.data.name.startswith("kitti") and random_leaves(params["feature"]["encoder"]):
        logging.warning(
            "FeatureNet's encoder starts from random weights (init.feature_encoder is empty): "
            "the paper starts it from an ImageNet ResNet-50 (docs/data.md)."
        )
    if (
        config.train.feature_mode == "frozen"
        and config.loss.use_feature_metric
        and random_leaves(params["feature"]["encoder"])
    ):
        logging.warning(
            "FeatureNet is frozen at its random initialisation (train.feature_init and init_from "
            "give none): the feature-metric term will compare random features. Pass a stage-1 "
            "run as --config.train.feature_init (README: 'The two stages')."
        )
