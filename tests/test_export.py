"""export.py / fmdepth_jax.deploy.export: the exported files give predict.py's depth, and bad exports or
options are refused.

A tiny stereo-trained run folder (the test-sized ResNet-18 of configs/synthetic.py:tiny, seeded
random weights) is written once per module; predict.py's own ``predict_files`` writes the depth
that the artefacts must reproduce (<= 1e-4 relative, max over pixels) at two resolutions. The
jax.export artefact is loaded with ``jax.export.deserialize`` alone; the ONNX file runs in
onnxruntime (those tests skip without the ``export`` extra).
"""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
import sys

import cv2
import jax
import numpy as np
import pytest

import tiny
from fmdepth_jax import system
from fmdepth_jax.deploy import export as E
from fmdepth_jax.runtime import errors
from fmdepth_jax.train import checkpointing
from fmdepth_jax.weights import convert
from suite_env import subprocess_env

ROOT = pathlib.Path(__file__).resolve().parents[1]
SIZES = ((64, 96), (96, 160))  # the tiny config's own size and another, both multiples of 32
TOLERANCE = 1e-4
SCALE = 36.0  # the tiny config is stereo-trained: depth in metres = 36 x predicted depth


def _random_variables(config, seed: int = 0):
    """Seeded weights of the config's networks, scaled (LeCun normal) so that the depth varies
    across the image instead of saturating at the depth range's ends; BatchNorm statistics not
    trivial. Shapes come from ``jax.eval_shape``: nothing is compiled."""
    params, stats = system.variable_shapes(system.build_networks(config), config.data)
    rs = np.random.RandomState(seed)

    def draw(path, leaf):
        name = jax.tree_util.keystr(path)
        if "kernel" in name:
            return (rs.standard_normal(leaf.shape) / np.sqrt(np.prod(leaf.shape[:-1]))).astype(
                leaf.dtype
            )
        if "var" in name:
            return rs.uniform(0.5, 1.5, leaf.shape).astype(leaf.dtype)
        if "scale" in name:
            return rs.uniform(0.8, 1.2, leaf.shape).astype(leaf.dtype)
        return (0.05 * rs.standard_normal(leaf.shape)).astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, (params, stats))


def _frames(height: int, width: int, count: int, seed: int) -> np.ndarray:
    """Colourful uint8 frames [count,H,W,3] with texture (the depth varies over them)."""
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(count):
        waves = np.stack([np.sin(xx / 9.0 + k), np.cos(yy / 7.0 - k), np.sin((xx + yy) / 13.0)], -1)
        rgb = 0.5 + 0.35 * waves + 0.15 * rng.uniform(-1, 1, waves.shape)
        out.append((np.clip(rgb, 0, 1) * 255).astype(np.uint8))
    return np.stack(out)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """{"run": a run folder (depth, pose, feature; config.json), "depth_only": a .msgpack of a
    DepthNet alone, "config": the run's config, "base": a scratch folder}."""
    base = tmp_path_factory.mktemp("export")
    config = tiny.tiny_config()
    params, stats = _random_variables(config)
    run = base / "run"
    ckpt = checkpointing.Checkpointer(run / "checkpoints", async_save=False)
    ckpt.save(5, {"step": np.int32(5), "params": params, "batch_stats": stats})
    ckpt.close()
    (run / "config.json").write_text(config.to_json_best_effort())
    depth_only = base / "depth_only.msgpack"
    convert.save_variables(
        depth_only,
        {"depth": {"params": params["depth"], "batch_stats": stats["depth"]}},
        meta={"kind": "featdepth"},
    )
    return {"run": run, "depth_only": depth_only, "config": config, "base": base}


@pytest.fixture(scope="module")
def predicted(models):
    """{(H, W): (images float32 [3,H,W,3] in [0,1], predict.py's depth [3,H,W])}: PNGs at the
    model size, so that predict.py resizes nothing and both sides see the same pixels."""
    from fmdepth_jax.deploy import predict

    results = {}
    for height, width in SIZES:
        folder = models["base"] / f"images_{height}x{width}"
        folder.mkdir()
        frames = _frames(height, width, 3, seed=height)
        for i, rgb in enumerate(frames):
            assert cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        out = models["base"] / f"predicted_{height}x{width}"
        predict.predict_files(
            models["run"], [str(folder)], out, height=height, width=width, progress=False
        )
        depth = np.stack([np.load(out / f"f{i}.npy") for i in range(len(frames))])
        assert depth.std() > 0.05 * depth.mean()  # varied depth, not a saturated constant map
        results[(height, width)] = (frames.astype(np.float32) / np.float32(255.0), depth)
    return results


def _max_relative(got, want) -> float:
    return float(np.max(np.abs(np.asarray(got, np.float64) - want) / np.abs(want)))


@pytest.fixture(scope="module")
def poses(models, predicted):
    """The odometry evaluation's transforms (translation x 36: metres) between the consecutive
    images of the second size: frame_a = images[:2], frame_b = images[1:]."""
    from fmdepth_jax.evaluation import odometry_run

    model = E.load_model(models["run"], what="both")
    images, _ = predicted[SIZES[1]]
    want = np.array(
        odometry_run.pair_poses(model.nets, model.params, model.batch_stats, images[:2], images[1:])
    )
    want[:, :3, 3] *= SCALE
    assert np.abs(want[:, :3, 3]).max() > 1e-3  # a transform that is not the identity
    return want


def _check_both(got: dict, predicted, poses, label: str) -> None:
    """--what=both at the second size on (images[:2], images[1:]): predict.py's depth of frame_a
    and the odometry evaluation's transform."""
    _, want = predicted[SIZES[1]]
    diff = _max_relative(got["depth"], want[:2])
    print(f"{label} {SIZES[1][0]}x{SIZES[1][1]}: max relative difference to predict.py {diff:.3g}")
    assert diff <= TOLERANCE
    np.testing.assert_allclose(got["transform"], poses, rtol=TOLERANCE, atol=TOLERANCE)


# ------------------------------------------------------------------------------------------------
# jax.export
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def jax_files(models, tmp_path_factory):
    """{(H, W): path}: depth at the first size, depth and pose (--what=both) at the second; both
    with the default dynamic batch."""
    base = tmp_path_factory.mktemp("jaxexport")
    paths = {}
    for (height, width), what in zip(SIZES, ("depth", "both")):
        path = base / f"{what}_{height}x{width}.jaxexport"
        summary = E.export(
            models["run"], path, height=height, width=width, what=what, announce=False
        )
        assert (
            summary["batch"] == "dynamic"
            and max(summary["parity_max_relative_difference"].values()) <= TOLERANCE
        )
        paths[(height, width)] = path
    return paths


def _deserialize(path: pathlib.Path):
    from jax import export as jax_export

    return jax_export.deserialize(bytearray(path.read_bytes()))


def test_jaxexport_gives_predict_depth(jax_files, predicted):
    """Loaded by jax.export alone: lowered for CPU and CUDA, batch symbolic, outputs by name; the
    verification ran it at batch 2, here it runs at 3."""
    size = SIZES[0]
    exported = _deserialize(jax_files[size])
    assert exported.platforms == ("cpu", "cuda")
    assert str(exported.in_avals[0].shape[0]) == "b" and exported.in_avals[0].shape[1:] == (
        *size,
        3,
    )
    images, want = predicted[size]
    got = jax.jit(exported.call)(images)
    assert sorted(got) == ["depth", "disparity"]
    diff = _max_relative(got["depth"], want)
    print(f"jaxexport {size[0]}x{size[1]}: max relative difference to predict.py {diff:.3g}")
    assert diff <= TOLERANCE
    sidecar = json.loads(E.sidecar_path(jax_files[size]).read_text())
    assert (
        sidecar["stereo_scale"] == "36"
        and sidecar["depth_units"] == "metres"
        and sidecar["step"] == "5"
    )
    assert sidecar["inputs"] == "image" and sidecar["outputs"] == "disparity,depth"
    assert sidecar["batch"] == "dynamic" and sidecar["platforms"] == "cpu,cuda"


def test_jaxexport_both_gives_predict_depth_and_pose(jax_files, predicted, poses):
    images, _ = predicted[SIZES[1]]
    exported = _deserialize(jax_files[SIZES[1]])
    got = jax.jit(exported.call)(images[:2], images[1:])
    assert sorted(got) == ["depth", "disparity", "transform"]
    _check_both(got, predicted, poses, "jaxexport")


# ------------------------------------------------------------------------------------------------
# ONNX
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def onnx_files(models, tmp_path_factory):
    """{(H, W): path}: depth at the first size with a dynamic batch, --what=both at the second
    with a fixed batch of 2."""
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    pytest.importorskip("jax2onnx")
    base = tmp_path_factory.mktemp("onnx")
    paths = {}
    for (height, width), what, batch in zip(SIZES, ("depth", "both"), ("dynamic", 2)):
        path = base / f"{what}_{height}x{width}.onnx"
        summary = E.export(
            models["run"], path, height=height, width=width, what=what, batch=batch, announce=False
        )
        assert max(summary["parity_max_relative_difference"].values()) <= TOLERANCE
        paths[(height, width)] = path
    return paths


def _session(path: pathlib.Path):
    import onnxruntime

    return onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.slow  # two jax2onnx conversions: about a minute on a 2-core CPU
def test_onnx_gives_predict_depth(onnx_files, predicted):
    size = SIZES[0]
    session = _session(onnx_files[size])
    [image] = session.get_inputs()
    assert (
        image.name == "image" and image.type == "tensor(float)" and image.shape == ["B", *size, 3]
    )
    assert [o.name for o in session.get_outputs()] == ["disparity", "depth"]
    images, want = predicted[size]
    disparity, depth = session.run(["disparity", "depth"], {"image": images})
    diff = _max_relative(depth, want)
    print(f"onnx {size[0]}x{size[1]}: max relative difference to predict.py {diff:.3g}")
    assert diff <= TOLERANCE
    (one,) = session.run(["depth"], {"image": images[:1]})  # the dynamic batch: one image
    assert _max_relative(one, want[:1]) <= TOLERANCE
    # The disparity output is the upsampled sigmoid the depth comes from (the metadata's formula).
    meta = session.get_modelmeta().custom_metadata_map
    lo, hi = float(meta["fmdepth.min_depth"]), float(meta["fmdepth.max_depth"])
    from_disparity = float(meta["fmdepth.stereo_scale"]) / (1 / hi + (1 / lo - 1 / hi) * disparity)
    assert _max_relative(from_disparity, want) <= TOLERANCE
    assert meta["fmdepth.depth_units"] == "metres" and meta["fmdepth.stereo_scale"] == "36"
    assert meta["fmdepth.input_layout"].startswith("NHWC float32")


@pytest.mark.slow
def test_onnx_both_gives_predict_depth_and_pose(onnx_files, predicted, poses):
    session = _session(onnx_files[SIZES[1]])
    assert [(i.name, i.shape) for i in session.get_inputs()] == [
        ("frame_a", [2, *SIZES[1], 3]),
        ("frame_b", [2, *SIZES[1], 3]),
    ]
    assert [o.name for o in session.get_outputs()] == ["disparity", "depth", "transform"]
    images, _ = predicted[SIZES[1]]
    got = dict(
        zip(
            ["depth", "transform"],
            session.run(["depth", "transform"], {"frame_a": images[:2], "frame_b": images[1:]}),
        )
    )
    _check_both(got, predicted, poses, "onnx")
    assert "frame_a" in session.get_modelmeta().custom_metadata_map["fmdepth.transform"]


@pytest.mark.slow
def test_onnx_file_that_disagrees_is_deleted(onnx_files, models, tmp_path, monkeypatch):
    """verify on a good file whose runtime is made to answer 1 % off: the file goes, the error says why."""
    path = tmp_path / "copy.onnx"
    shutil.copy(onnx_files[SIZES[0]], path)
    reference = E.predictor(E.load_model(models["run"]), height=SIZES[0][0], width=SIZES[0][1])
    real = E.run_onnx
    monkeypatch.setattr(
        E, "run_onnx", lambda p, inputs: {k: v * 1.01 for k, v in real(p, inputs).items()}
    )
    with pytest.raises(E.ExportError, match=r"disagrees with the JAX model .*depth 0\.01.*deleted"):
        E.verify("onnx", path, reference, None)
    assert not path.exists()


# ------------------------------------------------------------------------------------------------
# Refusals
# ------------------------------------------------------------------------------------------------
def test_bad_jaxexport_is_deleted(models, jax_files, tmp_path, monkeypatch):
    out = tmp_path / "bad.jaxexport"
    monkeypatch.setattr(
        E,
        "run_jax",
        lambda p, inputs: {
            "disparity": np.zeros((2, 64, 96)),
            "depth": np.full((2, 64, 96), np.nan),
        },
    )
    with pytest.raises(
        E.ExportError,
        match=r"bad\.jaxexport: the exported jaxexport model disagrees .*"
        r"disparity .*depth inf.*deleted",
    ):
        E.export(models["run"], out, announce=False)
    assert not out.exists() and not E.sidecar_path(out).exists()
    # A file that does not run at all is refused the same way.
    path = tmp_path / "copy.jaxexport"
    shutil.copy(jax_files[SIZES[0]], path)
    reference = E.predictor(E.load_model(models["run"]), height=SIZES[0][0], width=SIZES[0][1])
    monkeypatch.setattr(
        E, "run_jax", lambda p, inputs: (_ for _ in ()).throw(RuntimeError("no CPU kernel"))
    )
    with pytest.raises(
        E.ExportError, match=r"fails to run \(RuntimeError: no CPU kernel\).*deleted"
    ):
        E.verify("jaxexport", path, reference, None)
    assert not path.exists()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"out": "model.pt"},
            r"--out=\S*model\.pt: unknown artefact type '\.pt'; name the file \*\.onnx or \*\.jaxexport",
        ),
        ({"out": "model"}, r"unknown artefact type '\(no suffix\)'"),
        ({"what": "normals"}, r"--what=normals: export one of depth, pose, both"),
        ({"batch": "0"}, r"--batch=0: pass a positive number .* or --batch=dynamic"),
        ({"batch": "four"}, r"--batch=four: pass a positive number"),
        (
            {"height": 70, "width": 96},
            r"--height=70 --width=96: the networks take sizes that are multiples of 32 "
            r"and at least 64",
        ),
        ({"height": 32, "width": 96}, r"multiples of 32 and at least 64"),
    ],
)
def test_unsupported_options_say_what_is_supported(models, tmp_path, kwargs, message):
    kwargs = dict(kwargs)
    out = tmp_path / kwargs.pop("out", "model.jaxexport")
    with pytest.raises(errors.UsageError, match=message):
        E.export(models["run"], out, announce=False, **kwargs)
    assert not out.exists()


def test_pose_from_a_checkpoint_without_posenet(models, tmp_path):
    with pytest.raises(
        errors.UsageError,
        match=r"--what=pose: .*depth_only\.msgpack holds no PoseNet \(it holds "
        r"depth .*\); export --what=depth",
    ):
        E.export(
            models["depth_only"],
            tmp_path / "pose.jaxexport",
            what="pose",
            config=models["config"],
            announce=False,
        )
    with pytest.raises(errors.UsageError, match=r"--what=both: .* holds no PoseNet"):
        E.export(
            models["depth_only"],
            tmp_path / "both.jaxexport",
            what="both",
            config=models["config"],
            announce=False,
        )


def test_out_is_a_folder(models, tmp_path):
    (tmp_path / "x.onnx").mkdir()
    with pytest.raises(errors.UsageError, match=r"x\.onnx is a folder"):
        E.export(models["run"], tmp_path / "x.onnx", announce=False)


def test_onnx_without_its_packages_says_how_to_install(models, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "jax2onnx", None)  # import jax2onnx now raises ImportError
    with pytest.raises(
        errors.UsageError,
        match=r"ONNX export needs [^:]*jax2onnx[^:]*: pip install -e "
        r"'\.\[export\]' \(or export to a \.jaxexport file",
    ):
        E.export(models["run"], tmp_path / "m.onnx", announce=False)
    assert not (tmp_path / "m.onnx").exists()


def test_select_of_a_comparison_becomes_max():
    onnx = pytest.importorskip("onnx")
    from onnx import helper

    nodes = [
        helper.make_node("Greater", ["a", "b"], ["g"]),
        helper.make_node("Where", ["g", "a", "b"], ["m"]),
        helper.make_node("Greater", ["b", "a"], ["h"]),
        helper.make_node("Where", ["h", "a", "b"], ["n"]),
    ]
    values = [
        helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [2]) for n in ("a", "b", "m", "n")
    ]
    graph = helper.make_graph(nodes, "g", values[:2], values[2:])
    assert E.fuse_select_max(graph) == 1  # Where(Greater(b, a), a, b) is a min: left alone
    assert [(n.op_type, list(n.input)) for n in graph.node] == [
        ("Max", ["a", "b"]),
        ("Greater", ["b", "a"]),
        ("Where", ["h", "a", "b"]),
    ]


def test_upsampling_in_slices_equals_jax_image_resize():
    x = np.random.default_rng(0).uniform(size=(2, 5, 7)).astype(np.float32)
    want = jax.image.resize(x, (2, 10, 14), "linear", antialias=False)
    np.testing.assert_allclose(E.upsample2x_linear(x), want, rtol=1e-6, atol=1e-7)


# ------------------------------------------------------------------------------------------------
# The command line
# ------------------------------------------------------------------------------------------------
def test_command_line_writes_and_refuses(models, predicted, poses, tmp_path):
    """--what=pose with a fixed batch through the command line; a bad --out as one error line."""
    out = tmp_path / "pose.jaxexport"
    height, width = SIZES[1]
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "export.py"),
            f"--checkpoint={models['run']}",
            f"--out={out}",
            "--what=pose",
            "--batch=2",
            f"--height={height}",
            f"--width={width}",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"export: wrote {out} (jaxexport, pose, {height}x{width}, batch 2" in proc.stderr
    exported = _deserialize(out)
    assert [a.shape for a in exported.in_avals] == [(2, height, width, 3)] * 2
    images, _ = predicted[SIZES[1]]
    got = jax.jit(exported.call)(images[:2], images[1:])
    assert sorted(got) == ["transform"]
    np.testing.assert_allclose(got["transform"], poses, rtol=TOLERANCE, atol=TOLERANCE)
    # A user error is one line naming what to do, exit status 1, no traceback.
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "export.py"),
            f"--checkpoint={models['run']}",
            f"--out={tmp_path / 'model.tflite'}",
        ],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=300,
    )
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert (
        len(lines) == 1
        and lines[0].startswith("error: --out=")
        and "*.onnx or *.jaxexport" in lines[0]
    )
