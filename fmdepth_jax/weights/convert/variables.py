"""Converted files (a flax msgpack of variables with a small header) and the command line
``python -m fmdepth_jax.weights.convert IN OUT`` that writes them."""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys
from collections.abc import Mapping
from typing import Any

import numpy as np
from flax import serialization

from fmdepth_jax.runtime import errors
from fmdepth_jax.weights.convert.mapping import _flatten
from fmdepth_jax.weights.convert.networks import (
    KINDS,
    convert_state_dict,
    monodepth2_depth_to_flax,
)
from fmdepth_jax.weights.convert.torch_files import ConversionError, read_state_dict

FORMAT_NAME = "fmdepth_jax.variables"
FORMAT_VERSION = 1


def save_variables(
    path: str | pathlib.Path, variables: Mapping[str, Any], *, meta: Mapping[str, Any] | None = None
) -> None:
    """Writes variables (nested dicts of arrays) as a flax msgpack file with a small header."""
    tree = _numpy_tree(variables)
    payload = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "meta": dict(meta or {}),
        "variables": tree,
    }
    pathlib.Path(path).write_bytes(serialization.msgpack_serialize(payload))


def load_variables(path: str | pathlib.Path, *, with_meta: bool = False):
    """Reads a file written by `save_variables` / the CLI: variables (and meta if with_meta)."""
    path = pathlib.Path(path)
    try:
        payload = serialization.msgpack_restore(path.read_bytes())
    except (OSError, MemoryError):
        raise
    except Exception as error:  # msgpack and flax raise many types for bytes that are not theirs
        raise ConversionError(
            f"{path}: not a readable .msgpack file ({errors.first_line(error, 200)}); it is "
            f"damaged, or not written by `python -m fmdepth_jax.weights.convert IN OUT`"
        ) from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise ConversionError(
            f"{path}: not a {FORMAT_NAME} file (write it with "
            "`python -m fmdepth_jax.weights.convert IN OUT`)"
        )
    if payload.get("version") != FORMAT_VERSION:
        raise ConversionError(
            f"{path}: format version {payload.get('version')}, this code reads {FORMAT_VERSION}"
        )
    variables = payload["variables"]
    return (variables, payload.get("meta", {})) if with_meta else variables


def _numpy_tree(tree: Any) -> Any:
    """Nested mappings of arrays (jax or numpy) -> plain dicts of numpy arrays."""
    if isinstance(tree, Mapping):
        return {str(k): _numpy_tree(v) for k, v in tree.items()}
    return np.asarray(tree)


def summarize(variables: Mapping[str, Any]) -> dict[str, dict[str, int]]:
    """Per network (or for one variables tree): tensor and scalar counts per collection."""

    def counts(tree):
        flat = _flatten(tree)
        return {
            "tensors": len(flat),
            "params": int(sum(np.size(v) for p, v in flat.items() if p[0] == "params")),
            "batch_stats": int(sum(np.size(v) for p, v in flat.items() if p[0] == "batch_stats")),
        }

    if "params" in variables:
        return {"variables": counts(variables)}
    return {name: counts(tree) for name, tree in variables.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fmdepth_jax.weights.convert",
        description="Convert a PyTorch checkpoint (.pth/.pt via torch, .safetensors/.npz without) into a flax "
        "msgpack variables file (read it with fmdepth_jax.weights.convert.load_variables).",
    )
    parser.add_argument("input", type=pathlib.Path)
    parser.add_argument("output", type=pathlib.Path)
    parser.add_argument(
        "--kind",
        choices=KINDS,
        default="auto",
        help="torchvision: a ResNet -> encoder variables; featdepth: training checkpoint -> "
        "depth/pose(/extractor/feature); autoencoder: -> FeatureNet; monodepth2: "
        "encoder.pth (+ --depth_decoder=depth.pth) -> DepthNet(decoder='monodepth2')",
    )
    parser.add_argument(
        "--num_layers",
        type=int,
        default=None,
        help="expected ResNet depth (depth net / auto-encoder / torchvision); default: from the file",
    )
    parser.add_argument(
        "--pose_num_layers", type=int, default=None, help="expected pose ResNet depth"
    )
    parser.add_argument(
        "--num_input_images",
        type=int,
        default=1,
        help="torchvision kind: images stacked along channels (2 for a pose encoder)",
    )
    parser.add_argument(
        "--depth_decoder",
        type=pathlib.Path,
        default=None,
        help="monodepth2 kind: the depth.pth that goes with INPUT = encoder.pth",
    )
    parser.add_argument(
        "--ignore_extras", action="store_true", help="log and skip unexpected tensors"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    try:
        state_dict = read_state_dict(args.input)
        if args.depth_decoder is not None or args.kind == "monodepth2":
            if args.kind not in ("auto", "monodepth2") or args.depth_decoder is None:
                raise ConversionError(
                    "--depth_decoder=depth.pth together with --kind=monodepth2 (or auto) "
                    "converts a Monodepth2 encoder.pth + depth.pth pair"
                )
            kind = "monodepth2"
            variables = monodepth2_depth_to_flax(
                state_dict,
                read_state_dict(args.depth_decoder),
                num_layers=args.num_layers,
                ignore_extras=args.ignore_extras,
                source=f"{args.input} + {args.depth_decoder}",
            )
        else:
            kind, variables = convert_state_dict(
                state_dict,
                kind=args.kind,
                num_layers=args.num_layers,
                pose_num_layers=args.pose_num_layers,
                num_input_images=args.num_input_images,
                ignore_extras=args.ignore_extras,
                source=str(args.input),
            )
    except ConversionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    meta = {"kind": kind, "source": args.input.name, "num_input_images": args.num_input_images}
    save_variables(args.output, variables, meta=meta)
    print(f"{args.input} ({len(state_dict)} tensors, kind={kind}) -> {args.output}")
    for name, c in summarize(variables).items():
        print(
            f"  {name}: {c['tensors']} tensors, {c['params']:,} params, {c['batch_stats']:,} batch-stat values"
        )
    return 0
