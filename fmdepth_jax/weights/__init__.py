"""Weights from anywhere into the networks of a run, never silently loading nothing.

One reader for every form that ``init_from``, ``train.feature_init``, ``init.*_encoder`` and the
``--checkpoint`` of ``evaluate.py`` / ``predict.py`` take:

- a run folder (the ``--workdir`` of ``train.py``: its ``checkpoints/`` and ``config.json``),
  an orbax checkpoint folder (numbered step folders), or one step folder;
- a ``.msgpack`` written by ``python -m fmdepth_jax.weights.convert`` (any kind);
- an original PyTorch file (``.pth``/``.pt``/... via torch, ``.safetensors``/``.npz`` without):
  the authors' FeatDepth or auto-encoder checkpoint, or a torchvision ResNet, converted on the fly;
- a Monodepth2 weights folder (``encoder.pth`` + ``depth.pth``).

``read`` turns any of them into ``Weights`` (variables by network: ``depth``, ``pose``,
``feature``, or a bare ResNet ``encoder``); ``fill`` puts the wanted sub-trees into a run's
variables after checking that every leaf is there with the shape the config builds, prints one
line saying what was filled from what, and otherwise raises ``WeightsError`` naming the file, the
sub-tree, the leaves that disagree and what the file would fit.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np

from fmdepth_jax import config_base, system
from fmdepth_jax.runtime import errors
from fmdepth_jax.train import checkpointing
from fmdepth_jax.weights import convert

NETWORKS = ("depth", "pose", "feature")
TORCH_FILE_SUFFIXES = convert.TORCH_SUFFIXES + (".safetensors", ".npz")
ACCEPTED = (
    "pass a run folder (train.py's --workdir), an orbax checkpoint folder or step folder, a "
    ".msgpack written by `python -m fmdepth_jax.weights.convert`, a PyTorch checkpoint (FeatDepth, "
    "its auto-encoder or a torchvision ResNet: " + "/".join(TORCH_FILE_SUFFIXES) + ") or a "
    "Monodepth2 weights folder (encoder.pth + depth.pth)"
)

Variables = dict[str, Any]  # {"params": tree, "batch_stats": tree}
Target = tuple[str, ...]  # ("depth",), ("pose", "encoder"), ...


class WeightsError(errors.UserError, ValueError):
    """Weights that cannot be read, or that do not fit the sub-tree they are asked to fill."""


@dataclasses.dataclass
class Weights:
    """What one file or folder holds.

    Attributes:
      source: the path as given.
      form: what it is, in words ("run folder", "FeatDepth checkpoint (PyTorch)", ...).
      networks: ``{"depth"|"pose"|"feature": {"params", "batch_stats"}}``; a ``feature`` without a
        ``decoder`` is the frozen extractor of the authors' mono_fm checkpoints (encoder only).
      encoder: a bare ResNet's variables (torchvision layout, 3 input channels), for any encoder.
      config: the run config that trained it (run folders), else None.
      step: the checkpoint step (orbax forms), else None.
      checkpoint_dir: the orbax folder of step folders it was read from (orbax forms), else None.
    """

    source: pathlib.Path
    form: str
    networks: dict[str, Variables] = dataclasses.field(default_factory=dict)
    encoder: Variables | None = None
    config: Any = None
    step: int | None = None
    checkpoint_dir: pathlib.Path | None = None

    def describe(self) -> str:
        """What the file holds, e.g. ``depth (ResNet-50 ... + featdepth decoder), pose (...)``."""
        parts = [f"{name} ({describe_network(name, v)})" for name, v in self.networks.items()]
        if self.encoder is not None:
            parts.append(f"a bare encoder ({describe_encoder(self.encoder['params'])})")
        return ", ".join(parts) or "nothing this project can use"


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------
def read(path: str | pathlib.Path) -> Weights:
    """Reads weights in any accepted form (module docstring); raises WeightsError / ConversionError.

    Every tensor is checked once here: a weights file holding NaN or infinity (a run that
    diverged, a damaged copy) is refused naming the file and the tensor, so that nothing trains
    from it, predicts with it or exports it.
    """
    p = pathlib.Path(path)
    if not str(path).strip():
        raise WeightsError(f"the weights path is empty; {ACCEPTED}.")
    if not p.exists():
        raise WeightsError(f"{p}: no such file or folder; {ACCEPTED}.")
    if p.is_dir():
        weights = _read_folder(p)
    elif p.suffix.lower() == ".msgpack":
        weights = _read_msgpack(p)
    elif p.suffix.lower() in TORCH_FILE_SUFFIXES:
        weights = _read_torch_file(p)
    else:
        raise WeightsError(f"{p}: unknown weights file type {p.suffix.lower()!r}; {ACCEPTED}.")
    check_values(weights)
    return weights


def check_values(weights: Weights) -> None:
    """Raises WeightsError naming the file and the first tensor that is not numeric or holds a
    non-finite value (NaN, infinity)."""
    trees = {name: variables for name, variables in weights.networks.items()}
    if weights.encoder is not None:
        trees["encoder"] = weights.encoder
    at = f" (step {weights.step})" if weights.step is not None else ""
    for name, tree in trees.items():
        for leaf_path, value in _flat(tree).items():
            array = np.asarray(value)
            where = _path((name, *leaf_path))
            if array.dtype.kind not in "biufc":
                raise WeightsError(
                    f"{weights.source}{at}: {where} holds {array.dtype} values, not numbers; "
                    f"the file is damaged or not weights of this project"
                )
            if array.dtype.kind in "fc" and not np.isfinite(array).all():
                bad = int(array.size - np.count_nonzero(np.isfinite(array)))
                raise WeightsError(
                    f"{weights.source}{at}: {where} holds {bad} non-finite values (NaN or "
                    f"infinity) of {array.size}; these weights are damaged or come from a run "
                    f"that diverged: use an earlier checkpoint or other weights"
                )


#: Orbax's step folders, complete ("12") or cut short by a crash ("12.orbax-checkpoint-tmp-...").
_STEP_OR_PARTIAL_STEP = re.compile(r"^\d+(\.orbax-checkpoint-tmp.*)?$")


def _is_step_folder(p: pathlib.Path) -> bool:
    return p.is_dir() and p.name.isdigit()


def _read_folder(p: pathlib.Path) -> Weights:
    if (p / "checkpoints").is_dir():
        return _read_orbax(p / "checkpoints", None, p, "run folder")
    if _is_step_folder(p) and (p / "state").exists():
        return _read_orbax(p.parent, int(p.name), p.parent.parent, f"checkpoint step {p.name}")
    if any(_STEP_OR_PARTIAL_STEP.match(c.name) and c.is_dir() for c in p.iterdir()):
        return _read_orbax(p, None, p.parent, "orbax checkpoint folder")
    if (p / "encoder.pth").is_file() and (p / "depth.pth").is_file():
        return _read_monodepth2_folder(p)
    raise WeightsError(
        f"{p}: a folder with no checkpoints/, no numbered step folders and no Monodepth2 "
        f"encoder.pth + depth.pth; {ACCEPTED}."
    )


def _read_orbax(
    directory: pathlib.Path, step: int | None, run_dir: pathlib.Path, form: str
) -> Weights:
    ckpt = checkpointing.Checkpointer(directory, async_save=False, read_only=True)
    try:
        if ckpt.latest_step() is None:
            raise WeightsError(
                f"{directory}: no complete checkpoint in it (an interrupted first save "
                f"leaves none); train longer, or pass another run."
            )
        raw = ckpt.restore_raw(step)  # without a step: the newest that can be read
        step = ckpt.restored_step
    finally:
        ckpt.close()
    params, stats = raw.get("params"), raw.get("batch_stats", {}) or {}
    if not isinstance(params, Mapping) or not set(params) & set(NETWORKS):
        raise WeightsError(
            f"{directory}/{step}: holds no network parameters (state keys {sorted(raw)}); "
            f"is it a training checkpoint of this project?"
        )
    networks = {
        n: {"params": params[n], "batch_stats": stats.get(n, {})} for n in NETWORKS if n in params
    }
    config_file = next(
        (c for c in (run_dir / "config.json", directory / "config.json") if c.is_file()), None
    )
    config = config_from_json(config_file) if config_file else None
    return Weights(
        directory if form != "run folder" else run_dir,
        form,
        networks,
        config=config,
        step=int(step),
        checkpoint_dir=directory,
    )


def _from_featdepth(converted: Mapping[str, Any]) -> dict[str, Variables]:
    """``convert.featdepth_checkpoint_to_flax``'s parts by our network names."""
    networks = {n: converted[n] for n in ("depth", "pose") if n in converted}
    if "feature" in converted:
        networks["feature"] = converted["feature"]
    elif "extractor" in converted:  # mono_fm's frozen FeatureNet keeps only its encoder
        networks["feature"] = converted["extractor"]
    return networks


def _read_torch_file(p: pathlib.Path) -> Weights:
    state_dict = convert.read_state_dict(p)
    kind = convert.detect_kind(state_dict, str(p))
    if kind == "torchvision":
        encoder = convert.torchvision_resnet_to_flax(state_dict, source=str(p))
        return Weights(p, "torchvision ResNet (PyTorch)", encoder=encoder)
    if kind == "autoencoder":
        return Weights(
            p,
            "FeatDepth auto-encoder checkpoint (PyTorch)",
            {"feature": convert.autoencoder_checkpoint_to_flax(state_dict, source=str(p))},
        )
    converted = convert.featdepth_checkpoint_to_flax(state_dict, source=str(p))
    return Weights(p, "FeatDepth checkpoint (PyTorch)", _from_featdepth(converted))


def _read_monodepth2_folder(p: pathlib.Path) -> Weights:
    depth = convert.monodepth2_depth_to_flax(
        convert.read_state_dict(p / "encoder.pth"),
        convert.read_state_dict(p / "depth.pth"),
        source=f"{p}/encoder.pth + depth.pth",
    )
    # Monodepth2's pose decoder predicts two frames per pair; ours one: its pose files are not read.
    return Weights(p, "Monodepth2 weights folder (depth only)", {"depth": depth})


def _read_msgpack(p: pathlib.Path) -> Weights:
    variables, meta = convert.load_variables(p, with_meta=True)
    kind = meta.get("kind") or _guess_kind(variables, p)
    form = f"converted .msgpack ({kind})"
    if kind == "torchvision":
        if int(meta.get("num_input_images", 1)) != 1:
            raise WeightsError(
                f"{p}: a ResNet converted with --num_input_images="
                f"{meta['num_input_images']}; convert it with the default (1): the pose "
                f"encoder's tiled kernel is made when it is loaded."
            )
        return Weights(p, form, encoder=variables)
    if kind == "autoencoder":
        return Weights(p, form, {"feature": variables})
    if kind == "monodepth2":
        return Weights(p, form, {"depth": variables})
    return Weights(p, form, _from_featdepth(variables))


def _guess_kind(variables: Mapping[str, Any], p: pathlib.Path) -> str:
    """The kind of a msgpack saved without one in its header, from its top-level structure."""
    if set(variables) & {"depth", "pose", "extractor", "feature"}:
        return "featdepth"
    params = variables.get("params", {})
    if "conv1" in params:
        return "torchvision"
    if "decoder" in params and "iconv1" in params["decoder"]:
        return "autoencoder"
    if "decoder" in params and "encoder" in params:
        return "monodepth2" if "dispconv_0" in params["decoder"] else "depth"
    raise WeightsError(
        f"{p}: cannot tell which network these variables belong to (top-level keys "
        f"{sorted(variables)}); write the file with `python -m fmdepth_jax.weights.convert`."
    )


def config_from_json(path: str | pathlib.Path):
    """The run config saved by training (``<workdir>/config.json``) as a ConfigDict."""
    path = pathlib.Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as error:  # UnicodeDecodeError too
        raise WeightsError(
            f"cannot read the run config {path} ({errors.first_line(error, 200)}); pass "
            f"--config=configs/<file>.py[:variant] instead."
        ) from error
    if not isinstance(data, dict):
        raise WeightsError(
            f"the run config {path} is not a JSON object (a {type(data).__name__}); pass "
            f"--config=configs/<file>.py[:variant] instead."
        )
    return ml_collections.ConfigDict(_tuples(data))


def _tuples(value):
    """JSON lists back to tuples (ConfigDict.to_json_best_effort writes tuples as lists)."""
    if isinstance(value, list):
        return tuple(_tuples(v) for v in value)
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return value


# ------------------------------------------------------------------------------------------------
# What a tree of variables is
# ------------------------------------------------------------------------------------------------
_BLOCK = re.compile(r"^layer(\d)_(\d+)$")


def encoder_layout(encoder_params: Mapping[str, Any]) -> convert.ResNetLayout:
    """Block type, blocks per stage, input channels and width of a ResNetEncoder's params."""
    blocks: dict[int, int] = {}
    bottleneck = False
    for name, sub in encoder_params.items():
        m = _BLOCK.match(name)
        if m:
            blocks[int(m.group(1))] = blocks.get(int(m.group(1)), 0) + 1
            bottleneck |= "conv3" in sub
    kernel_shape = tuple(encoder_params["conv1"]["kernel"].shape)  # [7,7,in,width]
    return convert.ResNetLayout(
        "bottleneck" if bottleneck else "basic",
        tuple(blocks.get(i, 0) for i in range(1, 5)),
        int(kernel_shape[2]),
        int(kernel_shape[3]),
    )


def describe_encoder(encoder_params: Mapping[str, Any]) -> str:
    try:
        return encoder_layout(encoder_params).describe()
    except (KeyError, TypeError, IndexError):
        return "an unrecognised encoder"


def describe_network(name: str, variables: Variables) -> str:
    """E.g. ``ResNet-50 (...) + featdepth decoder`` or ``encoder only: ResNet-18 (...)``."""
    params = variables.get("params", {})
    encoder = describe_encoder(params["encoder"]) if "encoder" in params else "no encoder"
    decoder = params.get("decoder")
    if decoder is None:
        return f"encoder only: {encoder}"
    if name == "depth":
        kind = (
            "featdepth"
            if "crp4" in decoder
            else "monodepth2"
            if "dispconv_0" in decoder
            else "unknown"
        )
        return f"{encoder} + {kind} decoder"
    return f"{encoder} + decoder"


def architecture(weights: Weights) -> dict[str, Any]:
    """Config fields (``"model.depth_layers"`` ...) that build the networks a file holds, for files
    that carry no config of their own (PyTorch checkpoints, converted files)."""
    fields: dict[str, Any] = {}
    for name, variables in weights.networks.items():
        params = variables["params"]
        if "encoder" not in params:
            continue
        layout = encoder_layout(params["encoder"])
        if layout.num_layers is None:
            raise WeightsError(
                f"{weights.source}: the {name} encoder is {layout.describe()}; pass a "
                f"--config that builds it."
            )
        fields[f"model.{name}_layers"] = layout.num_layers
        if name == "depth" and "decoder" in params:
            fields["model.depth_decoder"] = (
                "monodepth2" if "dispconv_0" in params["decoder"] else "featdepth"
            )
    return fields


# ------------------------------------------------------------------------------------------------
# Filling a run's variables
# ------------------------------------------------------------------------------------------------
def _flat(tree: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    if isinstance(tree, Mapping):
        out: dict[tuple[str, ...], Any] = {}
        for k, v in tree.items():
            out.update(_flat(v, prefix + (str(k),)))
        return out
    return {prefix: tree}


def _path(parts: Sequence[str]) -> str:
    return "/".join(parts)


def _tile_input_channels(encoder: Variables, num_input_images: int) -> Variables:
    """conv1 [7,7,3,w] -> [7,7,3n,w] tiled and divided by n (the authors' pose-encoder start:
    n identical frames give the ImageNet response)."""
    kernel = np.asarray(encoder["params"]["conv1"]["kernel"])
    tiled = np.concatenate([kernel] * num_input_images, axis=2) / np.float32(num_input_images)
    params = dict(
        encoder["params"], conv1=dict(encoder["params"]["conv1"], kernel=tiled.astype(kernel.dtype))
    )
    return dict(encoder, params=params)


def _source_for(weights: Weights, target: Target, template_params: Mapping[str, Any]) -> Variables:
    """The variables of ``weights`` that go into ``target``, or WeightsError naming what is there."""
    net = target[0]
    if net in weights.networks:
        source = weights.networks[net]
        if len(target) == 1:
            return source
        part = target[1]
        if part not in source.get("params", {}):
            raise WeightsError(
                f"{weights.source}: has no {_path(target)} (it holds {weights.describe()})."
            )
        return {
            "params": source["params"][part],
            "batch_stats": source.get("batch_stats", {}).get(part, {}),
        }
    if weights.encoder is not None and target[1:] == ("encoder",):
        in_channels = int(template_params["conv1"]["kernel"].shape[2])
        have = int(np.shape(weights.encoder["params"]["conv1"]["kernel"])[2])
        if in_channels != have and in_channels % have == 0:
            return _tile_input_channels(weights.encoder, in_channels // have)
        return weights.encoder
    if weights.encoder is not None:
        raise WeightsError(
            f"{weights.source}: is a bare ResNet encoder ({describe_encoder(weights.encoder['params'])}), "
            f"which fills an encoder, not {_path(target)}: pass it as init.depth_encoder, "
            f"init.pose_encoder or init.feature_encoder."
        )
    raise WeightsError(f"{weights.source}: has no {net} network (it holds {weights.describe()}).")


def _mismatch(
    weights: Weights, target: Target, source: Variables, template: Variables, what: str
) -> str | None:
    """None when ``source`` has exactly the leaves and shapes of ``template``, else the message."""
    have = {
        (c,) + k: np.shape(v)
        for c in ("params", "batch_stats")
        for k, v in _flat(source.get(c, {})).items()
    }
    want = {
        (c,) + k: tuple(v.shape)
        for c in ("params", "batch_stats")
        for k, v in _flat(template.get(c, {})).items()
    }

    def params_first(paths):  # a kernel's shape says more than a BatchNorm mean's
        return sorted(paths, key=lambda k: (k[0] != "params", k))

    missing = params_first(set(want) - set(have))
    extra = params_first(set(have) - set(want))
    shapes = params_first(k for k in set(want) & set(have) if tuple(have[k]) != want[k])
    if not (missing or extra or shapes):
        return None
    problems = []
    if shapes:
        problems.append(
            f"{len(shapes)} shapes differ (e.g. {_path(shapes[0])}: the config builds "
            f"{want[shapes[0]]}, the file has {tuple(have[shapes[0]])})"
        )
    if missing:
        problems.append(f"{len(missing)} tensors missing from the file (e.g. {_path(missing[0])})")
    if extra:
        problems.append(f"{len(extra)} tensors the config's network lacks (e.g. {_path(extra[0])})")
    name = target[0]
    if len(target) == 1:
        built, held = describe_network(name, template), describe_network(name, source)
    else:
        built, held = describe_encoder(template["params"]), describe_encoder(source["params"])
    return (
        f"{what}={weights.source}: its {_path(target)} does not fit the network the config builds: "
        f"{'; '.join(problems)}. The file holds {held}; the config builds {built}. Set the config's "
        f"model.{name}_layers / model.{name}_kwargs"
        + (" / model.depth_decoder" if name == "depth" else "")
        + " to match the file, or use weights of that architecture."
    )


def fill(
    params: Mapping[str, Any],
    batch_stats: Mapping[str, Any],
    weights: Weights,
    targets: Sequence[Target] | None,
    *,
    what: str,
    encoder_only_ok: Sequence[str] = (),
    announce: bool = True,
) -> tuple[dict, dict, str]:
    """Puts ``weights`` into the ``targets`` sub-trees of a run's variables.

    Args:
      params, batch_stats: ``{"depth","pose","feature"}`` trees (arrays or ShapeDtypeStructs): the
        template whose structure and shapes every filled sub-tree must match exactly.
      targets: e.g. ``[("depth",), ("pose",)]`` or ``[("pose", "encoder")]``; None: every network of
        the run that the file holds (at least one).
      what: the config field or flag, for the messages (``"init_from"``, ``"--checkpoint"``).
      encoder_only_ok: networks that may be filled from an encoder-only source (the authors'
        mono_fm keeps only FeatureNet's encoder; a frozen FeatureNet uses nothing else).
    Returns:
      (params, batch_stats, the one line that was printed).
    Raises:
      WeightsError: a target the file does not hold, or one whose leaves or shapes differ.
    """
    if targets is None:
        targets = [(n,) for n in NETWORKS if n in weights.networks and n in params]
        if not targets and weights.encoder is not None:
            _source_for(
                weights, ("depth",), {}
            )  # raises: a bare encoder fills init.*, not a network
        if not targets:
            raise WeightsError(
                f"{what}={weights.source}: holds none of this run's networks "
                f"({weights.describe()})."
            )
    new_params = {k: dict(v) if isinstance(v, Mapping) else v for k, v in params.items()}
    new_stats = {k: dict(v) if isinstance(v, Mapping) else v for k, v in batch_stats.items()}
    filled = []
    for target in targets:
        target = tuple(target)
        net = target[0]
        if net not in params:
            raise WeightsError(f"{what}: this run has no {net} network")
        template_params = params[net] if len(target) == 1 else params[net][target[1]]
        source = _source_for(weights, target, template_params)
        if len(target) == 1 and "decoder" not in source["params"] and "decoder" in params[net]:
            if net not in encoder_only_ok:
                raise WeightsError(
                    f"{what}={weights.source}: holds only the {net} encoder "
                    f"({describe_network(net, source)}); this run needs the whole {net} network."
                )
            target = (net, "encoder")
            template_params = params[net]["encoder"]
            source = {
                "params": source["params"].get("encoder", {}),
                "batch_stats": source.get("batch_stats", {}).get("encoder", {}),
            }
        template_stats = (
            batch_stats.get(net, {})
            if len(target) == 1
            else batch_stats.get(net, {}).get(target[1], {})
        )
        message = _mismatch(
            weights,
            target,
            source,
            {"params": template_params, "batch_stats": template_stats},
            what,
        )
        if message:
            raise WeightsError(message)
        values = {c: _numpy(source.get(c, {})) for c in ("params", "batch_stats")}
        if len(target) == 1:
            new_params[net], new_stats[net] = values["params"], values["batch_stats"]
        else:
            new_params[net][target[1]] = values["params"]
            if template_stats:
                new_stats[net][target[1]] = values["batch_stats"]
        count = len(_flat(values["params"])) + len(_flat(values["batch_stats"]))
        filled.append(f"{_path(target)} ({count} tensors)")
    step = (
        f" step {weights.step}" if weights.step is not None and "step" not in weights.form else ""
    )
    line = f"{what}: filled {', '.join(filled)} from {weights.source} ({weights.form}{step})"
    if announce:
        print(line, flush=True)
    return new_params, new_stats, line


def _numpy(tree: Any) -> Any:
    if isinstance(tree, Mapping):
        return {k: _numpy(v) for k, v in tree.items()}
    return np.asarray(tree)


def load(
    params: Mapping[str, Any],
    batch_stats: Mapping[str, Any],
    path: str | pathlib.Path,
    targets: Sequence[Target] | None,
    *,
    what: str,
    encoder_only_ok: Sequence[str] = (),
) -> tuple[dict, dict, Weights]:
    """``read`` then ``fill``."""
    weights = read(path)
    params, batch_stats, _ = fill(
        params, batch_stats, weights, targets, what=what, encoder_only_ok=encoder_only_ok
    )
    return params, batch_stats, weights


# ------------------------------------------------------------------------------------------------
# A model for evaluation and prediction
# ------------------------------------------------------------------------------------------------
def config_for(weights: Weights, config=None):
    """The config to build ``weights``' networks with: ``config`` when given (a disagreement with the
    file then fails in ``fill``, naming both), else the run's own, else the base config with the
    architecture read from the file (monocular: such files say nothing of a stereo scale)."""
    if config is not None:
        return config
    if weights.config is not None:
        return weights.config
    config = config_base.base_config()
    config.data.frame_ids = (0, -1, 1)
    for field, value in architecture(weights).items():
        group, name = field.split(".")
        config[group][name] = value
    return config


def load_for_inference(
    path: str | pathlib.Path,
    config=None,
    *,
    needs: Sequence[str] = ("depth",),
    what: str = "--checkpoint",
):
    """``(config, nets, params, batch_stats, weights)`` of a trained model in any accepted form.

    ``needs``: the networks that will run (each must be in the file, whole, except FeatureNet, of
    which refinement uses only the encoder); the others are zeros of the right shapes.
    """
    weights = read(path)
    config = config_for(weights, config)
    nets = system.build_networks(config)
    params, batch_stats = system.variable_shapes(nets, config.data)
    params, batch_stats, _ = fill(
        params, batch_stats, weights, [(n,) for n in needs], what=what, encoder_only_ok=("feature",)
    )
    params, batch_stats = jax.tree.map(
        lambda x: np.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct) else x,
        (params, batch_stats),
    )
    return config, nets, params, batch_stats, weights
